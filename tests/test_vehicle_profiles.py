"""Built-in vehicle profiles reproduce the responses measured on real ArduCopter / PX4 SITL (issue 12).

Every figure below is the issue's measurement; the tolerance is stated beside it (docs/model.md
"Built-in vehicle profiles" has the same table)."""
import math

import numpy as np
import pytest

from isac_ota import vehicle_profile as vp
from isac_ota.config import ConfigError, Scenario
from isac_ota.vehicle_sim.model import ModelParams, PointMass

DT = 0.02          # the agent's control period: setpoints streamed at 50 Hz


def flying(profile: str, alt: float = 20.0) -> PointMass:
    m = PointMass(params=ModelParams.from_profile(vp.load(profile)))
    m.armed = True
    m.p = np.array([0.0, 0.0, -alt])
    return m


def stream(m: PointMass, acc, seconds: float) -> None:
    for _ in range(int(round(seconds / DT))):
        m.set_target(acc=acc)
        m.step(DT)


# ---------------------------------------------------------------- ArduCopter
@pytest.mark.parametrize("a_sp, measured", [(3.0, 3.3), (6.0, 4.4), (10.0, 4.3), (20.0, 4.3)])
def test_arducopter_jerk_limited_ramp(a_sp, measured):
    """1.5 s at +3/+6/+10/+20 m/s^2 gave 3.3/4.4/4.3/4.3 m/s: tolerance 0.15 m/s."""
    m = flying("arducopter")
    stream(m, [a_sp, 0.0, 0.0], 1.5)
    assert abs(m.v[0] - measured) <= 0.15, m.v[0]
    assert abs(m.v[1]) < 1e-9 and abs(m.v[2]) < 1e-9


def test_arducopter_speed_tilt_no_drag():
    m = flying("arducopter")
    stream(m, [20.0, 0.0, 0.0], 5.0)
    assert abs(m.v[0] - 10.2) <= 0.01                      # measured speed limit 10.2 m/s
    assert abs(m.a[0]) < 0.5                               # at the limit it stops tilting into it
    p = vp.load("arducopter")
    assert abs(p.accel_max_xy - 9.81) < 0.01 and abs(p.tilt_max_deg - 45.0) < 1e-9
    m = flying("arducopter")                               # 45 deg tilt: ~9.8 m/s^2 at most
    stream(m, [-60.0, 60.0, 0.0], 1.8)                     # stays below 10.2 m/s for the ramp
    stream(m, [-60.0, 60.0, 0.0], 0.5)
    assert abs(np.hypot(m.a[0], m.a[1]) - 9.81) < 0.15 or np.hypot(m.v[0], m.v[1]) >= 10.19
    assert np.hypot(m.a[0], m.a[1]) <= 9.81 + 1e-9
    m = flying("arducopter")                               # no drag: zero acceleration holds v
    stream(m, [1.0, 0.0, 0.0], 3.0)
    v3 = m.v[0]
    stream(m, [0.0, 0.0, 0.0], 3.0)
    assert v3 < m.v[0] < v3 + 0.2 and abs(m.v[0] - 3.0) < 0.01   # the ramp's whole impulse arrives


def test_arducopter_guid_timeout_keeps_then_brakes():
    """Keeps the last acceleration 3 s, then brakes to 0 in ~3 s (tolerance: 2-4 s to < 0.05 m/s)."""
    m = flying("arducopter")
    stream(m, [1.0, 0.0, 0.0], DT)                         # one command, then silence
    v = []
    for _ in range(int(8 / DT)):
        m.step(DT)
        v.append(m.v[0])
    v = np.array(v)
    k3 = int(2.95 / DT)
    assert not np.any(np.diff(v[:k3]) < -1e-9), "still accelerating before GUID_TIMEOUT"
    assert v[k3] > 2.7                                     # +1 m/s^2 kept for 3 s
    stop = np.argmax(v[k3:] < 0.05) * DT
    assert m.braking and 2.0 <= stop <= 4.0, stop
    assert abs(m.v[0]) < 0.05 and abs(m.altitude - 20.0) < 0.3


# ---------------------------------------------------------------- PX4
def test_px4_step_decay_and_climb():
    m = flying("px4")
    stream(m, [1.0, 0.0, 0.0], 3.0)
    assert 1.02 - 0.03 <= m.v[0] <= 1.05 + 0.03, m.v[0]   # +1 m/s^2 for 3 s: 1.02-1.05 (+-0.03)
    climb = -m.v[2]
    assert 0.3 <= climb <= 0.9, climb                      # zero vertical command climbs 0.3-0.9
    stream(m, [0.0, 0.0, 0.0], 3.0)
    assert 0.1 - 0.02 <= m.v[0] <= 0.2, m.v[0]            # decays to 0.1-0.2 m/s in 3 s (-0.02)


def test_px4_dead_time_gain_and_tilt():
    m = flying("px4")
    stream(m, [2.0, 0.0, 0.0], 0.22)
    assert abs(m.v[0]) < 1e-12                             # nothing before the 0.24 s dead time
    stream(m, [2.0, 0.0, 0.0], 0.12)
    assert m.v[0] > 0.05
    m = flying("px4")                                      # a = 0.89 a_sp - drag v, clipped at 45 deg
    stream(m, [30.0, 0.0, 0.0], 0.5)
    assert abs(m.a[0] - vp.G) < 1e-6                       # g tan(45 deg)
    acc = (0.89 * vp.G - 0.75 * m.v[0])
    v0 = m.v[0]
    stream(m, [30.0, 0.0, 0.0], DT)
    assert abs((m.v[0] - v0) / DT - acc) < 0.05 * acc


def test_px4_offboard_loss_rtl():
    """Offboard loss (no setpoint for 1 s) -> RTL: climb to 30 m, return above home, land, disarm."""
    m = flying("px4", alt=10.0)
    m.p = np.array([20.0, -10.0, -10.0])
    stream(m, [0.0, 0.0, 0.0], 0.5)
    m.step(0.9)
    assert m.failsafe is None
    m.step(0.3)
    assert m.failsafe == "rtl" and m.rtl_phase == "climb"
    t = 0.0
    peak = 0.0
    while m.armed and t < 200:
        m.step(0.1)
        t += 0.1
        peak = max(peak, m.altitude)
    assert not m.armed and m.on_ground
    assert 29.0 < peak < 31.0
    assert np.hypot(m.p[0], m.p[1]) < 1.5


# ---------------------------------------------------------------- ideal = the model before profiles
def test_ideal_profile_is_the_pre_profile_model_bit_for_bit():
    old = ModelParams(tau=0.3, drag=0.0, accel_max_xy=100.0, accel_max_z=100.0, vel_max_xy=50.0,
                      vel_max_up=10.0, vel_max_down=10.0)      # what fleet.py built before profiles
    a, b = PointMass(params=old), PointMass(params=ModelParams.from_profile(vp.load("ideal")))
    for m in (a, b):
        m.armed = True
        m.takeoff(3.0)
        m.step(6.0)
    for k in range(400):
        acc = [np.sin(k / 7.0) * 3, np.cos(k / 5.0) * 80, np.sin(k / 3.0)]
        for m in (a, b):
            m.set_target(acc=acc)
            m.step(DT)
    for m in (a, b):
        m.step(5.0)                                        # timeout brake
    np.testing.assert_array_equal(a.p, b.p)
    np.testing.assert_array_equal(a.v, b.v)


# ---------------------------------------------------------------- files, config
def test_toml_round_trip_and_errors(tmp_path):
    for name in vp.names():
        f = tmp_path / f"{name}.toml"
        vp.save(vp.load(name), str(f))
        back = vp.load(str(f))
        assert back == vp.load(name), name
    bad = tmp_path / "bad.toml"
    bad.write_text("[response]\ngain = -1\n")
    with pytest.raises(vp.ProfileError, match="gain"):
        vp.load(str(bad))
    bad.write_text("[response]\nfoo = 1\n")
    with pytest.raises(vp.ProfileError, match="unknown profile key"):
        vp.load(str(bad))
    bad.write_text("gain = [")
    with pytest.raises(vp.ProfileError, match="not valid TOML"):
        vp.load(str(bad))
    bad.write_text('[limits]\nspeed_max_xy = nan\n')
    with pytest.raises(vp.ProfileError, match="speed_max_xy"):
        vp.load(str(bad))
    with pytest.raises(vp.ProfileError, match="unknown vehicle profile"):
        vp.load("ardupilot")
    part = tmp_path / "part.toml"                          # a partial profile on a built-in base
    part.write_text('base = "px4"\n[response]\ndrag = 0.5\n')
    p = vp.load(str(part))
    assert p.drag == 0.5 and p.delay == 0.24 and p.autopilot == "px4" and p.name == "part"
    part.write_text('base = "nope"\n')
    with pytest.raises(vp.ProfileError, match="base"):
        vp.load(str(part))
    with pytest.raises(vp.ProfileError, match="cannot read"):
        vp.load(str(tmp_path / "missing.toml"))


def test_config_vehicle_profile(tmp_path):
    assert Scenario().vehicle.profile == "arducopter"
    assert Scenario().with_overrides({"vehicle.profile": "px4"}).vehicle.profile == "px4"
    f = tmp_path / "mine.toml"
    vp.save(vp.load("px4").replace(name="mine", drag=0.5), str(f))
    assert Scenario().with_overrides({"vehicle.profile": str(f)}).vehicle.profile == str(f)
    with pytest.raises(ConfigError, match="vehicle.profile.*unknown vehicle profile"):
        Scenario().with_overrides({"vehicle.profile": "nope"})
    with pytest.raises(ConfigError, match="vehicle.profile.*cannot read"):
        Scenario().with_overrides({"vehicle.profile": str(tmp_path / "x.toml")})
    with pytest.raises(ConfigError, match="vehicle.boot"):
        Scenario().with_overrides({"vehicle.boot": "fast"})


def test_fit_axis_recovers_a_known_response():
    """The fit (pure numpy) on noise-free samples of the model's own equation."""
    h = 0.02
    t, a_sp, seg = [], [], []
    for s, (amp, dur) in enumerate([(1.0, 3.0), (3.0, 1.5), (6.0, 1.5), (10.0, 1.5), (20.0, 1.5)]):
        n = int(dur / h)
        t += list(np.arange(n) * h + 100 * s)
        a_sp += [amp] * n
        seg += [s] * n
    t, a_sp, seg = np.array(t), np.array(a_sp), np.array(seg)
    truth = dict(gain=0.9, drag=0.6, bias=0.0, delay=0.2, tau=0.05, jerk=math.inf, accel_max=8.0)
    v = vp.simulate_axis(t, a_sp, seg, **truth)
    f = vp.fit_axis(t, a_sp, v, seg)
    assert abs(f.gain - 0.9) < 0.03 and abs(f.drag - 0.6) < 0.03 and abs(f.delay - 0.2) <= 0.02
    assert abs(f.accel_max - 8.0) < 0.4 and f.rms < 0.02
    with pytest.raises(ValueError):
        vp.fit_axis(t, a_sp, v[:-1], seg)
    v[3] = np.nan
    with pytest.raises(ValueError):
        vp.fit_axis(t, a_sp, v, seg)


def test_vehicle_cli_profile_and_boot():
    import argparse

    from isac_ota.vehicle_sim import cli
    p = argparse.ArgumentParser()
    cli.add_arguments(p)
    srv = cli.build_server(p.parse_args(["--listen", "tcpin:127.0.0.1:0", "--profile", "px4"]))
    try:
        assert srv.px4 and srv.model.params.delay == 0.24 and srv.opt.ekf_ready_delay == 1.0
        assert not srv.opt.position_after_ekf
    finally:
        srv.close()
    srv = cli.build_server(p.parse_args(["--listen", "tcpin:127.0.0.1:0", "--profile", "arducopter", "--boot",
                                         "autopilot", "--tau", "0.1"]))
    try:
        assert not srv.px4 and srv.opt.ekf_ready_delay == 41.0 and srv.opt.ready_delay == 2.35
        assert srv.opt.mode_reset_at_ready and not srv.opt.sys_status
        assert srv.model.params.tau == 0.1 and srv.model.params.jerk_max_xy == 3.9
    finally:
        srv.close()
    with pytest.raises(SystemExit, match="unknown vehicle profile"):
        cli.build_server(p.parse_args(["--profile", "nope"]))
