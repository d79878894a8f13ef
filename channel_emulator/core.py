"""The channel emulator (role id ``air``) as a pure per-period state machine (no network; unit-tested directly).

``ChannelEmulatorCore.on_frame(frame, now)`` and ``ChannelEmulatorCore.poll(now)`` return ``[(due_time, frame), ...]``:
frames to publish at (or after) ``due_time`` (latency emulation); the process loop keeps them in
a heap and publishes them in (due, insertion) order.

Per period k:

* POSE (k, n) from every UAV -> channels ``draw_channels(scenario, positions, k)`` -> the
  CHANNEL_STATE for the BS (``controller.channel_estimate``: perfect or with estimation error).
* UPLINK_TX (k, t, n) from every UAV and BS_RADAR_TX (k, t) from the BS -> slot t closes ->
  ``air_uplink_slot(H_ul, tx[:, t], G, radar[:, t], noise[:, t])`` -> BS_RX (k, t) unless the
  'ul' link loses it.  A UAV whose transmission is lost ('ul/<n>') or missing at the phase close
  contributes 0.  When all 6 slots are closed the channel emulator publishes its DIAG with ``phase_end``
  (``PhaseEnd(Phase.UL, sent=`` the slots it delivered``)``): the BS's end-of-phase marker, so a lost slot never costs
  a timeout (Zenoh does not order frames across keys, so the marker lists what to expect).
* DL_TX (k, t) from the BS -> ``air_downlink_slot(H_dl, zeta, noise)`` -> UAV_RX (k, t, n) for
  every UAV (unless 'dl/<n>' loses it) and ``air_echo_slot`` -> ECHO (k, t); after the 3 slots a
  DIAG with ``PhaseEnd(Phase.DL, lost=((uav, slot), ...), slots, echo)`` closes the
  downlink: the agents' and the BS's end-of-phase marker.

Phases close when complete, or at their deadline: lockstep ``phase_timeout_s`` after the phase
opened; realtime on the wall-clock schedule (``rt_ul_close``, ``rt_apply`` fractions of dt from
the period start ``t0 + k dt``).  A frame for a closed phase is late: counted and dropped.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from isac_ota import controller as ctl
from isac_ota.math.channels import draw_channels, draw_nlos
from isac_ota.protocol.frames import (PERIOD_LOOKAHEAD, BsRx, BsRxBatch, ChannelState, Diag, Echo, PhaseEnd, UavRx,
                                      UavRxBatch)
from isac_ota.protocol.schema import Kind, Phase
from isac_ota.reference import initial_state
from isac_ota.runtime.schedule import Schedule

from .impairments import Impairments

UL, DL = ctl.UL_SLOTS, ctl.DL_SLOTS


@dataclass
class DlSlot:
    """One slot of a DL_TX_BATCH, handled as the DL_TX it replaces."""
    slot: int
    samples: np.ndarray
    a: complex


@dataclass
class _Period:
    k: int
    opened: float
    n: int
    poses: dict = field(default_factory=dict)
    ch: object = None
    noise_ul: np.ndarray | None = None
    tx: np.ndarray | None = None           # (N, 6) complex64
    have: np.ndarray | None = None         # (N, 6) bool: arrived (or lost on its link)
    radar: dict = field(default_factory=dict)
    ul_closed: list = field(default_factory=lambda: [False] * UL)
    ul_done: bool = False
    ul_done_at: float = 0.0
    dl_seen: list = field(default_factory=lambda: [False] * DL)
    dl_done: bool = False
    last_due: float = 0.0
    ul_lost_slots: int = 0
    ul_uav_lost: int = 0
    ul_missing: int = 0
    dl_lost: int = 0
    ul_sent: list = field(default_factory=list)     # uplink slots delivered to the BS
    dl_lost_pairs: list = field(default_factory=list)  # [uav, slot] downlink samples lost
    echo_sent: list = field(default_factory=list)
    ul_batch: list = field(default_factory=list)    # batch mode: (slot, r, due) delivered slots
    z_dl: np.ndarray | None = None                  # (N, 3) complex64: downlink samples (batched agents)
    rx_dl: np.ndarray | None = None                 # (N, 3) bool: delivered to a batched agent
    due_dl: np.ndarray | None = None                # (N,) latest due time of UAV n's samples
    scale_dl: np.ndarray | None = None              # (3,) complex128: the slots' receive scaling


class ChannelEmulatorCore:
    def __init__(self, scenario, run: str, sender: str = "air"):
        self.sc = scenario
        self.run = run
        self.sender = sender
        self.N = scenario.swarm.uavs
        self.dt = scenario.swarm.dt
        self.em = scenario.emulation
        self.realtime = self.em.clock == "realtime"
        self.ideal = scenario.downlink.mode == "ideal"
        self.imp = Impairments(self.em, scenario.seed)
        self.t0: float | None = None           # realtime schedule origin (wall clock, s)
        self.periods: dict[int, _Period] = {}
        self.finished: set[int] = set()        # finished periods (forgotten; later frames are late)
        self.floor = 0                         # every period < floor is finished
        self.last_pos = initial_state(scenario)[:, :3].copy()
        self.batch = bool(getattr(self.em, "batch", False))   # BS_RX_BATCH to the BS
        self.groups: dict[str, np.ndarray] = {}   # batched agent process -> its UAVs (UAV_RX_BATCH)
        self.batched = np.zeros(self.N, bool)     # UAV n is hosted by a batched agent
        self.ul_links = [f"ul/{n}" for n in range(self.N)]
        self.dl_links = [f"dl/{n}" for n in range(self.N)]
        self.K = scenario.swarm.periods
        self.low = 0                           # the first period not finished (the run's window starts here)
        # started again mid-run (START with the period ``k`` the coordinator saw): until the first period
        # opens here, ``low`` is that guess.  The coordinator lost the router with this host, so k can be a
        # period the channel emulator replaced here had finished and nobody sends again: the first
        # period that opens is where the run is (lockstep: a frame of k + 1 exists only after k's downlink)
        self.joining = False
        self.owner: list | None = None         # the run's roster: UAV n -> the agent process hosting it
        self.stats = {"ul_lost_slots": 0, "ul_uav_lost": 0, "ul_missing": 0, "dl_lost": 0,
                      "late": 0, "periods_ul": 0, "periods_dl": 0, "dl_without_channel": 0,
                      "rejected_window": 0, "rejected_roster": 0, "stale": 0, "drawn_ahead": 0}
        self._ahead: dict[int, tuple] = {}     # period -> (NLoS part, uplink noise) drawn ahead (``idle``)
        self._drawn = -1                       # the last period whose channels were drawn

    # -- run control --------------------------------------------------------------------------
    started = True   # the channel emulator reacts to frames from the start; START only sets the schedule

    def start(self, now: float, t0: float | None = None, config: dict | None = None) -> list:
        """START: the schedule origin t0; from the launcher also the roster ({agent process: [lo, hi]})
        and, for a restarted channel emulator, the period the run is at (``k``): its window starts there."""
        self.t0 = now if t0 is None else t0
        config = config or {}
        if config.get("roster"):
            self.set_roster(config["roster"])
        k = config.get("k")
        if isinstance(k, int) and 0 <= k <= self.K and k > self.low:
            self.low = self.floor = k
            self.joining = True
        return []

    def set_roster(self, roster: dict) -> None:
        owner = [None] * self.N
        for proc, (lo, hi) in roster.items():
            for n in range(max(0, int(lo)), min(self.N - 1, int(hi)) + 1):
                owner[n] = str(proc)
        self.owner = owner

    def _in_window(self, k: int, now: float) -> bool:
        """Frames of periods beyond K or far ahead of the run (lockstep: of the first unfinished
        period; real time: of the schedule) are absurd: rejected, counted, no state moves."""
        if k >= self.K:
            return False
        ahead = self.low
        if self.realtime and self.t0 is not None:
            ahead = max(ahead, int((now - self.t0) // self.dt))
        return k <= ahead + PERIOD_LOOKAHEAD

    def _stale(self, k: int, now: float) -> bool:
        """Real time: a frame for a period not open here whose downlink closed by the schedule before
        the frame came (the channel emulator was frozen, SIGSTOP or a stalled VM, and works off its inbox): its
        period is over for every other role; opening it would draw its channel and send a
        CHANNEL_STATE nobody waits for, for each of the backlog's periods, while the live ones miss."""
        if not self.realtime or self.t0 is None or k in self.periods:
            return False
        return now >= self._start(k) + 0.5 * (self.em.rt_dl_deadline + self.em.rt_apply) * self.dt

    def _sender_ok(self, f) -> bool:
        """With a roster: a UAV's frames only from the agent process hosting it."""
        if self.owner is None:
            return True
        if f.KIND in (Kind.POSE, Kind.UPLINK_TX):
            return 0 <= f.uav < self.N and self.owner[f.uav] == f.sender
        if f.KIND in (Kind.POSE_BATCH, Kind.UPLINK_BATCH):
            return all(0 <= n < self.N and self.owner[n] == f.sender for n in f.uavs.tolist())
        return True

    @property
    def done(self) -> bool:
        return self.stats["periods_dl"] >= self.sc.swarm.periods and not self.periods

    # -- schedule ---------------------------------------------------------------------------
    def _start(self, k: int) -> float | None:
        return None if self.t0 is None else Schedule(self.t0, self.dt, self.em).start(k)

    def ul_deadline(self, p: _Period) -> float:
        if self.realtime and self.t0 is not None:
            return Schedule(self.t0, self.dt, self.em).ul_close(p.k)
        return p.opened + self.em.phase_timeout_s

    def dl_deadline(self, p: _Period) -> float:
        if self.realtime and self.t0 is not None:
            return Schedule(self.t0, self.dt, self.em).dl_close(p.k)
        return p.ul_done_at + self.em.phase_timeout_s

    def _period(self, k: int, now: float) -> _Period | None:
        if k < self.floor or k in self.finished:
            return None
        p = self.periods.get(k)
        if p is None:
            if self.joining:
                self.joining = False
                if k > self.low:   # the START's k was finished before the restart: the window starts here
                    self.low = self.floor = k
            p = _Period(k, now, self.N)
            p.tx = np.zeros((self.N, UL), ctl.WIRE)
            p.have = np.zeros((self.N, UL), bool)
            self.periods[k] = p
        return p

    # -- input --------------------------------------------------------------------------------
    def on_frame(self, f, now: float) -> list:
        kind = f.KIND
        if kind == Kind.CONTROL:
            return []
        if not self._in_window(f.period, now):
            if not (f.period == self.K and kind in (Kind.POSE, Kind.POSE_BATCH)):   # final POSE (K): not ours
                self.stats["rejected_window"] += 1
            return []
        if not self._sender_ok(f):
            self.stats["rejected_roster"] += 1
            return []
        if self._stale(f.period, now):   # counted, no state (no channel draw) for a period already over
            self.stats["stale"] += f.samples.size if kind == Kind.UPLINK_BATCH else 1
            return []
        p = self._period(f.period, now)
        if p is None:   # a batch's samples count one each, as the frames they replace
            self.stats["late"] += f.samples.size if kind == Kind.UPLINK_BATCH else 1
            return []
        out: list = []
        if kind == Kind.POSE:
            if p.ch is None and 0 <= f.uav < self.N:
                p.poses[f.uav] = np.asarray(f.state[:3], float)
                if len(p.poses) == self.N:
                    out += self._channels(p, now)
        elif kind == Kind.POSE_BATCH:
            if not self._group(f):
                return []
            if p.ch is None:
                for i, n in enumerate(f.uavs.tolist()):
                    p.poses[n] = np.asarray(f.states[i, :3], float)
                if len(p.poses) == self.N:
                    out += self._channels(p, now)
        elif kind == Kind.UPLINK_BATCH:
            if not self._group(f):
                return []
            self._uplink_batch(p, f)
        elif kind == Kind.DL_TX_BATCH:
            if p.dl_done or all(p.dl_seen):
                self.stats["late"] += 1
                return []
            res: list = []
            for t in range(DL):
                if not p.dl_seen[t]:
                    res += self._downlink(p, DlSlot(t, f.samples[:, t], complex(f.scale[t])), now)
            # the agents' samples before the BS's echoes (same due time: the loop sends in list order): the
            # agents apply at rt_apply, on the period's critical path; the echo is sensed by the period's end
            out += sorted(res, key=lambda o: o[1].KIND == Kind.ECHO)   # stable: otherwise in order
        elif kind == Kind.UPLINK_TX:
            if p.ul_done or p.ul_closed[f.slot] or not 0 <= f.uav < self.N:
                self.stats["late"] += 1
            elif not p.have[f.uav, f.slot]:
                p.have[f.uav, f.slot] = True
                if self.imp.lost(f"ul/{f.uav}", f.period, f.slot):
                    p.ul_uav_lost += 1
                else:
                    p.tx[f.uav, f.slot] = f.sample
        elif kind == Kind.BS_RADAR_TX:
            if p.ul_done or p.ul_closed[f.slot]:
                self.stats["late"] += 1
            else:
                p.radar[f.slot] = f.samples
        elif kind == Kind.BS_RADAR_TX_BATCH:   # each slot as the BS_RADAR_TX it replaces
            for t in range(UL):
                if p.ul_done or p.ul_closed[t]:
                    self.stats["late"] += 1
                elif t not in p.radar:
                    p.radar[t] = f.samples[:, t]
        elif kind == Kind.DL_TX:
            if p.dl_done or p.dl_seen[f.slot]:
                self.stats["late"] += 1
                return []
            out += self._downlink(p, f, now)
        else:
            return []
        out += self._advance(p, now)
        return out

    def _group(self, f) -> bool:
        """Register the batched agent process ``f.sender`` hosting ``f.uavs`` (False: bad UAV ids)."""
        g = self.groups.get(f.sender)
        if g is None or not np.array_equal(g, f.uavs):
            if f.uavs[-1] >= self.N:
                self.stats["late"] += 1
                return False
            self.groups[f.sender] = np.asarray(f.uavs, np.int64)
            self.batched[f.uavs] = True
        return True

    def _uplink_batch(self, p: _Period, f) -> None:
        """A batch's (uav, slot) samples, each as if it came in its own UPLINK_TX: a sample of a
        closed slot is late (counted, dropped); each draws its own 'ul/<n>' loss."""
        rows = np.asarray(f.uavs, np.int64)   # strictly increasing (the frame's check)
        if not len(rows):
            return
        if p.ul_done:
            self.stats["late"] += UL * len(rows)
            return
        closed = np.asarray(p.ul_closed, bool)
        self.stats["late"] += int(closed.sum()) * len(rows)
        new = ~p.have[rows] & ~closed          # (uav, slot) pairs this batch is the first to bring
        p.have[rows] |= new
        lost = self.imp.lost_matrix([self.ul_links[n] for n in rows.tolist()], f.period) & new
        p.ul_uav_lost += int(lost.sum())
        i, t = np.nonzero(new & ~lost)
        p.tx[rows[i], t] = f.samples[i, t]

    # -- uplink -------------------------------------------------------------------------------
    def _channels(self, p: _Period, now: float) -> list:
        pos = self.last_pos.copy()
        for n, xyz in p.poses.items():
            pos[n] = xyz
        self.last_pos = pos
        nlos, noise = self._ahead.pop(p.k, (None, None))
        p.ch = draw_channels(self.sc, pos, p.k, nlos=nlos)
        p.noise_ul = ctl.uplink_noise(self.sc, p.k) if noise is None else noise
        self._drawn = max(self._drawn, p.k)
        csi = ctl.channel_estimate(self.sc, p.ch, p.k)
        frame = ChannelState(self.run, p.k, 0, self.sender, 0, csi.H_ul, csi.H_dl, csi.G,
                             float(self.sc.channel.csi_error_std))
        return [(now, frame)]

    def _advance(self, p: _Period, now: float, force: bool = False) -> list:
        """Close every uplink slot that is complete (or all of them when forced)."""
        out: list = []
        if p.ul_done:
            return out
        if force and p.ch is None:
            out += self._channels(p, now)   # missing poses: last known positions
        if p.ch is None:
            return out
        for t in range(UL):
            if p.ul_closed[t]:
                continue
            complete = t in p.radar and bool(p.have[:, t].all())
            if not (complete or force):
                break   # slots close in order
            p.ul_closed[t] = True
            missing = int((~p.have[:, t]).sum())
            p.ul_missing += missing
            radar = p.radar.get(t)
            if radar is None:
                radar = np.zeros(self.sc.bs.antennas_tx, ctl.WIRE)
            r = ctl.air_uplink_slot(p.ch.H_ul, p.tx[:, t], p.ch.G, radar, p.noise_ul[:, t])
            if self.imp.lost("ul", p.k, t):
                p.ul_lost_slots += 1
                continue
            due = now + self.imp.delay_s("ul", p.k, t)
            p.last_due = max(p.last_due, due)
            p.ul_sent.append(t)
            if self.batch:
                p.ul_batch.append((t, r, due))
            else:
                out.append((due, BsRx(self.run, p.k, t, self.sender, 0, r)))
        if all(p.ul_closed) and p.ul_batch:   # one BS_RX_BATCH with every delivered slot
            slots = np.array([t for t, _, _ in p.ul_batch], np.int64)
            R = np.column_stack([r for _, r, _ in p.ul_batch])
            out.append((max(d for _, _, d in p.ul_batch), BsRxBatch(self.run, p.k, 0, self.sender, 0, slots, R)))
            p.ul_batch = []
        if all(p.ul_closed):
            p.ul_done = True
            p.ul_done_at = now
            p.tx = p.have = None
            for name, v in (("ul_lost_slots", p.ul_lost_slots), ("ul_uav_lost", p.ul_uav_lost),
                            ("ul_missing", p.ul_missing)):
                self.stats[name] += v
            self.stats["periods_ul"] += 1
            end = PhaseEnd(Phase.UL, sent=tuple(p.ul_sent), uav_lost=p.ul_uav_lost, missing=p.ul_missing,
                           late_total=self.stats["late"])
            d = Diag(self.run, p.k, 0, self.sender, 0, lost_slots=p.ul_lost_slots,
                     lost_slots_total=self.stats["ul_lost_slots"], phase_end=end)
            out.append((max(now, p.last_due), d))
        return out

    # -- downlink -----------------------------------------------------------------------------
    def _downlink(self, p: _Period, f, now: float) -> list:
        out: list = []
        p.dl_seen[f.slot] = True
        if p.ch is None:
            self.stats["dl_without_channel"] += 1
        else:
            t, k = f.slot, p.k
            zeta = f.samples
            if self.ideal:
                z = ctl.wire(zeta)
            else:
                z = ctl.air_downlink_slot(p.ch.H_dl, zeta, ctl.downlink_noise(self.sc, k, self.N)[:, t])
            if self.groups and p.z_dl is None:
                p.z_dl = np.zeros((self.N, DL), ctl.WIRE)
                p.rx_dl = np.zeros((self.N, DL), bool)
                p.due_dl = np.full(self.N, now)
                p.scale_dl = np.zeros(DL, complex)
            if p.scale_dl is not None:
                p.scale_dl[t] = f.a
            # every UAV's sample at once: its 'dl/<n>' loss and delay for this slot
            lost = self.imp.lost_matrix(self.dl_links, k)[:, t]
            due = now + self.imp.delays_s(self.dl_links, k)[:, t]
            for n in np.flatnonzero(lost).tolist():
                p.dl_lost += 1
                p.dl_lost_pairs.append([n, t])
            ok = ~lost
            if ok.any():
                p.last_due = max(p.last_due, float(due[ok].max()))
            bat = ok & self.batched   # go out in their agent's UAV_RX_BATCH when the downlink closes
            if bat.any():
                p.z_dl[bat, t] = z[bat]
                p.rx_dl[bat, t] = True
                p.due_dl[bat] = np.maximum(p.due_dl[bat], due[bat])
            for n in np.flatnonzero(ok & ~self.batched).tolist():
                out.append((float(due[n]), UavRx(self.run, k, t, self.sender, 0, complex(z[n]), n, complex(f.a))))
            if not self.ideal and not self.imp.lost("echo", k, t):
                echo = ctl.air_echo_slot(p.ch.G, zeta, ctl.echo_noise(self.sc, k)[:, t])
                due = now + self.imp.delay_s("echo", k, t)
                p.last_due = max(p.last_due, due)
                p.echo_sent.append(t)
                out.append((due, Echo(self.run, k, t, self.sender, 0, echo)))
        if all(p.dl_seen):
            out += self._close_dl(p, now)
        return out

    def _close_dl(self, p: _Period, now: float) -> list:
        out = []
        if p.z_dl is not None:   # one UAV_RX_BATCH per batched agent process
            for agent, uavs in self.groups.items():
                fr = UavRxBatch(self.run, p.k, 0, self.sender, 0, agent, uavs, p.z_dl[uavs], p.scale_dl.copy(),
                                p.rx_dl[uavs])
                out.append((max(now, float(p.due_dl[uavs].max())), fr))
            p.z_dl = p.rx_dl = None
        return out + self._close_dl_marker(p, now)

    def _close_dl_marker(self, p: _Period, now: float) -> list:
        p.dl_done = True
        self.finished.add(p.k)   # the window moves on at once, not at the next poll
        while self.low in self.finished:
            self.low += 1
        self.stats["dl_lost"] += p.dl_lost
        self.stats["periods_dl"] += 1
        end = PhaseEnd(Phase.DL, late_total=self.stats["late"], lost=tuple((n, t) for n, t in p.dl_lost_pairs),
                       slots=tuple(t for t in range(DL) if p.dl_seen[t]) if p.ch is not None else (),
                       echo=tuple(p.echo_sent))
        d = Diag(self.run, p.k, 0, self.sender, 0, lost_slots=p.ul_lost_slots,
                 lost_slots_total=self.stats["ul_lost_slots"], phase_end=end)
        return [(max(now, p.last_due), d)]

    # -- time ---------------------------------------------------------------------------------
    def idle(self, now: float) -> None:
        """Off the critical path (the loop calls it after this turn's frames went out, once the period's
        downlink is done): the next period's position-free channel part (``draw_nlos``) and uplink noise, so that period's POSE -> CHANNEL_STATE
        is the geometry alone (0.65 -> 0.22 ms at N = 50, 60 antennas; the same numbers either way)."""
        k = self._drawn + 1
        if k >= self.K or k in self._ahead or k < self.low:
            return
        cur = self.periods.get(k - 1)
        if cur is not None and not cur.dl_done:
            return   # not while this period's uplink and downlink are on (the BS solves then, on a 2-core host)
        if len(self._ahead) > 4:               # periods that never came (a restart, a skip): forget them
            self._ahead.clear()
        self._ahead[k] = (draw_nlos(self.sc, self.N, k), ctl.uplink_noise(self.sc, k))
        self.stats["drawn_ahead"] += 1

    def poll(self, now: float) -> list:
        out: list = []
        for k in sorted(self.periods):
            p = self.periods[k]
            if not p.ul_done and now >= self.ul_deadline(p):
                out += self._advance(p, now, force=True)
            if p.ul_done and not p.dl_done and now >= self.dl_deadline(p):
                out += self._close_dl(p, now)
        for k in [k for k, p in self.periods.items() if p.dl_done]:
            del self.periods[k]
            self.finished.add(k)
        while self.low in self.finished:
            self.low += 1
        if len(self.finished) > 256:
            # forget old periods: the floor follows the run, not the largest seen.  A period that never opened
            # here (real time: its frames came after its downlink closed, `_stale`, or never came) is over
            # once 128 later ones finished: the window's low end stayed at it before, and this set grew
            # with the run (one pass over it every poll: ~6 % of the channel emulator's CPU at 3000 periods)
            self.floor = max(self.floor, self.low - 128, max(self.finished) - 128)
            self.low = max(self.low, self.floor)
            while self.low in self.finished:
                self.low += 1
            self.finished = {k for k in self.finished if k >= self.floor}
        return out

    def next_deadline(self) -> float | None:
        ds = []
        for p in self.periods.values():
            if not p.ul_done:
                ds.append(self.ul_deadline(p))
            elif not p.dl_done:
                ds.append(self.dl_deadline(p))
        return min(ds) if ds else None
