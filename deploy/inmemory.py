"""The in-memory deployment: the channel emulator, BS and agent cores wired in memory: every frame through encode -> decode on its key, as
over Zenoh, in lockstep.

Two uses: tests (the distributed cores reproduce ``simulate`` bit for bit without a network), and
the real-time warm-up (the CLI hands ``warm_up`` to every role, ``isac_ota.runtime.role.warm_up_role``):
before announcing itself, every role process runs two periods of the whole
loop on a throwaway copy of its scenario, so the first real periods do not pay Python's and the
libraries' first-call costs (imports inside functions, LAPACK dispatch, protobuf descriptors, the
solver's code paths).  Measured at N=50 with the SCA downlink: periods 0-2 missed their deadline
without it.
"""
from __future__ import annotations

import time

import numpy as np

from bs_controller.core import BSCore
from channel_emulator.core import ChannelEmulatorCore
from isac_ota.protocol import frames as fr
from isac_ota.protocol import keys
from isac_ota.protocol.rejects import RejectCounter
from isac_ota.protocol.schema import Kind
from isac_ota.reference import initial_state
from isac_ota.runtime.bus import dims_of
from uav_agent.agent import AgentCore
from uav_agent.vehicles.integrator import IntegratorVehicle


def routes(run: str, air, bs, agents) -> list:
    """``(receives, core)`` for the channel emulator, the BS and each agent, in the order the in-memory
    deployments hand a frame over: ``receives(key)`` is whether the core's process subscribes to the key
    over Zenoh (``keys.subscriptions`` of its role; an agent: its UAVs and its process id)."""
    out = [(keys.matcher(keys.subscriptions("air", run)), air), (keys.matcher(keys.subscriptions("bs", run)), bs)]
    return out + [(keys.matcher(keys.subscriptions("agent", run, uavs=a.uavs, process=a.sender)), a) for a in agents]


def run_cores(sc, groups=None, run: str = "warmup"):
    """The channel emulator, BS and agents (one per UAV range ``groups``, default one agent for all) as pure cores.
    Returns (states (K+1, N, 6), (air, bs, agents), kinds seen, rejected frames)."""
    N, K = sc.swarm.uavs, sc.swarm.periods
    groups = groups or ((0, N - 1),)
    x0 = initial_state(sc)
    air, bs = ChannelEmulatorCore(sc, run), BSCore(sc, run)
    agents = []
    for lo, hi in groups:
        ids = list(range(lo, hi + 1))
        veh = {n: IntegratorVehicle(x0[n], sc.swarm.dt) for n in ids}
        agents.append(AgentCore(sc, run, ids, veh, f"agent-{lo}-{hi}"))
    states = np.full((K + 1, N, 6), np.nan)
    dims = dims_of(sc)
    rej = RejectCounter("warmup")
    seen: dict = {}
    queue = []
    to = routes(run, air, bs, agents)

    def emit(outs):
        for _, f in outs:
            key = keys.key_for(f)
            g = rej.decode(key, fr.encode(f, validate=False), dims=dims[f.KIND], key=key)
            if g is not None:
                queue.append((key, g))

    emit(bs.start(0.0))
    for a in agents:
        emit(a.start(0.0))
    emit(air.start(0.0))
    steps = 0
    while queue and steps < 200_000 * max(1, K):
        steps += 1
        key, f = queue.pop(0)
        seen[f.KIND] = seen.get(f.KIND, 0) + 1
        k = f.KIND
        if k == Kind.POSE:
            states[f.period, f.uav] = f.state
        elif k == Kind.POSE_BATCH:
            states[f.period, f.uavs] = f.states
        for receives, core in to:
            if receives(key):
                emit(core.on_frame(f, 0.0))
    return states, (air, bs, agents), seen, rej.total


def warm_up(sc, periods: int = 2) -> float:
    """Run ``periods`` lockstep periods of the whole loop in memory on a copy of ``sc`` (same sizes,
    downlink, batching; integrator vehicles, no impairments); returns the seconds it took.  Nothing
    leaves the process and the real run's state is untouched (separate core instances; the random
    streams are keyed by seed and period, not global)."""
    t = time.perf_counter()
    ws = sc.with_overrides({"swarm.periods": periods, "emulation.clock": "lockstep",
                            "vehicle.backend": "integrator", "emulation.ul_loss": 0.0,
                            "emulation.dl_loss": 0.0, "emulation.ul_uav_loss": 0.0,
                            "emulation.latency_ms": 0.0, "emulation.jitter_ms": 0.0,
                            "emulation.link_overrides": ""})
    run_cores(ws)
    return time.perf_counter() - t
