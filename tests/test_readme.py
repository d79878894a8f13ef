"""The README's example block, run as written, in order, in an empty directory (a fresh clone's
working directory): every line not marked ``# [long]`` must exit 0.  The long ones are skipped
explicitly by that marker (the main job, the 50-UAV real-time case, the paper's figures)."""
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LONG = "# [long]"


def readme_examples() -> list[tuple[str, bool]]:
    """(command, long?) of the README's examples block: the fenced block right after '## Examples'."""
    text = (ROOT / "README.md").read_text()
    m = re.search(r"^## Examples\n.*?^```\n(.*?)^```", text, re.S | re.M)
    assert m, "README.md has no '## Examples' code block"
    out = []
    for line in m.group(1).splitlines():
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        out.append((line.split("  #", 1)[0].strip(), LONG in line))
    return out


def test_readme_examples_name_their_outputs():
    cmds = readme_examples()
    assert len([c for c, long in cmds if not long]) >= 6
    for cmd, _ in cmds:
        assert "*" not in cmd, f"a glob matches other runs' files by the time a newcomer gets here: {cmd}"
        if re.search(r"isac-ota run\b", cmd) and "--no-record" not in cmd:
            assert "--out" in cmd, cmd


@pytest.mark.timeout(1500)
def test_readme_examples_run_in_order(tmp_path):
    bindir = os.path.dirname(sys.executable)
    env = dict(os.environ, PATH=bindir + os.pathsep + os.environ.get("PATH", ""))
    for cmd, long in readme_examples():
        if long:
            continue
        argv = cmd.replace(".venv/bin/", bindir + "/")
        p = subprocess.run(argv, shell=True, cwd=tmp_path, capture_output=True, text=True, timeout=600, env=env)
        assert p.returncode == 0, f"{cmd}\n{p.stdout[-1500:]}\n{p.stderr[-3000:]}"
        assert "Traceback" not in p.stderr, cmd
    assert (tmp_path / "report" / "report.html").exists() and (tmp_path / "cmp" / "report.html").exists()
