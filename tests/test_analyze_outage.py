"""`isac-ota analyze` after a restart: a POSE written after its period was closed still counts.

The analysis closes a period LAG (3) periods after the newest POSE; a restarted agent's POSE of a
period can come into the log after later periods of the other agents, and was then dropped as "very
late": the log had every POSE of the period, `analyze` said one more period without every UAV's POSE
than there was (9 for 8 in the router-host restart of tests/test_multihost_netns.py)."""
from isac_ota.config import Scenario
from isac_ota.protocol.schema import Kind


def _sc():
    return Scenario().with_overrides({"swarm.uavs": 4, "bs.antennas_rx": 8, "bs.antennas_tx": 8,
                                      "downlink.mode": "ideal", "vehicle.backend": "integrator",
                                      "swarm.periods": 30})


def _rewrite(whole, path, sc, late_k: int, after_k: int, uav: int, drop: bool = False):
    """``whole`` with UAV ``uav``'s POSE of period ``late_k`` moved after period ``after_k``'s frames
    (or dropped)."""
    from deploy.synth import LogWriter
    from isac_ota.mcaplog.read import LogReader

    w = LogWriter(path, "r", sc.to_dict())
    held, moved = [], 0
    for m in LogReader(whole):
        f = m.frame
        if m.kind == Kind.POSE and f.period == late_k and f.uav == uav:
            held.append(m)
            continue
        w.write_raw(m.key, m.data, m.log_time_ns, m.publish_time_ns)
        if held and not drop and m.kind == Kind.POSE and f.period == after_k and f.uav == sc.swarm.uavs - 1:
            for h in held:   # in file order and log time after the later period's
                w.write_raw(h.key, h.data, m.log_time_ns, m.publish_time_ns)
                moved += 1
            held = []
    w.close()
    assert drop or moved == 1
    return path


def test_a_late_pose_of_a_closed_period_counts(tmp_path):
    from deploy.synth import synth_run
    from isac_ota.analysis.analyze import analyze_log, completeness

    sc = _sc()
    whole = tmp_path / "whole.mcap"
    synth_run(sc, whole, "r", agents_per_process=2)
    late = _rewrite(whole, tmp_path / "late.mcap", sc, late_k=10, after_k=20, uav=2)
    ra, reader = analyze_log(str(late))
    c = completeness(ra, reader)
    assert ra.periods_full == 30, c   # was 29: "1 of 30 periods without every UAV's POSE" of a whole log
    assert c["complete"], c
    gone = _rewrite(whole, tmp_path / "gone.mcap", sc, late_k=10, after_k=20, uav=2, drop=True)
    ra, reader = analyze_log(str(gone))
    c = completeness(ra, reader)
    assert ra.periods_full == 29 and "1 of 30 periods without every UAV's POSE" in c["issues"], c
