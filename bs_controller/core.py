"""The BS process's pure per-period core (no network; unit-tested directly).

Per period k: emit the radar's uplink emission BS_RADAR_TX (k, 0..5) (batch mode: one BS_RADAR_TX_BATCH); collect CHANNEL_STATE (k)
and BS_RX (k, 0..5); the uplink phase closes when all 6 slots are in, when the channel emulator's end-of-phase
DIAG (``phase_end.phase == Phase.UL``, ``phase_end.sent``) says the rest were lost, or at the deadline (lockstep: 2 phase_timeout_s
after the period opened, a guard against a silent channel emulator, which closes its phase within one; realtime: t0 + (k + rt_bs_deadline) dt).  Missing slots go to
``BSController.uplink``'s ``received`` mask (the control replaces them by the previous period's,
counted; the uplink MUSIC uses the received slots only, and too few give alpha_ul = NO_ESTIMATE).  Then
``BSController.downlink`` -> DL_TX (k, 0..2) and the period's DIAG; the echo ECHO (k, 0..2) is
sensed (``sense_downlink``) when it is in (or at the channel emulator's 'dl' marker / deadline) -> SENSING (k).
The BS never blocks: every wait has a deadline.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from isac_ota import controller as ctl
from isac_ota.constants import DL_SLOTS, NO_ESTIMATE, UL_SLOTS
from isac_ota.math.channels import Channels
from isac_ota.period import bs_period, sense_echo, sensing_value, uplink_slots
from isac_ota.protocol.frames import PERIOD_LOOKAHEAD, BsRadarTx, BsRadarTxBatch, Diag, DlTx, DlTxBatch, Sensing
from isac_ota.protocol.schema import Kind, Phase
from isac_ota.runtime.schedule import Schedule

UL, DL = UL_SLOTS, DL_SLOTS


def _power_field(p: float) -> dict:
    """DIAG extra ``dl_power_w_max``: the period's largest expected per-antenna transmit power, W
    (absent for the ideal downlink, which transmits nothing physical)."""
    return {"dl_power_w_max": float(p)} if math.isfinite(p) else {}


@dataclass
class _Up:
    k: int
    opened: float
    csi: object = None
    slots: dict = field(default_factory=dict)
    air_closed: bool = False
    expect: tuple = tuple(range(UL))   # slots the channel emulator delivered (from its 'ul' marker)


@dataclass
class _Echo:
    k: int
    opened: float
    alpha_ul: float
    snr_db: float
    slots: dict = field(default_factory=dict)
    air_closed: bool = False
    expect: tuple = tuple(range(DL))


class BSCore:
    def __init__(self, scenario, run: str, sender: str = "bs"):
        self.sc = scenario
        self.run = run
        self.sender = sender
        self.N = scenario.swarm.uavs
        self.K = scenario.swarm.periods
        self.dt = scenario.swarm.dt
        self.em = scenario.emulation
        self.realtime = self.em.clock == "realtime"
        self.ideal = scenario.downlink.mode == "ideal"
        self.bs = ctl.BSController(scenario, self.N)
        self.gamma = ctl.run_gamma(scenario)
        self.beta, self.alpha = ctl.object_geometry(scenario)
        self.t0: float | None = None
        self.started = False
        self.k = 0                     # the period whose uplink is being collected
        self.next_k = 0                # the next period to open
        self.up: _Up | None = None
        self.early: dict[int, _Up] = {}
        self.echoes: dict[int, _Echo] = {}
        self.prev_csi = None
        # late: real late frames; late_markers: the channel emulator's end-of-phase DIAG for a period the BS had
        # already closed with every slot in (normal, ~1 per period); rejected_window: absurd periods
        self.stats = {"lost_slots": 0, "deadline_misses": 0, "csi_missing": 0, "skipped": 0,
                      "late": 0, "late_markers": 0, "rejected_window": 0, "periods": 0, "joined_at": 0}
        self.done = False
        self.batch = bool(getattr(self.em, "batch", False))   # DL_TX_BATCH instead of 3 DL_TX
        self._sense_jobs: list = []   # uplink sensing (MUSIC) of periods whose DL_TX already went out

    # -- schedule -----------------------------------------------------------------------------
    @property
    def sched(self) -> Schedule:
        return Schedule(self.t0, self.dt, self.em)

    def _start_time(self, k) -> float:
        return self.sched.start(k)

    def start(self, now: float, t0: float | None = None, config: dict | None = None) -> list:
        """START; a late joiner (a restarted BS) gets the period the run is at in ``config['k']`` and
        opens that one (the periods before it are the launcher's to count, not replayed here)."""
        if self.started:
            return []
        self.started = True
        self.t0 = t0 if t0 is not None else now
        k = (config or {}).get("k", 0)
        k = k if isinstance(k, int) and 0 <= k < self.K else 0
        self.stats["joined_at"] = k
        return self._open(k, now)

    def _open(self, k: int, now: float) -> list:
        self.next_k = k
        if k >= self.K:
            self.up = None
            return []
        if self.realtime and now < self._start_time(k):
            self.up = None        # opened by poll() at the period start
            return []
        out: list = []
        if self.realtime:   # behind the schedule (a stall): periods whose uplink deadline passed are
            # skipped, not worked off one by one late (every one a miss and the agents already past it)
            while k < self.K - 1 and now >= self.sched.bs_deadline(k):
                out += self._skip(k, now, "behind schedule")
                k += 1
            self.next_k = k
        self.up = self.early.pop(k, None) or _Up(k, now)
        self.up.opened = now if not self.realtime else self._start_time(k)
        self.k = k
        radar = self.bs.radar_uplink_tx(k)
        ang = float(self.sc.radar.ul_beam_angle)
        if self.batch:   # the 6 slots' emission in one frame (one put and one delivery instead of 6)
            out.append((now, BsRadarTxBatch(self.run, k, 0, self.sender, 0, radar, ang)))
        else:
            out += [(now, BsRadarTx(self.run, k, t, self.sender, 0, radar[:, t], ang)) for t in range(UL)]
        out += self._try_close(now)
        return out

    def _skip(self, k: int, now: float, reason: str) -> list:
        """Realtime: period k not run (counted as skipped and as a deadline miss; its DIAG says why)."""
        self.early.pop(k, None)
        self.stats["skipped"] += 1
        self.stats["deadline_misses"] += 1
        return [(now, Diag(self.run, k, 0, self.sender, 0, deadline_miss=True,
                           deadline_misses_total=self.stats["deadline_misses"],
                           lost_slots=0, lost_slots_total=self.stats["lost_slots"],
                           solver_status="skipped", extra={"reason": reason}))]

    def ul_deadline(self) -> float:
        if self.realtime:
            return self.sched.bs_deadline(self.up.k)
        # lockstep: the channel emulator closes the uplink (its end-of-phase DIAG) at the latest phase_timeout after
        # the period's first frame reached it, and that is the BS's own radar slot sent when it opened
        # here: waiting one timeout too would run out a few ms before the channel emulator's close and send the
        # downlink blind (the channel emulator, without the period's channels, then drops the whole period).  The
        # BS's own timeout only guards against a silent channel emulator: twice the channel emulator's.
        return self.up.opened + 2 * self.em.phase_timeout_s

    def echo_deadline(self, e: _Echo) -> float:
        if self.realtime:
            return self.sched.echo_end(e.k)
        return e.opened + self.em.phase_timeout_s

    # -- input --------------------------------------------------------------------------------
    def _up_for(self, k: int, now: float, marker: bool = False) -> _Up | None:
        if self.up is not None and self.up.k == k:
            return self.up
        nxt = self.up.k + 1 if self.up is not None else self.next_k
        if nxt <= k < self.K:
            ahead = nxt
            if self.realtime and self.t0 is not None:
                ahead = max(ahead, self.sched.period_at(now))
            if k > ahead + PERIOD_LOOKAHEAD:   # absurd: no state for it
                self.stats["rejected_window"] += 1
                return None
            return self.early.setdefault(k, _Up(k, now))
        if k >= self.K:
            self.stats["rejected_window"] += 1
        else:
            self.stats["late_markers" if marker else "late"] += 1
        return None

    def on_frame(self, f, now: float) -> list:
        kind = f.KIND
        if kind == Kind.CHANNEL_STATE:
            u = self._up_for(f.period, now)
            if u is not None:
                u.csi = Channels(f.h_ul, f.h_dl, f.g, self.beta, self.alpha)
                # the channels-only work now, while the uplink slots are still on their way (real time:
                # CHANNEL_STATE comes ahead of BS_RX; off the BS_RX -> DL_TX path); the same numbers
                self.bs.prepare_channels(u.csi, self.gamma)
                return self._try_close(now)
        elif kind == Kind.BS_RX:
            u = self._up_for(f.period, now)
            if u is not None:
                u.slots[f.slot] = f.samples
                return self._try_close(now)
        elif kind == Kind.BS_RX_BATCH:
            u = self._up_for(f.period, now)
            if u is not None:
                for j, t in enumerate(f.slots.tolist()):
                    u.slots[t] = f.samples[:, j]
                return self._try_close(now)
        elif kind == Kind.DIAG and f.sender == "air" and f.phase_end is not None:
            end = f.phase_end
            if end.phase == Phase.UL:
                u = self._up_for(f.period, now, marker=True)
                if u is not None:
                    u.air_closed = True
                    u.expect = end.sent
                    return self._try_close(now)
            elif end.phase == Phase.DL and f.period in self.echoes:
                e = self.echoes[f.period]
                e.air_closed = True
                e.expect = end.echo
                return self._try_echo(f.period, now)
        elif kind == Kind.ECHO:
            e = self.echoes.get(f.period)
            if e is None:
                self.stats["late"] += 1
            else:
                e.slots[f.slot] = f.samples
                return self._try_echo(f.period, now)
        return []

    def _try_close(self, now: float, force: bool = False) -> list:
        u = self.up
        if u is None or not self.started:
            return []
        complete = u.csi is not None and (len(u.slots) == UL or
                                          (u.air_closed and all(t in u.slots for t in u.expect)))
        if not (complete or force):
            return []
        return self._period(u, now, timed_out=not complete)

    # -- one period ---------------------------------------------------------------------------
    def _period(self, u: _Up, now: float, timed_out: bool) -> list:

        k = u.k
        out: list = []
        csi = u.csi
        if csi is None:
            self.stats["csi_missing"] += 1
            csi = self.prev_csi
        if csi is None:       # nothing to work with: skip the period (the agents time out)
            self.stats["skipped"] += 1
            self.stats["deadline_misses"] += 1
            out.append((now, Diag(self.run, k, 0, self.sender, 0, deadline_miss=True,
                                  deadline_misses_total=self.stats["deadline_misses"],
                                  lost_slots=UL, lost_slots_total=self.stats["lost_slots"],
                                  solver_status="skipped", extra={"reason": "no channel state"})))
            return out + self._open(k + 1, now)
        self.prev_csi = csi
        R, received = uplink_slots(u.slots, self.sc.bs.antennas_rx)
        w0 = time.perf_counter()
        deadline = None
        if self.realtime:   # the solver must leave time to send before the DL_TX deadline
            deadline = w0 + (self.sched.solver_stop(k) - now)
        # the one BS period (isac_ota/period.py); the uplink sensing runs after the DL_TX is out
        p = bs_period(self.bs, k, csi, R, received, self.gamma, deadline=deadline, sense=False)
        up, down = p.up, p.down
        self.stats["lost_slots"] += up.lost_slots
        if down is None:   # DownlinkInfeasible and friends: no DL this period, counted
            self.stats["skipped"] += 1
            self.stats["deadline_misses"] += 1
            out.append((now, Diag(self.run, k, 0, self.sender, 0, deadline_miss=True,
                                  deadline_misses_total=self.stats["deadline_misses"],
                                  lost_slots=up.lost_slots, lost_slots_total=self.stats["lost_slots"],
                                  solver_status="failed", extra={"reason": str(p.error)[:500]})))
            return out + self._open(k + 1, now)
        w1 = time.perf_counter()
        if self.batch:
            out.append((now, DlTxBatch(self.run, k, 0, self.sender, 0, down.zeta,
                                       np.asarray(down.scale, complex))))
        for t in ([] if self.batch else range(DL)):  # each slot carries the UAVs' scaling of that slot (a, or a s_t)
            out.append((now, DlTx(self.run, k, t, self.sender, 0, down.zeta[:, t], complex(down.scale[t]))))
        sent = now + (w1 - w0)
        miss = timed_out
        if self.realtime:
            miss = miss or sent > self.sched.dl_deadline(k)
        self.stats["deadline_misses"] += int(miss)
        self.stats["periods"] += 1
        snr = NO_ESTIMATE if down.solution is None else p.snr_db
        status, iters, obj = p.solver()
        if not self.ideal:
            self.echoes[k] = _Echo(k, now, None, snr)
        # realtime: the uplink sensing (W_S and MUSIC, ~0.4 ms at Nr = 60; once ~10 ms) runs after the
        # DL_TX is out (the next poll), off the control path; the period's DIAG and SENSING follow it
        self._sense_jobs.append((k, up, down, u.opened, sent, miss, timed_out, snr, status, iters, obj,
                                 self.stats["lost_slots"], self.stats["deadline_misses"]))
        if not self.realtime:   # lockstep: inline, as BSController.uplink (realtime: deferred to poll)
            out += self._run_sense(now)
        return out + self._open(k + 1, now)

    def _run_sense(self, now: float) -> list:
        out: list = []
        jobs, self._sense_jobs = self._sense_jobs, []
        for k, up, down, opened, sent, miss, timed_out, snr, status, iters, obj, lost_tot, miss_tot in jobs:
            self.bs.uplink_sensing(up)
            out.append((now, Diag(self.run, k, 0, self.sender, 0, t_uplink_ms=up.t_control_ms,
                              t_sensing_ms=up.t_sensing_ms, t_solve_ms=down.t_solve_ms,
                              t_period_ms=max(0.0, 1e3 * (sent - opened)),
                              snr_db=sensing_value(snr),
                              lost_slots=up.lost_slots, lost_slots_total=lost_tot,
                              deadline_miss=bool(miss), deadline_misses_total=miss_tot,
                              solver_status=status, solver_iterations=iters, objective=obj,
                              extra={"csi_missing_total": self.stats["csi_missing"],
                                     "timed_out": bool(timed_out),
                                     **_power_field(down.dl_power_w_max)})))
            if self.ideal:
                out.append((now, Sensing(self.run, k, 0, self.sender, 0, sensing_value(up.alpha_ul), NO_ESTIMATE,
                                         NO_ESTIMATE)))
            elif k in self.echoes:
                self.echoes[k].alpha_ul = sensing_value(up.alpha_ul)
                out += self._try_echo(k, now)
        return out

    def _try_echo(self, k: int, now: float, force: bool = False) -> list:
        e = self.echoes.get(k)
        if e is not None and e.alpha_ul is None:   # its uplink sensing has not run yet
            if not self._sense_jobs:
                return []
            return self._run_sense(now)
        if e is None or not (len(e.slots) == DL or force or
                             (e.air_closed and all(t in e.slots for t in e.expect))):
            return []
        del self.echoes[k]
        res = sense_echo(self.bs, e.slots)   # the echoes received (fewer than radar.min_snapshots: no estimate)
        alpha_dl = NO_ESTIMATE if res is None else float(res.alpha)
        out = [(now, Sensing(self.run, k, 0, self.sender, 0, e.alpha_ul, alpha_dl, sensing_value(e.snr_db)))]
        if k == self.K - 1 and self.up is None:
            self.done = True
        return out

    # -- time ---------------------------------------------------------------------------------
    def poll(self, now: float) -> list:
        out: list = []
        if not self.started:
            return out
        if self._sense_jobs:
            out += self._run_sense(now)
        if self.up is None and self.realtime and self.next_k < self.K and now >= self._start_time(self.next_k):
            out += self._open(self.next_k, now)
        if self.up is not None and now >= self.ul_deadline():
            out += self._try_close(now, force=True)
        for k in list(self.echoes):
            if now >= self.echo_deadline(self.echoes[k]):
                out += self._try_echo(k, now, force=True)
        if (self.up is None and not self.echoes and not self._sense_jobs
                and self.stats["periods"] + self.stats["skipped"] >= self.K):
            self.done = True
        return out

    def next_deadline(self) -> float | None:
        if self._sense_jobs:
            return 0.0   # run them now
        ds = [self.echo_deadline(e) for e in self.echoes.values()]
        if self.up is not None:
            ds.append(self.ul_deadline())
        elif self.realtime and self.started and self.next_k < self.K:
            ds.append(self._start_time(self.next_k))
        return min(ds) if ds else None
