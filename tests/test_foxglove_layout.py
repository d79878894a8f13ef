"""docs/foxglove-layout.json against a default run's log: every topic and plotted field it names exists
(and is a number) in `isac-ota run --uavs 4 --periods 20` with the defaults otherwise (batched)."""
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from isac_ota.analysis.foxglove import LAYOUT_FILE, layout_json
from isac_ota.mcaplog.read import LogReader

ROOT = Path(__file__).resolve().parents[1]


def _panels(node):
    if node.get("type") == "panel":
        yield node
    for item in node.get("items", []):
        yield from _panels(item["content"])


def _resolve(msg, path):
    """Foxglove message path after the topic (``.uav[:].accel_mps2``, ``.errors[0]``) -> list of values."""
    vals = [msg]
    for name, idx in re.findall(r"\.([A-Za-z_][A-Za-z0-9_]*)|\[([^\]]*)\]", path):
        nxt = []
        for v in vals:
            if name:
                if isinstance(v, dict) and name in v:
                    nxt.append(v[name])
            elif idx == ":":
                nxt.extend(v if isinstance(v, list) else [])
            elif isinstance(v, list) and int(idx) < len(v):
                nxt.append(v[int(idx)])
        vals = nxt
    return vals


def test_shipped_layout_is_the_generated_one():
    assert (ROOT / LAYOUT_FILE).read_text() == layout_json(), "regenerate: python -m isac_ota.analysis.foxglove"


@pytest.fixture(scope="module")
def default_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "default.mcap"
    p = subprocess.run([sys.executable, "-m", "deploy.cli", "run", "--uavs", "4", "--periods", "20", "--out", str(out)],
                       cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    return out


def test_layout_topics_and_fields_exist_in_a_default_run(default_run):
    lay = json.loads((ROOT / LAYOUT_FILE).read_text())
    panels = list(_panels(lay["content"]))
    assert {p["panelType"] for p in panels} >= {"ThreeDee", "Plot", "Log"}
    by_topic: dict = {}
    for m in LogReader(default_run, decode=False):
        by_topic.setdefault(m.topic, []).append(m)
    # the 3D panel: its scene topic has every UAV (moving), the BS and the object, in the frame it follows
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    three = next(p for p in panels if p["panelType"] == "ThreeDee")["config"]
    for topic in three["topics"]:
        assert topic in by_topic, topic
    scenes = [SceneUpdate.FromString(m.data) for m in by_topic["/foxglove/swarm"]]
    ents = [e for s in scenes for e in s.entities]
    assert {e.frame_id for e in ents} == {three["followTf"]}
    assert {e.id for e in ents} == {"bs", "object", "uav/0", "uav/1", "uav/2", "uav/3"}
    xs = {e.spheres[0].pose.position.x for e in ents if e.id == "uav/0"}
    assert len(xs) > 10
    # every plotted series: its topic exists and its path gives numbers in most messages
    series = [s["value"] for p in panels if p["panelType"] == "Plot" for s in p["config"]["paths"]]
    assert len(series) >= 6
    for value in series:
        topic, path = value.split(".", 1)[0], value[len(value.split(".", 1)[0]):]
        assert topic in by_topic, value
        msgs = [json.loads(m.data) for m in by_topic[topic]]
        nums = [v for d in msgs for v in _resolve(d, path) if isinstance(v, (int, float)) and not isinstance(v, bool)]
        assert len(nums) >= len(msgs) - 1, value   # the first pose has no acceleration yet
    # the Log panel's topic has messages when a process logged a warning (none in a clean run)
    log = next(p for p in panels if p["panelType"] == "Log")["config"]["topicToRender"]
    assert log == "/foxglove/log"


def test_analysis_md_names_topics_a_default_run_has(default_run):
    """Every topic docs/analysis.md's Foxglove section names (a path like `/foxglove/bs.snr_db` or a
    protocol topic like `/diag/bs`) is in a default run's log."""
    text = (ROOT / "docs" / "analysis.md").read_text()
    section = text[text.index("## Opening a log in Foxglove"):text.index("## Testing and synthetic logs")]
    topics = {m.topic for m in LogReader(default_run, decode=False)}
    named = set(re.findall(r"`(/[a-z][a-z0-9_/\-]*)(?:\.[^`]*)?`", section))
    assert {"/foxglove/swarm", "/foxglove/metrics", "/foxglove/bs", "/diag/bs", "/poseb/agent-0-3"} <= named
    missing = named - topics - {"/foxglove/log"}   # LOG frames: only a run with warnings has them
    assert not missing, missing
