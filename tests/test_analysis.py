"""Replay, rerun-bs, analyze and the Foxglove channels, on synthesised lockstep logs (loopback Zenoh only)."""
import json
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import zenoh

from deploy.synth import synth_run
from deploy.cli import main as cli
from isac_ota.config import Scenario
from isac_ota.protocol import Kind, keys
from isac_ota.sim import simulate
from isac_ota.mcaplog.read import LogReader, read_log
from isac_ota.recorder.recorder import Recorder
from zenoh_helpers import free_port, wait_alive, zconf

ROOT = Path(__file__).resolve().parents[1]
RUN = "synth"
N, K = 4, 20


def scenario(**over):
    base = {"swarm.uavs": N, "swarm.periods": K, "downlink.mode": "ideal", "bs.antennas_rx": 16,
            "bs.antennas_tx": 16, "radar.music_grid": 256}
    base.update(over)
    return Scenario().with_overrides(base)


@pytest.fixture(scope="module")
def logdir(tmp_path_factory):
    return tmp_path_factory.mktemp("logs")


@pytest.fixture(scope="module")
def lockstep(logdir):
    """(path, the synthesised run's own summary, scenario) of a loss-free lockstep log with spectra."""
    sc = scenario()
    path = logdir / "lockstep.mcap"
    summ = synth_run(sc, path, RUN, spectra=True)
    return path, summ, sc


@pytest.fixture(scope="module")
def lossy(logdir):
    sc = scenario()
    path = logdir / "lossy.mcap"
    summ = synth_run(sc, path, RUN, lost=[(3, 2), (5, 0), (5, 1)])
    return path, summ, sc



def run_cli(capsys, *argv):
    rc = cli(list(argv))
    out = capsys.readouterr()
    return rc, out.out, out.err


# ------------------------------------------------------------------------------------------------
# analyze
# ------------------------------------------------------------------------------------------------

def test_analyze_json_agrees_with_the_runs_own_summary(lockstep, tmp_path, capsys):
    path, summ, sc = lockstep
    rc, out, err = run_cli(capsys, "analyze", str(path), "--out", str(tmp_path / "a"), "--json")
    assert rc == 0, err
    s = json.loads(out)
    sim = simulate(sc, progress=False).summary()
    assert s["periods"] == K and s["uavs"] == N and s["controller"] == "isac-ota"
    # state error per period: the simulator's, the synthesised run's, the analysis's
    np.testing.assert_allclose(s["state_error"], sim["state_error"], rtol=1e-12, atol=0)
    np.testing.assert_allclose(s["state_error"], summ["state_error"], rtol=1e-12, atol=0)
    assert s["mean_abs_state_error"] == pytest.approx(sim["mean_abs_state_error"], rel=1e-12)
    assert s["final_state_error"] == pytest.approx(sim["final_state_error"], rel=1e-12)
    assert s["sensing_error_ul_rad"] == pytest.approx(sim["sensing_error_ul_rad"], rel=1e-6)
    assert s["lost_slots"] == 0 and s["deadline_misses"] == 0
    assert s["sensing"]["spectra"] and s["integrity"]["complete"]
    assert set(s["per_uav"]) == {str(n) for n in range(N)}
    for name in ("state_error", "paths", "sensing", "spectra", "losses", "timing"):
        assert (tmp_path / "a" / f"{name}.png").stat().st_size > 1000
    html = (tmp_path / "a" / "report.html").read_text()
    assert html.count("data:image/png;base64,") >= 6 and "src='http" not in html
    assert json.loads((tmp_path / "a" / "summary.json").read_text())["periods"] == K


def test_analyze_overlays_runs_and_counts_losses(lockstep, lossy, tmp_path, capsys):
    rc, out, err = run_cli(capsys, "analyze", str(lockstep[0]), str(lossy[0]), "--out", str(tmp_path / "o"),
                           "--json", "--label", "clean", "--label", "lossy")
    assert rc == 0, err
    runs = json.loads(out)["runs"]
    assert [r["label"] for r in runs] == ["clean", "lossy"]
    assert runs[0]["lost_slots"] == 0 and runs[1]["lost_slots"] == 3
    np.testing.assert_allclose(runs[1]["state_error"], lossy[1]["state_error"], rtol=1e-12)
    assert (tmp_path / "o" / "report.html").exists()


def test_truncated_log_is_analysed_up_to_the_offset(lockstep, tmp_path, capsys):
    path, summ, _ = lockstep
    msgs, _ = read_log(path)
    chunks = sorted({m.offset for m in msgs})
    assert len(chunks) >= 2
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: chunks[1] + 100])
    rc, out, err = run_cli(capsys, "analyze", str(cut), "--out", str(tmp_path / "t"), "--json")
    assert rc == 1
    assert f"offset {chunks[1]}" in err and "truncated" in err
    s = json.loads(out)
    assert s["integrity"]["complete"] is False and s["integrity"]["error_offset"] == chunks[1]
    readable = [m for m in msgs if m.offset < chunks[1] and m.kind == Kind.POSE]
    assert 0 < s["periods"] <= K
    np.testing.assert_allclose(s["state_error"], summ["state_error"][: len(s["state_error"])], rtol=1e-12)
    assert len(readable) >= N * len(s["state_error"])
    assert (tmp_path / "t" / "report.html").exists()
    # garbage in the middle: the error names the damaged chunk, the rest is still reported
    bad = bytearray(path.read_bytes())
    bad[chunks[1] + 40] ^= 0xFF
    (tmp_path / "bad.mcap").write_bytes(bytes(bad))
    rc, out, err = run_cli(capsys, "analyze", str(tmp_path / "bad.mcap"), "--out", str(tmp_path / "b"), "--json",
                           "--skip-corrupt")
    assert rc == 1 and f"offset {chunks[1]}" in err
    assert json.loads(out)["integrity"]["corrupt_chunks"] == [chunks[1]]
    rc, out, err = run_cli(capsys, "rerun-bs", str(cut), "--json")
    assert rc == 1 and f"offset {chunks[1]}" in err
    r = json.loads(out)
    assert r["first_divergence"] is None and r["periods"] > 0
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file at all")
    rc, _, err = run_cli(capsys, "analyze", str(tmp_path / "junk.mcap"), "--out", str(tmp_path / "j"))
    assert rc == 2 and "offset 0" in err


def test_series_decimation_is_bounded():
    from isac_ota.analysis.analyze import Series, Trace, Waterfall

    s, t, w = Series(cap=100), Trace(cap=50), Waterfall(rows=20, bins=16)
    for k in range(100_000):
        s.add(k, float(k))
        t.add(k, k, k, 0, 0)
        if k % 10 == 0:
            w.add(k, np.arange(100, dtype=np.float32), 0, 3)
    assert len(s) <= 100 and len(t.pts) <= 50 and len(w.rows) <= 20
    k, mean, lo, hi = s.arrays()
    assert lo[0] == 0 and hi[-1] == 99_999 and np.all(np.diff(mean) > 0)


# ------------------------------------------------------------------------------------------------
# rerun-bs
# ------------------------------------------------------------------------------------------------

def test_rerun_bs_reproduces_a_lockstep_run_bit_identically(lockstep, lossy, capsys):
    for path in (lockstep[0], lossy[0]):
        rc, out, err = run_cli(capsys, "rerun-bs", str(path), "--json")
        assert rc == 0, err
        r = json.loads(out)
        assert r["reproduced"] and r["bit_identical"] and not r["config_changed"]
        assert r["periods"] == K and r["first_divergence"] is None
        assert r["fields"]["dl_samples"]["compared"] == 3 * K and r["fields"]["dl_samples"]["differ"] == 0
        assert r["fields"]["alpha_ul"]["compared"] == K


def test_rerun_bs_reports_the_first_divergence(lockstep, logdir, capsys):
    path = lockstep[0]
    rc, out, err = run_cli(capsys, "rerun-bs", str(path), "--set", "bs.antennas_rx=12", "--json")
    assert rc == 0, err
    r = json.loads(out)
    assert r["config_changed"] and r["changes"] == {"bs.antennas_rx": [16, 12]}
    fd = r["first_divergence"]
    assert fd["period"] == 0 and fd["slot"] == 0 and fd["field"] == "dl_samples" and fd["max_abs_diff"] > 0
    assert r["fields"]["dl_samples"]["differ"] > 0 and not r["bit_identical"]
    assert r["rerun"]["sensing_error_ul_rad"]["mean"] != r["recorded"]["sensing_error_ul_rad"]["mean"]
    # a change that only matters later: the first divergence is where the inputs make it matter
    cfg = logdir / "changed.json"
    cfg.write_text(json.dumps(lockstep[2].with_overrides({"uplink.sensing_dim": 5}).to_dict()))
    rc, out, err = run_cli(capsys, "rerun-bs", str(path), "--config", str(cfg), "--json")
    assert rc == 0, err
    r = json.loads(out)
    assert r["changes"] == {"uplink.sensing_dim": [0, 5]} and r["first_divergence"]["field"] == "alpha_ul"
    assert r["fields"]["dl_samples"]["differ"] == 0  # the control law does not use W_S
    rc, out, err = run_cli(capsys, "rerun-bs", str(path), "--set", "bs.antennas_rx=64")
    assert rc == 2 and "can only shrink" in err
    rc, out, err = run_cli(capsys, "rerun-bs", str(path))
    assert rc == 0 and "REPRODUCED" in out


def test_rerun_bs_sca_downlink(logdir, capsys):
    """SCA downlink (solver, gamma_SNR): reproduced exactly; a changed gamma_SNR diverges."""
    sc = scenario(**{"downlink.mode": "sca", "downlink.solver": "fast", "swarm.periods": 2, "swarm.uavs": 2,
                     "bs.antennas_rx": 8, "bs.antennas_tx": 8})
    path = logdir / "sca.mcap"
    synth_run(sc, path, RUN)
    rc, out, err = run_cli(capsys, "rerun-bs", str(path), "--json")
    r = json.loads(out)
    assert rc == 0 and r["reproduced"], err
    rc, out, err = run_cli(capsys, "rerun-bs", str(path), "--set", "downlink.gamma_snr_db=5", "--json")
    assert rc == 0 and json.loads(out)["first_divergence"] is not None


# ------------------------------------------------------------------------------------------------
# replay
# ------------------------------------------------------------------------------------------------

def _record_replay(src, out, *, new_run=None, foxglove=False, scenario_dict=None, **kw):
    from isac_ota.analysis.replay import replay

    ep = f"tcp/127.0.0.1:{free_port()}"
    pub = zenoh.open(zconf(listen=ep))
    sub = zenoh.open(zconf(connect=ep))
    run = new_run or RUN
    try:
        rec = Recorder(sub, run, str(out), scenario_dict, flush_interval=0.1, foxglove=foxglove).start()
        try:
            wait_alive(pub, keys.alive(run, "recorder", "0"))
            stats = replay(pub, str(src), new_run=new_run, **kw)
            deadline = time.monotonic() + 15
            while rec.messages + rec.rejects.total < stats["published"] and time.monotonic() < deadline:
                time.sleep(0.05)
        finally:
            rec.close()
    finally:
        sub.close()
        pub.close()
    return stats, rec


def _by_topic(path):
    d = defaultdict(list)
    for m in LogReader(path, decode=False):
        if m.kind is not None:
            d[m.topic].append(m.data)
    return d


def test_replay_round_trip_same_messages(lockstep, tmp_path):
    src = lockstep[0]
    out = tmp_path / "replayed.mcap"
    stats, rec = _record_replay(src, out, fast=True)
    assert rec.rejects.total == 0
    a, b = _by_topic(src), _by_topic(out)
    assert stats["published"] == sum(len(v) for v in a.values()) == rec.messages
    assert set(a) == set(b)
    for topic in a:
        assert a[topic] == b[topic], topic  # same bytes, same order per topic


def test_replay_rewrites_the_run_and_keeps_timing(lockstep, tmp_path):
    src = lockstep[0]
    out = tmp_path / "renamed.mcap"
    stats, rec = _record_replay(src, out, new_run="copy-1", speed=2.0, kinds={Kind.POSE, Kind.SENSING},
                                topics=["pose/*", "sense"])
    span = stats["log_span_s"]
    assert span > 0.3 and stats["wall_s"] >= 0.9 * span / 2.0 and stats["wall_s"] < span / 2.0 + 2.0
    msgs, r = read_log(out)
    assert r.complete and r.rejects.total == 0 and rec.rejects.total == 0
    orig = [m for m in read_log(src)[0] if m.kind in (Kind.POSE, Kind.SENSING)]
    assert len(msgs) == len(orig) == stats["published"]
    got = sorted((m.key, m.frame.period, getattr(m.frame, "uav", -1)) for m in msgs)
    want = sorted((m.key.replace(f"isac/{RUN}/", "isac/copy-1/"), m.frame.period, getattr(m.frame, "uav", -1))
                  for m in orig)
    assert got == want
    for m in msgs:
        assert m.frame.run == "copy-1"
    f0 = {(m.frame.period, m.frame.uav): m.frame for m in msgs if m.kind == Kind.POSE}
    for m in orig:
        if m.kind == Kind.POSE:
            g = f0[(m.frame.period, m.frame.uav)]
            assert np.array_equal(g.state, m.frame.state) and g.t_send_ns == m.frame.t_send_ns


def test_replay_cli_runs(lockstep, tmp_path):
    ep = f"tcp/127.0.0.1:{free_port()}"
    sub = zenoh.open(zconf(listen=ep))
    out = tmp_path / "cli.mcap"
    rec = Recorder(sub, RUN, str(out), flush_interval=0.1).start()
    try:
        p = subprocess.run([sys.executable, "-m", "deploy.cli", "replay", str(lockstep[0]), "--fast", "--connect", ep,
                            "--listen", "tcp/127.0.0.1:0", "--no-multicast", "--wait", "recorder", "--kinds", "POSE",
                            "--linger", "0.5"], cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert p.returncode == 0, p.stderr
        stats = json.loads(p.stdout.strip().splitlines()[-1])
        deadline = time.monotonic() + 10
        while rec.messages < stats["published"] and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        rec.close()
        sub.close()
    assert stats["published"] == N * (K + 1) == rec.messages


# ------------------------------------------------------------------------------------------------
# Foxglove channels
# ------------------------------------------------------------------------------------------------

def _check_foxglove(path, n_uavs, periods, logs=True):
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory
    from foxglove_schemas_protobuf.Log_pb2 import Log
    from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
    from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms

    from isac_ota.mcaplog import foxglove as fx

    seen = defaultdict(list)
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for schema, ch, msg in reader.iter_messages():
            if ch.topic.startswith("/"):
                seen[ch.topic].append((schema.name, schema.encoding, ch.message_encoding, msg.data))
    for topic, name in fx.SCHEMAS.items():
        assert topic in seen or not logs and topic == fx.TOPIC_LOG, topic
        for sname, enc, menc, data in seen[topic]:
            assert sname == name and enc == "protobuf" and menc == "protobuf"
    scene = [SceneUpdate.FromString(d) for *_, d in seen[fx.TOPIC_SCENE]]
    ids = {e.id for s in scene for e in s.entities}
    assert {f"uav/{n}" for n in range(n_uavs)} | {"bs", "object"} <= ids
    assert all(e.frame_id == fx.FRAME_ID for s in scene for e in s.entities)
    poses = [PosesInFrame.FromString(d) for *_, d in seen[fx.TOPIC_POSES]]
    assert len(poses) == periods + 1 and all(len(p.poses) == n_uavs and p.frame_id == "swarm" for p in poses)
    tf = FrameTransforms.FromString(seen[fx.TOPIC_TF][0][3]).transforms[0]
    assert (tf.parent_frame_id, tf.child_frame_id) == ("world", "swarm")
    if logs:
        lines = [Log.FromString(d) for *_, d in seen[fx.TOPIC_LOG]]
        assert lines and {lg.name for lg in lines} >= {"bs", "air"} and any(lg.level == Log.WARNING for lg in lines)
    metrics = [json.loads(d) for *_, d in seen[fx.TOPIC_METRICS]]
    assert len(metrics) == periods + 1 and len(metrics[0]["errors"]) == n_uavs
    # what a person plots is a number: per-UAV acceleration (every pose after the first carries the
    # control it flew), position error, SNR and the sensing angle in degrees
    assert "accel_mps2" not in metrics[0]["uav"][0]
    for m in metrics[1:]:
        assert [u["id"] for u in m["uav"]] == list(range(n_uavs))
        assert all(isinstance(u["accel_mps2"], float) and isinstance(u["pos_error_m"], float) for u in m["uav"])
        assert m["state_error"] == pytest.approx(np.mean([u["state_error"] for u in m["uav"]]))
    bs = [json.loads(d) for *_, d in seen[fx.TOPIC_BS]]
    assert len(bs) == periods and all(isinstance(b["snr_db"], float) for b in bs)
    sens = [json.loads(d) for *_, d in seen[fx.TOPIC_SENSING]]
    assert len(sens) == periods and all(0 <= s["alpha_ul_deg"] <= 180 and s["error_ul_deg"] < 5 for s in sens)
    assert all(menc == "json" for _, _, menc, _ in seen[fx.TOPIC_METRICS])
    return metrics


def test_foxglove_channels_recorded_live_and_converted(lockstep, tmp_path):
    path, summ, sc = lockstep
    out = tmp_path / "fox_live.mcap"
    stats, rec = _record_replay(path, out, foxglove=True, scenario_dict=sc.to_dict(), fast=True)
    metrics = _check_foxglove(out, N, K)
    np.testing.assert_allclose([m["mean_error"] for m in metrics][:K], summ["state_error"], rtol=1e-12)
    # the protocol channels are untouched: our reader sees exactly the replayed frames
    assert sum(len(v) for v in _by_topic(out).values()) == stats["published"]
    conv = tmp_path / "fox_conv.mcap"
    from isac_ota.analysis.foxglove import convert
    assert convert(str(path), str(conv)) > 0
    _check_foxglove(conv, N, K)
    assert _by_topic(conv) == _by_topic(path)


# ------------------------------------------------------------------------------------------------
# the real thing: `isac-ota run`
# ------------------------------------------------------------------------------------------------

def test_isac_ota_run_log_analysed(tmp_path):
    out = tmp_path / "run.mcap"
    p = subprocess.run([sys.executable, "-m", "deploy.cli", "run", "--uavs", "4", "--periods", "30", "--clock",
                        "lockstep", "--downlink", "ideal", "--antennas", "16", "--set", "radar.music_grid=256",
                        "--out", str(out), "--json", "--start-timeout", "30"],
                       cwd=ROOT, capture_output=True, text=True, timeout=180)
    assert p.returncode == 0 and out.exists(), p.stderr[-2000:]
    run_summary = json.loads(p.stdout.strip().splitlines()[-1])
    a = subprocess.run([sys.executable, "-m", "deploy.cli", "analyze", str(out), "--out", str(tmp_path / "a"),
                        "--json"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert a.returncode == 0, a.stderr
    s = json.loads(a.stdout)
    np.testing.assert_allclose(s["state_error"], run_summary["state_error"], rtol=1e-12)
    for key in ("mean_abs_state_error", "final_state_error", "lost_slots", "deadline_misses"):
        assert s[key] == pytest.approx(run_summary[key], rel=1e-9), key
    if "sensing_error_ul_rad" in run_summary:
        assert s["sensing_error_ul_rad"] == pytest.approx(run_summary["sensing_error_ul_rad"], rel=1e-9)
    r = subprocess.run([sys.executable, "-m", "deploy.cli", "rerun-bs", str(out), "--json"], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert json.loads(r.stdout)["reproduced"]
    # the default run is batched (POSE_BATCH): its recorded Foxglove channels have every UAV and period
    assert {m.kind for m in LogReader(out, decode=False) if m.kind is not None} >= {Kind.POSE_BATCH}
    _check_foxglove(out, 4, 30, logs=False)
    # converting a log that has them already writes each derived channel once
    conv = tmp_path / "conv.mcap"
    c = subprocess.run([sys.executable, "-m", "deploy.cli", "analyze", str(out), "--no-plots", "--foxglove", str(conv),
                        "--out", str(tmp_path / "c")],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert c.returncode == 0, c.stderr
    _check_foxglove(conv, 4, 30, logs=False)
    from mcap.reader import make_reader
    for path in (out, conv):
        with open(path, "rb") as fh:
            summ = make_reader(fh).get_summary()
        topics = [ch.topic for ch in summ.channels.values()]
        assert len(topics) == len(set(topics)), path
        names = [sc.name for sc in summ.schemas.values()]
        assert len(names) == len(set(names)), path
        assert all(t.startswith("/") for t in topics) and not any(run_summary["run"] in t for t in topics)
    assert _counts(conv) == _counts(out)


def test_analysis_skips_periods_without_an_uplink_estimate():
    """SENSING alpha_ul = NO_ESTIMATE (-1, too few uplink slots received) is no angle: it stays out of
    the uplink sensing error and its series."""
    from types import SimpleNamespace

    from isac_ota.analysis.analyze import RunAnalysis
    from isac_ota.protocol.frames import Sensing

    sc = scenario()
    ra = RunAnalysis(sc.to_dict())
    for k, a_ul in enumerate((ra.alpha_true + 1e-3, -1.0, ra.alpha_true - 3e-3)):
        f = Sensing(RUN, k, 0, "bs", 0, a_ul, -1.0, -1.0)
        ra.add(SimpleNamespace(frame=f, kind=Kind.SENSING, log_time_ns=k + 1))
    ra.finish()
    assert ra.summary()["sensing_error_ul_rad"] == pytest.approx(2e-3)
    assert ra.sensing_periods == 3


def test_commanded_vs_achieved_acceleration_series(tmp_path):
    """POSE k+1 carries the u applied over k -> k+1: the achieved |dv/dt| is compared with it; a vehicle
    that achieves half of every command shows half."""
    from isac_ota.analysis.analyze import RunAnalysis
    from isac_ota.analysis.report import plot_accel
    from isac_ota.config import Scenario
    from isac_ota.protocol.frames import Pose

    sc = Scenario().with_overrides({"swarm.uavs": 1, "swarm.periods": 50})
    ra = RunAnalysis(sc.to_dict(), "half")

    class M:
        def __init__(self, f):
            self.frame, self.kind, self.log_time_ns = f, f.KIND, 1

    v = np.zeros(3)
    for k in range(51):
        u = np.array([2.0, 0.0, 0.0]) if k else None
        if k:
            v = v + 0.5 * u * sc.swarm.dt
        x = np.concatenate([np.zeros(3), v])
        ra.add(M(Pose("r", k, 0, "agent-0", 0, 0, x, np.zeros(6), u)))
    ra.finish()
    _, cmd, _, _ = ra.acc_cmd.arrays()
    _, ach, _, _ = ra.acc_ach.arrays()
    assert len(cmd) == 50 and np.allclose(cmd, 2.0) and np.allclose(ach, 1.0)
    assert plot_accel([ra], str(tmp_path)).endswith("accel.png")


def _counts(path):
    d = defaultdict(int)
    for m in LogReader(path, decode=False):
        d[m.topic] += 1
    return dict(d)


def test_foxglove_pose_batch_derives_as_the_per_uav_poses(lockstep):
    """A POSE_BATCH frame gives the same scene, poses and metrics as its POSE frames."""
    from isac_ota.mcaplog.foxglove import FoxgloveDeriver
    from isac_ota.protocol.frames import PoseBatch

    path, _, sc = lockstep
    poses = [m.frame for m in LogReader(path, kinds=[Kind.POSE])]
    by_k = defaultdict(list)
    for f in poses:
        by_k[f.period].append(f)
    a, b = FoxgloveDeriver(sc.to_dict()), FoxgloveDeriver(sc.to_dict())
    out_a, out_b = [], []
    for k in sorted(by_k):
        fs = sorted(by_k[k], key=lambda f: f.uav)
        for f in fs:
            out_a += a.on_frame(f, 1000 + k)
        half = len(fs) // 2   # two agent processes
        for part in (fs[:half], fs[half:]):
            pb = PoseBatch(RUN, k, 0, "agent-x", 0, np.array([f.uav for f in part]), np.array([f.state for f in part]),
                           np.array([f.reference for f in part]),
                           None if part[0].control is None else np.array([f.control for f in part]))
            out_b += b.on_frame(pb, 1000 + k)
    out_a += a.flush()
    out_b += b.flush()

    def by_topic(items, topic):
        return [m for t, m, _ in items if t == topic]

    for topic in ("/foxglove/metrics", "/foxglove/poses", "/foxglove/references"):
        assert by_topic(out_a, topic) == by_topic(out_b, topic) and len(by_topic(out_a, topic)) == K + 1, topic
    ents = lambda items: sorted((e.id, e.metadata[0].value, e.spheres[0].pose.position.x)  # noqa: E731
                                for s in by_topic(items, "/foxglove/swarm") for e in s.entities if e.id.startswith("uav"))
    assert ents(out_a) == ents(out_b) and len(ents(out_a)) == N * (K + 1)


# ------------------------------------------------------------------------------------------------
# the report, as a researcher reads it
# ------------------------------------------------------------------------------------------------

def test_analyze_json_no_plots_writes_nothing_but_stdout(lockstep, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    rc, out, err = run_cli(capsys, "analyze", str(lockstep[0]), "--json", "--no-plots")
    assert rc == 0, err
    assert json.loads(out)["periods"] == K and err == ""
    assert list(tmp_path.iterdir()) == []


def _figures(runs, monkeypatch, tmp_path):
    """Every figure the report draws, with its axes, before it is saved."""
    from isac_ota.analysis import report

    figs = {}
    real = report._save

    def keep(fig, out_dir, name, runs=()):
        figs[name] = fig
        fig.canvas.draw()
        figs[name + ":text"] = [(a.get_xlabel(), a.get_ylabel(), a.get_title(), a.get_legend_handles_labels()[1],
                                 a.get_window_extent(), a.title.get_window_extent()) for a in fig.axes
                                if a.get_label() != "<colorbar>"]
        return real(fig, out_dir, name, runs)

    monkeypatch.setattr(report, "_save", keep)
    for name in report.PLOTS:
        getattr(report, f"plot_{name}")(runs, str(tmp_path))
    return figs


def test_report_axes_have_units_short_legends_no_overlapping_titles(lockstep, lossy, tmp_path, monkeypatch):
    import re

    from isac_ota.analysis.analyze import analyze_log

    runs = [analyze_log(str(p), label)[0] for p, label in ((lockstep[0], "clean"), (lossy[0], "lossy"))]
    figs = _figures(runs, monkeypatch, tmp_path)
    assert {n for n in figs if ":" not in n} >= {"state_error", "paths", "accel", "sensing", "losses", "timing"}
    unit = re.compile(r"\((m|m/s|m, m/s|s|ms|deg|dB|m/s²|[^)]*ms)\)|count")
    for name in [n for n in figs if n.endswith(":text")]:
        for xl, yl, title, labels, box, tbox in figs[name]:
            assert unit.search(yl), (name, yl)
            if xl:
                assert unit.search(xl), (name, xl)
            assert all(len(lab) <= 45 for lab in labels), (name, labels)
        # titles inside their figure row do not run into one another
        boxes = [tb for *_, tb in figs[name] if tb.width > 0]
        for i, a in enumerate(boxes):
            for b in boxes[i + 1:]:
                assert not a.overlaps(b), name


def test_report_skipped_periods_are_gaps_and_the_scenario_is_shown(lockstep, tmp_path, capsys):
    """A real-time BS that skips a period reports no SNR for it: the report shows a gap, not 0 dB."""
    from isac_ota.analysis.analyze import RunAnalysis
    from isac_ota.analysis.report import write_report
    from isac_ota.mcaplog.read import LogMessage
    from isac_ota.protocol import Diag

    sc = scenario(**{"downlink.mode": "sca", "emulation.clock": "realtime", "emulation.ul_loss": 0.1})
    ra = RunAnalysis(sc.to_dict(), "rt")
    for k in range(10):
        skipped = k in (4, 5)
        f = Diag(RUN, k, 0, "bs", 1, snr_db=0.0 if skipped else 25.0 + k, deadline_miss=skipped,
                 solver_status="skipped" if skipped else "optimal", t_period_ms=0.0 if skipped else 12.0)
        ra.add(LogMessage("/diag/bs", Kind.DIAG, 1 + k, 1, k, b"", f, 0, 0))
    ra.finish()
    k, mean, _, _ = ra.bs_snr.gapped()
    assert np.nanmin(mean) == 25.0 and np.isnan(mean).sum() == 1 and ra.bs_skipped == 2
    assert ra.bs_t["bs_period"].stats()["median"] == 12.0   # a skipped period is not a 0 ms period
    s = ra.summary()
    s.update(log="x", integrity={"complete": True, "corrupt_chunks": [], "error": None})
    assert s["bs"]["skipped_periods"] == 2
    html = open(write_report([ra], [s], str(tmp_path))).read()
    for text in ("realtime, dt = 20 ms", "Nr = 16, Nt = 16", "gamma_SNR", "20 dB", "UL slot 0.1", "builtin",
                 "BS periods skipped"):
        assert text in html, text


def test_foxglove_uav_entity_and_poses_carry_each_periods_values():
    """Every field of a UAV's SceneUpdate entity and of the per-period PosesInFrame, as the Foxglove
    panels read them; the entity is a copy of a per-UAV fixed part, so a later period's values must not
    leak into an earlier period's message (nor one UAV's into another's)."""
    from isac_ota.mcaplog import foxglove as fx

    d = fx.FoxgloveDeriver({"swarm": {"uavs": 2, "dt": 0.02}})
    d.start(0)
    rng = np.random.default_rng(3)
    frames = {k: [(n, rng.normal(size=6), rng.normal(size=6), rng.normal(size=3)) for n in range(2)] for k in range(2)}
    out = {k: d._poses(k, frames[k], 10**9 * (k + 1) + 7) for k in range(2)}
    for k, items in frames.items():
        by = {}
        for topic, m, _ in out[k]:
            by.setdefault(topic, []).append(m)
        (su,) = by[fx.TOPIC_SCENE]
        for e, (n, x, r, _) in zip(su.entities, items):
            assert (e.id, e.frame_id, e.frame_locked, e.metadata[0].key, e.metadata[0].value) == (f"uav/{n}", "swarm", True, "period", str(k))
            assert (e.timestamp.seconds, e.timestamp.nanos) == (k + 1, 7)
            (s,), (c,), (ln,) = e.spheres, e.cubes, e.lines
            assert [s.pose.position.x, s.pose.position.y, s.pose.position.z] == x[:3].tolist()
            assert [c.pose.position.x, c.pose.position.y, c.pose.position.z] == r[:3].tolist()
            assert [[p.x, p.y, p.z] for p in ln.points] == [x[:3].tolist(), r[:3].tolist()]
            assert (s.size.x, c.size.x, ln.thickness, ln.scale_invariant) == (1.5, 0.6, 1.0, True)
            assert s.pose.orientation.w == c.pose.orientation.w == ln.pose.orientation.w == 1.0
            rgb = pytest.approx(fx._rgb(n), abs=1e-6)   # float32 on the wire
            assert [s.color.r, s.color.g, s.color.b] == rgb and [ln.color.r, ln.color.g, ln.color.b] == rgb
            assert (s.color.a, c.color.a) == pytest.approx((1.0, 0.4)) and ln.color.a == pytest.approx(0.6)
        for topic, idx in ((fx.TOPIC_POSES, 1), (fx.TOPIC_REFS, 2)):
            (pf,) = by[topic]
            assert [[p.position.x, p.position.y, p.position.z] for p in pf.poses] == [it[idx][:3].tolist() for it in items]
            assert all(p.orientation.w == 1.0 for p in pf.poses)


def test_foxglove_json_bytes_parse_back_with_non_finite_as_null():
    """A derived JSON message (the per-period metrics) written as compact JSON that any reader parses back:
    NaN / inf become null, numpy arrays and scalars their values, an unknown object null."""
    import json

    from isac_ota.mcaplog.foxglove import to_bytes

    msg = {"period": 3, "state_error": float("nan"), "max": float("inf"), "uav": [{"id": 0, "x_m": 1.5}],
           "errors": [None, 0.25, float("-inf")], "arr": np.array([1.0, np.nan]), "s": np.float64(2.5),
           "obj": object()}
    assert json.loads(to_bytes(msg)) == {"period": 3, "state_error": None, "max": None,
                                         "uav": [{"id": 0, "x_m": 1.5}], "errors": [None, 0.25, None],
                                         "arr": [1.0, None], "s": 2.5, "obj": None}


def test_foxglove_hz_thins_the_swarm_channels_only():
    """``hz`` keeps the swarm's channels (scene, poses, references, metrics) for every (1 / (hz dt))-th
    period and every other channel (the BS's DIAG) for every period; without it every period."""
    from isac_ota.mcaplog import foxglove as fx
    from isac_ota.protocol.frames import Diag, PoseBatch

    def topics(hz):
        d = fx.FoxgloveDeriver({"swarm": {"uavs": 2, "dt": 0.02}}, hz=hz)
        seen: dict = {}
        for k in range(12):
            pb = PoseBatch("r", k, 0, "agent-0-1", 1, np.array([0, 1]), np.ones((2, 6)) * k, np.zeros((2, 6)), np.zeros((2, 3)))
            for topic, m, _ in d.on_frame(pb, 10**6 * k) + d.on_frame(Diag("r", k, 0, "bs", 1, snr_db=20.0), 10**6 * k):
                if topic == fx.TOPIC_SCENE:
                    m = [int(e.metadata[0].value) for e in m.entities if e.id.startswith("uav")]
                elif topic in (fx.TOPIC_METRICS, fx.TOPIC_BS):
                    m = m["period"]
                else:
                    continue
                seen.setdefault(topic, []).append(m)
        return seen

    thin, full = topics(10.0), topics(None)
    assert thin[fx.TOPIC_METRICS] == [0, 5, 10] and full[fx.TOPIC_METRICS] == list(range(12))
    assert [p for p in thin[fx.TOPIC_SCENE] if p] == [[0, 0], [5, 5], [10, 10]]
    assert thin[fx.TOPIC_BS] == full[fx.TOPIC_BS] == list(range(12))
    assert fx.FoxgloveDeriver({"swarm": {"dt": 0.02}}, hz=100.0).every == 1   # at most one a period
    with pytest.raises(ValueError, match="hz"):
        fx.FoxgloveDeriver({"swarm": {"dt": 0.02}}, hz=0.0)


def test_recorder_foxglove_rate_default_by_clock():
    """`isac-ota record` without --foxglove-hz: 10 Hz for a real-time scenario, every period in lockstep;
    a given rate wins in both."""
    from isac_ota.recorder.run import FOXGLOVE_HZ_REALTIME, foxglove_hz

    rt, ls = {"emulation": {"clock": "realtime"}}, {"emulation": {"clock": "lockstep"}}
    assert foxglove_hz(None, rt) == FOXGLOVE_HZ_REALTIME == 10.0
    assert foxglove_hz(None, ls) is None and foxglove_hz(None, None) is None and foxglove_hz(None, {}) is None
    assert foxglove_hz(2.0, ls) == foxglove_hz(2.0, rt) == 2.0
