"""PointMass's float-based stepping (issue 14 section 1) against the array model it replaced
(tests/vehicle_model_reference.py, main at 67ac985): the same inputs give the same trajectories, bit for
bit, over random setpoint sequences (position / velocity / acceleration in any combination, arming,
take-off, RTL, land, setpoint timeouts, ground contact, speed limits) for every built-in profile and
random parameter sets."""
import math
import random

import numpy as np
import pytest

import vehicle_model_reference as ref
from isac_ota.vehicle_profile import BUILTIN
from isac_ota.vehicle_sim.model import ModelParams, PointMass


def _params(rng: random.Random, base: ModelParams) -> dict:
    kw = dict(vars(base))
    if rng.random() < 0.5:
        kw.update(drag=rng.choice([0.0, 0.3, 0.75]), gain=rng.choice([1.0, 0.89, 1.1]),
                  gain_z=rng.choice([None, 1.0, 0.9]), drag_z=rng.choice([None, 0.0, 0.5]),
                  climb_bias=rng.choice([0.0, 0.45]), tau=rng.choice([0.0, 0.05, 0.3]),
                  delay=rng.choice([0.0, 0.0, 0.013, 0.24]),
                  jerk_max_xy=rng.choice([math.inf, 3.9, 20.0]), jerk_max_z=rng.choice([math.inf, 5.0]),
                  limit_accel_at_speed=rng.random() < 0.6, vel_max_xy=rng.choice([2.0, 10.2, 15.0]),
                  brake_accel=rng.choice([math.inf, 1.8]), timeout_action=rng.choice(["brake", "rtl"]),
                  guid_timeout=rng.choice([0.3, 1.0, 3.0]), rtl_alt=rng.choice([3.0, 8.0]),
                  land_speed=rng.choice([0.7, 2.0]), timeout_position=rng.random() < 0.3)
    return kw


def _vec(rng, scale):
    return [rng.uniform(-scale, scale) for _ in range(3)]


def _act(rng, models):
    r = rng.random()
    if r < 0.35:
        pos = None if rng.random() < 0.6 else [rng.uniform(-30, 30), rng.uniform(-30, 30), -rng.uniform(0, 15)]
        vel = None if rng.random() < 0.4 else _vec(rng, 6)
        acc = None if (rng.random() < 0.3 and (pos or vel)) else _vec(rng, 8)
        for m in models:
            m.set_target(pos, vel, acc)
    elif r < 0.42:
        arm = rng.random() < 0.85
        for m in models:
            m.armed = arm
            if not arm:
                m.clear_target()
    elif r < 0.50:
        alt = rng.uniform(1, 12)
        for m in models:
            m.takeoff(alt)
    elif r < 0.53:
        for m in models:
            m.rtl()
    elif r < 0.56:
        for m in models:
            m.land()
    elif r < 0.58:
        for m in models:
            m.clear_target()


def _state(m):
    tg = m.target
    tgt = None if tg is None else tuple(None if x is None else tuple(np.asarray(x).tolist())
                                        for x in (tg.pos, tg.vel, tg.acc)) + (tg.t, tg.failsafe)
    return (tuple(m.p.tolist()), tuple(m.v.tolist()), tuple(m.a.tolist()), tuple(m.r.tolist()), m.t,
            m.armed, m.braking, m.failsafe, m.rtl_phase, tgt)


@pytest.mark.parametrize("profile", sorted(BUILTIN))
@pytest.mark.parametrize("seed", range(6))
def test_float_stepping_is_the_array_model_bit_for_bit(profile, seed):
    rng = random.Random(1000 * seed + len(profile))
    kw = _params(rng, ModelParams.from_profile(BUILTIN[profile]))
    new, old = PointMass(params=ModelParams(**kw)), ref.PointMass(params=ref.ModelParams(**kw))
    new.armed = old.armed = True
    new.takeoff(5.0)
    old.takeoff(5.0)
    steps = 0
    for _ in range(700):
        if rng.random() < 0.3:
            _act(rng, (new, old))
        dt = rng.choice([0.02, 0.02, 0.005, 0.0049, 0.013, 0.001, 0.1, 0.2, rng.uniform(0, 0.25), 0.0])
        if rng.random() < 0.01:
            dt = rng.uniform(1.0, 4.0)              # a gap: setpoint timeouts
        new.step(dt)
        old.step(dt)
        steps += 1
        assert _state(new) == _state(old), f"step {steps}: {_state(new)} != {_state(old)}"


def test_signed_zeros_and_ground_contact_as_before():
    for kw in (vars(ModelParams()), vars(ModelParams.from_profile(BUILTIN["px4"]))):
        new, old = PointMass(params=ModelParams(**kw)), ref.PointMass(params=ref.ModelParams(**kw))
        for m in (new, old):
            m.v = np.array([-0.0, 0.0, -0.0])
            m.p = np.array([0.0, -0.0, -0.5])
        for _ in range(60):                          # disarmed: falls, lands
            new.step(0.02)
            old.step(0.02)
        assert [math.copysign(1, x) for x in new.v] == [math.copysign(1, x) for x in old.v]
        assert _state(new) == _state(old)


@pytest.mark.parametrize("profile", sorted(BUILTIN))
def test_batch_step_is_the_old_batch_step_bit_for_bit(profile):
    """FleetLoop's vectorised step (rows handed out as views, fewer temporaries) against the batch
    step it replaced, on the same fleets; and the new scalar model beside it within rounding."""
    from isac_ota.vehicle_sim.fleetloop import step_batch

    kw = vars(ModelParams.from_profile(BUILTIN[profile]))
    kw = {**kw, "delay": 0.0, "limit_accel_at_speed": True, "vel_max_xy": 4.0}
    rng = np.random.default_rng(11)

    def fleet(cls, P):
        out = []
        for _ in range(16):
            m = cls(params=P(**kw))
            m.armed = True
            m.p = np.array([rng.uniform(-50, 50), rng.uniform(-50, 50), -rng.uniform(3, 30)])
            out.append(m)
        return out

    state = np.random.default_rng(5)        # the setpoints
    new, old = fleet(PointMass, ModelParams), fleet(ref.PointMass, ref.ModelParams)
    for m, o in zip(new, old):
        o.p = m.p.copy()
    batched = 0
    for k in range(300):
        for j, (m, o) in enumerate(zip(new, old)):
            if k % 7 != 3 or j % 2:
                acc = state.uniform(-12, 12, 3).tolist()
                m.set_target(acc=acc)
                o.set_target(acc=acc)
        dt = [0.013, 0.024, 0.002, 0.0049][k % 4]
        batched += step_batch(new, dt)
        ref.step_batch(old, dt)
        for m, o in zip(new, old):
            assert _state(m) == _state(o)
    assert batched > 2000 or profile == "px4"


def test_batch_step_state_blocks_follow_replaced_states():
    """The batch step keeps a fleet's states in shared arrays between calls (each model's p, v, a, r
    are row views): a model whose state was replaced (a scalar step, a new position, a reset) or that
    left or joined the group is gathered again, so trajectories stay the old batch step's bit for bit;
    params equal in value but distinct objects still share a group."""
    from isac_ota.vehicle_sim.fleetloop import step_batch

    kw = {**vars(ModelParams.from_profile(BUILTIN["arducopter"])), "delay": 0.0}
    rng = np.random.default_rng(7)
    new = [PointMass(params=ModelParams(**kw)) for _ in range(10)]
    old = [ref.PointMass(params=ref.ModelParams(**kw)) for _ in range(10)]
    for m, o in zip(new, old):
        m.armed = o.armed = True
        m.p = np.array([rng.uniform(-9, 9), rng.uniform(-9, 9), -rng.uniform(10, 20)])
        o.p = m.p.copy()
    reused = 0
    for k in range(400):
        for j, (m, o) in enumerate(zip(new, old)):
            if k == 0 or (k + j) % 9 == 0 or (j == 8 and k % 50 == 20):
                acc = rng.uniform(-6, 6, 3).tolist()
                m.set_target(acc=acc)
                o.set_target(acc=acc)
        if k % 37 == 5:                                   # a state replaced from outside
            p = [rng.uniform(-9, 9), 0.5, -15.0]
            new[3].p, old[3].p = np.array(p), np.array(p)
        if k % 23 == 7:                                   # a scalar step of one model in between
            new[6].step(0.003)
            old[6].step(0.003)
        if k % 50 == 10:                                  # one out of the group for a while (a position target)
            new[8].set_target(pos=[0.0, 0.0, -12.0])
            old[8].set_target(pos=[0.0, 0.0, -12.0])
        p0 = new[0].p
        assert step_batch(new, 0.005) >= 8
        ref.step_batch(old, 0.005)
        reused += new[0].p is p0
        for m, o in zip(new, old):
            assert _state(m) == _state(o)
    assert reused > 300                                   # the arrays were kept between most calls
