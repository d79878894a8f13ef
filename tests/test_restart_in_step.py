"""Restarted air and BS rejoin in step with the agents (issue 15 section 2, the router host's restart).

The cores in memory on a fake clock: the channel emulator and the BS (the router's host) die mid-run and a new
air and BS start, with the START the coordinator answers (the period it last saw, its own view
stale: it lost the router too).  In lockstep the agents closed one period per phase timeout while
the channel emulator was gone, so after an outage longer than the look-ahead (8 periods) they were past the
restarted air's window: every frame rejected, no control ever again (measured in the namespaces:
4 of 9 runs).  Now an agent holds its period while the channel emulator's liveliness token is gone, sends that
period's POSE and uplink again when the channel emulator is back, and, behind an air that went on without it
(its own link was down), closes the periods the channel emulator already closed at once."""
import numpy as np

from deploy.inmemory import routes
from isac_ota.config import Scenario
from isac_ota.protocol import frames as fr
from isac_ota.protocol.schema import Kind


def _sc(**ov):
    base = {"swarm.uavs": 4, "bs.antennas_rx": 8, "bs.antennas_tx": 8, "downlink.mode": "ideal",
            "vehicle.backend": "integrator", "swarm.periods": 80, "emulation.phase_timeout_s": 0.5}
    base.update(ov)
    return Scenario().with_overrides(base)


class _World:
    """Air, BS and agents on a fake clock (10 ms a step); ``air_gone`` drops every frame to and from
    the channel emulator and the BS; ``cut`` = agents whose link is down (their frames and frames to them dropped)."""

    def __init__(self, sc, groups):
        from bs_controller.core import BSCore
        from channel_emulator.core import ChannelEmulatorCore
        from isac_ota.reference import initial_state
        from isac_ota.runtime.bus import dims_of
        from uav_agent.agent import AgentCore
        from uav_agent.vehicles.integrator import IntegratorVehicle

        self.sc, self.ChannelEmulatorCore, self.BSCore = sc, ChannelEmulatorCore, BSCore
        x0 = initial_state(sc)
        self.air, self.bs = ChannelEmulatorCore(sc, "r"), BSCore(sc, "r")
        self.agents = [AgentCore(sc, "r", list(range(lo, hi + 1)),
                                 {n: IntegratorVehicle(x0[n], sc.swarm.dt) for n in range(lo, hi + 1)},
                                 f"agent-{lo}-{hi}") for lo, hi in groups]
        self.seen_up = {a.sender: True for a in self.agents}   # what each agent's session sees of the channel emulator
        for a in self.agents:
            a.air_alive = (lambda s=a.sender: self.seen_up[s])
        self.dims = dims_of(sc)
        self.q: list = []
        self.air_gone = False
        self.cut: set = set()
        self.diag: dict = {}      # (agent, period) -> its DIAG
        self.top = -1             # the latest period of any agent / BS DIAG delivered (the coordinator's view)
        self.now = 0.0
        self.emit_all([(0, self.air.start(0.0, 0.0, {})), (0, self.bs.start(0.0, 0.0, {}))]
                      + [(a.sender, a.start(0.0, 0.0, {})) for a in self.agents])

    def emit_all(self, outs):
        for src, o in outs:
            self.emit(o, src)

    def emit(self, outs, src=None):
        from isac_ota.protocol import keys
        for _, f in outs:
            if src in self.cut or (src == "airbs" and self.air_gone):
                continue
            key = keys.key_for(f)
            if f.KIND == Kind.DIAG and f.sender.startswith("agent"):
                self.diag[(f.sender, f.period)] = f
            self.q.append((key, src, fr.decode(key, fr.encode(f), dims=self.dims[f.KIND])))

    def step(self):
        self.now += 0.01
        now = self.now
        batch, self.q = self.q, []   # one network hop a step: what was sent before this step
        to = routes("r", self.air, self.bs, self.agents)   # the current air and BS (restart_air_bs)
        for key, src, f in batch:
            k = f.KIND
            if k == Kind.DIAG and (f.sender == "bs" or f.sender.startswith("agent")):
                self.top = max(self.top, f.period)
            for receives, c in to:
                if not receives(key):
                    continue
                if c is self.air or c is self.bs:
                    if not self.air_gone:
                        self.emit(c.on_frame(f, now), "airbs")
                elif c.sender not in self.cut:
                    self.emit(c.on_frame(f, now), c.sender)
        if not self.air_gone:
            self.emit(self.air.poll(now), "airbs")
            self.emit(self.bs.poll(now), "airbs")
        for a in self.agents:
            self.emit(a.poll(now), a.sender)

    def run_until(self, cond, max_s):
        t_end = self.now + max_s
        while self.now < t_end and not cond():
            self.step()

    def restart_air_bs(self, k, k_bs=None):
        """A new air and BS with the START the coordinator answers: its period ``k`` (``k_bs`` for the
        BS when it asked later and the coordinator's view had moved on)."""
        self.air, self.bs = self.ChannelEmulatorCore(self.sc, "r"), self.BSCore(self.sc, "r")
        self.air_gone = False
        self.emit(self.air.start(self.now, 0.0, {"k": k}), "airbs")
        self.emit(self.bs.start(self.now, 0.0, {"k": k if k_bs is None else k_bs}), "airbs")

    def controlled(self, a, lo, hi):
        return [k for k in range(lo, hi) if (a.sender, k) in self.diag and not self.diag[(a.sender, k)].extra["a_missing"]]


def test_restarted_air_and_bs_rejoin_where_the_agents_are():
    """The channel emulator and the BS gone for 6 s = 12 phase timeouts (more than the 8-period look-ahead), then
    started again at the coordinator's (stale) period: the run completes with control in every
    period after the rejoin (was: the agents 12 periods ahead, every frame rejected, no control)."""
    sc = _sc()
    K = sc.swarm.periods
    w = _World(sc, [(0, 1), (2, 3)])
    w.run_until(lambda: w.air.low >= 10, 30)
    assert w.air.low >= 10
    w.air_gone = True
    for s in w.seen_up:
        w.seen_up[s] = False
    frontier = w.top + 1                       # the coordinator's view when it lost the router
    w.run_until(lambda: False, 6.0)
    at_agents = [a.dl.k if a.dl is not None else a.k for a in w.agents]
    assert max(at_agents) <= frontier + 1, (at_agents, frontier)   # held (was: ~12 periods further)
    w.restart_air_bs(frontier)
    w.run_until(lambda: False, 0.3)            # the new air's token shows a little after its START
    for s in w.seen_up:
        w.seen_up[s] = True
    w.run_until(lambda: all(a.done for a in w.agents), 120)
    assert all(a.done for a in w.agents), [(a.k, a.stats) for a in w.agents]
    for a in w.agents:
        ctl = w.controlled(a, frontier + 2, K)
        assert len(ctl) == K - frontier - 2, (a.sender, sorted(set(range(frontier + 2, K)) - set(ctl)))
        assert a.stats["held"] >= 1 and a.stats["resent"] >= 1, a.stats
    assert w.air.stats["rejected_window"] == 0, w.air.stats


def test_a_restarted_air_told_a_period_already_finished_joins_where_the_run_is():
    """The channel emulator's host dies just after its air finished period p; the coordinator (cut off with it) never
    saw p's DIAGs, so the restarted air asks START first and is told p, while the BS, asking a moment
    later when the agents' POSEs of p + 1 are in, is told p + 1.  Nobody sends period p again: the channel emulator's
    window (from its first unfinished period, p) stayed at p, it rejected every frame past p + 8 and no
    control reached a UAV again (measured in the namespaces: rejected_window 300, the run stopped after
    the 60 s control stall, 1 of 13 runs).  Now a restarted air's window starts at the first period it
    sees: control in every period from p + 3 on, nothing rejected."""
    sc = _sc()
    K = sc.swarm.periods
    w = _World(sc, [(0, 1), (2, 3)])
    w.run_until(lambda: w.air.low >= 12, 30)
    p = w.air.low - 1                          # just finished by the channel emulator that dies now
    w.air_gone = True
    for s in w.seen_up:
        w.seen_up[s] = False
    w.run_until(lambda: False, 3.0)
    w.restart_air_bs(p, k_bs=p + 1)
    w.run_until(lambda: False, 0.3)
    for s in w.seen_up:
        w.seen_up[s] = True
    w.run_until(lambda: all(a.done for a in w.agents), 120)
    assert all(a.done for a in w.agents), [(a.k, a.stats) for a in w.agents]
    assert w.air.stats["rejected_window"] == 0, w.air.stats
    for a in w.agents:
        ctl = w.controlled(a, p + 3, K)
        assert len(ctl) == K - p - 3, (a.sender, sorted(set(range(p + 3, K)) - set(ctl)))


def test_an_agent_cut_off_holds_then_catches_up_with_the_air():
    """An agent whose own link is down 3 s sees the channel emulator's token go too (its session lost the router):
    it holds; the channel emulator and the other agent go on (every period closed by the phase timeout).  When its
    link is back it closes the periods the channel emulator already closed at once and is in step again: control
    in every period from a few after its return."""
    sc = _sc()
    K = sc.swarm.periods
    w = _World(sc, [(0, 1), (2, 3)])
    w.run_until(lambda: w.air.low >= 10, 30)
    cut = w.agents[0].sender
    w.cut.add(cut)
    w.seen_up[cut] = False
    w.run_until(lambda: False, 3.0)
    back = w.air.low
    w.cut.discard(cut)
    w.seen_up[cut] = True
    w.run_until(lambda: all(a.done for a in w.agents), 120)
    assert all(a.done for a in w.agents)
    a0 = w.agents[0]
    ctl = w.controlled(a0, back + 3, K)
    assert len(ctl) == K - back - 3, sorted(set(range(back + 3, K)) - set(ctl))
    assert a0.stats["held"] == 1 and a0.stats["caught_up"] >= 1, a0.stats


def test_lockstep_without_an_outage_is_unchanged():
    """No outage: nothing held, resent or caught up; every period controlled."""
    sc = _sc(**{"swarm.periods": 30})
    w = _World(sc, [(0, 1), (2, 3)])
    w.run_until(lambda: all(a.done for a in w.agents), 60)
    for a in w.agents:
        assert a.stats["held"] == a.stats["resent"] == a.stats["caught_up"] == 0
        assert len(w.controlled(a, 0, 30)) == 30
    assert np.isfinite(w.now)


def test_a_restarted_agents_integrators_start_again_at_the_initial_state():
    """What a restarted agent's in-process integrator vehicles use when it rejoins: the vehicles are
    built again by uav_agent/vehicles/fleet.make_vehicles, so each UAV starts at its initial state
    (``reference.initial_state``), not where it was when the process died (that state died with it;
    a MAVLink vehicle keeps its own).  Its first POSE after the rejoin is that initial state, at the
    period the coordinator handed out, and control then applies to it in every period."""
    from isac_ota.reference import initial_state
    from uav_agent.agent import AgentCore
    from uav_agent.vehicles import fleet

    sc = _sc()
    K = sc.swarm.periods
    w = _World(sc, [(0, 1), (2, 3)])
    w.run_until(lambda: w.air.low >= 20, 30)
    old = w.agents[1]
    before = {n: old.vehicles[n].state().copy() for n in old.uavs}
    w.cut.add(old.sender)                      # killed: sends and hears nothing
    w.run_until(lambda: False, 2.0)
    frontier = w.top + 1
    vehicles, _ = fleet.make_vehicles(sc, [2, 3], "integrator", None)
    for v in vehicles.values():
        v.start(0.0)
    new = AgentCore(sc, "r", [2, 3], vehicles, old.sender)
    new.air_alive = lambda: True
    w.agents[1] = new
    w.cut.discard(old.sender)
    poses = []
    orig = w.emit

    def emit(outs, src=None):
        if src == new.sender:
            poses.extend(f for _, f in outs if f.KIND == Kind.POSE_BATCH)
        orig(outs, src)

    w.emit = emit
    emit(new.start(w.now, 0.0, {"k": frontier}), new.sender)
    w.run_until(lambda: all(a.done for a in w.agents), 120)
    assert all(a.done for a in w.agents)
    first = poses[0]
    assert first.period == frontier and new.stats["joined_at"] == frontier
    x0 = initial_state(sc)
    assert np.array_equal(first.states, x0[[2, 3]])                    # the initial state again
    assert not np.allclose(first.states, np.array([before[2], before[3]]))   # not where it was
    ctl = w.controlled(new, frontier + 2, K)
    assert len(ctl) == K - frontier - 2, sorted(set(range(frontier + 2, K)) - set(ctl))
