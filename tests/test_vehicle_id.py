"""`isac-ota vehicle-id`: identifying each built-in profile (served by the built-in vehicle on loopback,
lockstep) recovers its parameters within the tolerances below, and the file it writes is a profile
that `isac-ota run --set vehicle.profile=FILE` accepts."""
import math

import pytest

from isac_ota import vehicle_profile as vp
from isac_ota.config import Scenario
from isac_ota.vehicle_sim.server import ServerOptions, VehicleServer

pytestmark = pytest.mark.timeout(240)

# tolerances: relative (rel) or absolute (abs); inf must be identified as inf
TOL = {"gain": ("rel", 0.05), "delay": ("abs", 0.03), "tau": ("abs", 0.05), "jerk_max_xy": ("rel", 0.10),
       "drag": ("abs", 0.03), "gain_z": ("rel", 0.12), "drag_z": ("abs", 0.05),
       "climb_bias": ("abs", 0.05), "jerk_max_z": ("rel", 0.10)}


def close(name, truth, got):
    kind, tol = TOL[name]
    if math.isinf(truth) or math.isinf(got):
        return math.isinf(truth) and math.isinf(got)
    return abs(got - truth) <= (tol * abs(truth) if kind == "rel" else tol)


def serve(profile):
    opt = ServerOptions.from_profile(vp.load(profile), boot="simple", ekf_delay=0.2)
    return VehicleServer("tcpin:127.0.0.1:0", sysid=1, lockstep=True, options=opt).start()


@pytest.mark.parametrize("profile", ["arducopter", "px4", "ideal"])
def test_identify_builtin_profile(profile):
    from uav_agent.vehicle_id import identify

    srv = serve(profile)
    try:
        got, report = identify(srv.url, lockstep=True, progress=lambda s: None, name=f"{profile}-id",
                               timeout=200)
    finally:
        srv.close()
    truth = vp.load(profile)
    bad = {k: (getattr(truth, k), getattr(got, k)) for k in TOL if not close(k, getattr(truth, k), getattr(got, k))}
    assert not bad, bad
    assert got.autopilot == truth.autopilot
    if profile == "ideal":
        # 100 m/s^2 is never reached by +-20 m/s^2 steps: reported as a lower bound
        assert 19.0 <= got.accel_max_xy <= 20.0 and "lower bound" in report["accel_max_xy"]
        assert abs(got.speed_max_xy - 50.0) < 0.5                   # reached by the 3.5 s steps
    elif profile == "arducopter":
        # the 3.9 m/s^3 ramp never reaches the 45 deg tilt in the sequence: the base's value is kept
        assert got.accel_max_xy == truth.accel_max_xy and "not reached" in report["accel_max_xy"]
        assert abs(got.speed_max_xy - 10.2) < 0.05 and report["speed_max_xy"].startswith("fitted")
    else:
        assert abs(got.accel_max_xy - truth.accel_max_xy) <= 0.03 * truth.accel_max_xy
        assert report["speed_max_xy"].startswith("not reached")    # drag: 11.6 m/s terminal < 12
    assert report["horizontal_rms_m_s"] < 0.1 and report["vertical_rms_m_s"] < 0.1


def test_cli_writes_a_profile_run_accepts(tmp_path):
    from deploy.cli import main

    srv = serve("px4")
    out = tmp_path / "lab-px4.toml"
    try:
        rc = main(["vehicle-id", srv.url, "--out", str(out), "--lockstep", "--scale", "0.5", "--no-return"])
    finally:
        srv.close()
    assert rc == 0 and out.exists()
    p = vp.load(str(out))
    assert p.name == "lab-px4" and p.autopilot == "px4" and abs(p.delay - 0.24) <= 0.03
    assert "horizontal_rms_m_s" in p.notes
    sc = Scenario().with_overrides({"vehicle.profile": str(out)})
    from isac_ota.vehicle_sim.fleet import server_options
    assert server_options(sc).model.delay == p.delay


def test_cli_rejects_bad_arguments(tmp_path, capsys):
    from deploy.cli import main

    assert main(["vehicle-id", "tcp:127.0.0.1:1", "--out", str(tmp_path / "x.toml"), "--scale", "3"]) == 2
    assert "--scale" in capsys.readouterr().err
    assert main(["vehicle-id", "tcp:127.0.0.1:1", "--out", str(tmp_path / "x.toml"), "--start-timeout", "1",
                 "--timeout", "2"]) == 1
    assert not (tmp_path / "x.toml").exists()
