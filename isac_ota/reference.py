"""Reference trajectories and the swarm's initial state.

A reference is a table x_ref (K+1, N, 6) with feed-forward accelerations a_ref (K, N, 3) that
satisfy x_ref[k+1] = Abar x_ref[k] + Bbar a_ref[k] exactly, so the state error e = x - x_ref
obeys the paper's error dynamics e_{k+1} = A e_k + B u_k when each UAV applies u_k + a_ref[k].
Kinds: ``formation`` (hold a grid at a fixed altitude) and ``paths`` (lines and circles at
constant heights, as in the paper's Fig. 8).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from isac_ota.math.dynamics import step
from isac_ota.math.rng import stream


def initial_state(scenario) -> np.ndarray:
    """(N, 6): x, y ~ U(init_xy_range), z = init_z, zero velocity (Table I)."""
    sw = scenario.swarm
    rng = stream(scenario.seed, "init")
    lo, hi = sw.init_xy_range
    x = np.zeros((sw.uavs, 6))
    x[:, :2] = rng.uniform(lo, hi, (sw.uavs, 2))
    x[:, 2] = sw.init_z
    return x


def formation_slots(n: int, spacing: float, center, altitude: float) -> np.ndarray:
    """(n, 3) square-ish grid of slots centred on ``center`` at ``altitude``."""
    cols = int(np.ceil(np.sqrt(n)))
    rows = int(np.ceil(n / cols))
    idx = np.arange(n)
    gx = (idx % cols - (cols - 1) / 2) * spacing + center[0]
    gy = (idx // cols - (rows - 1) / 2) * spacing + center[1]
    return np.column_stack([gx, gy, np.full(n, altitude)])


@dataclass(frozen=True)
class Reference:
    x: np.ndarray      # (K+1, N, 6)
    a: np.ndarray      # (K, N, 3) feed-forward accelerations
    kinds: tuple       # per UAV: 'hold', 'line' or 'circle'


def make_reference(scenario, periods: int | None = None) -> Reference:
    sw, ref = scenario.swarm, scenario.reference
    K = sw.periods if periods is None else periods
    n, dt = sw.uavs, sw.dt
    slots = formation_slots(n, ref.spacing, ref.center, ref.altitude)
    x = np.zeros((K + 1, n, 6))
    a = np.zeros((K, n, 3))
    x[0, :, :3] = slots
    if ref.kind == "formation":
        x[:] = x[0]
        return Reference(x, a, ("hold",) * n)
    rng = stream(scenario.seed, "reference")
    heading = rng.uniform(0, 2 * np.pi, n)
    is_circle = (np.arange(n) % 2) == 1
    v = ref.speed
    omega = v / ref.radius
    # lines: constant velocity along the heading; circles: start on the circle, tangent velocity
    x[0, :, 3] = v * np.cos(heading)
    x[0, :, 4] = v * np.sin(heading)
    t = np.arange(K) * dt
    for k in range(K):
        ak = np.zeros((n, 3))
        # centripetal feed-forward of the ideal circle at t_k (the table stays exact by construction)
        ph = heading[is_circle] - np.pi / 2 + omega * t[k]
        ak[is_circle, 0] = -omega * v * np.cos(ph)
        ak[is_circle, 1] = -omega * v * np.sin(ph)
        a[k] = ak
        x[k + 1] = step(x[k], ak, dt)
    kinds = tuple("circle" if c else "line" for c in is_circle)
    return Reference(x, a, kinds)
