"""The UAV agent's pure per-period core for one UAV or a range of them (no network).

Per period k, for every hosted UAV n: read the state x from its vehicle, publish POSE (k, n)
(ground truth and reference), transmit its 6 uplink samples ``uav_uplink_samples(e = x - x_ref)``
as UPLINK_TX (k, 0..5, n) (lockstep: at once; realtime: on the slot schedule inside the uplink
window); collect its 3 downlink samples UAV_RX (k, 0..2, n), each with its slot's receive scaling a
(through the channel emulator, like the samples); the downlink closes when everything is in, at the
channel emulator's end-of-downlink DIAG (``phase_end.phase == Phase.DL``), or at the deadline (lockstep: 3 phase_timeout_s
after the period began, a guard against a silent channel emulator, which closes both its phases within two; realtime: t0 + (k + rt_apply) dt).  Then u = Re{a z} (a lost sample
counts as z = 0, counted) plus the reference feed-forward a_ref[k], ``vehicle.command_accel(u)``,
``vehicle.step(dt)``.  Failsafe: a UAV without any control for ``failsafe_s`` -> ``vehicle.hold()``.
After the last period every UAV publishes its final POSE (K).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from isac_ota import controller as ctl
from isac_ota.protocol.frames import PERIOD_LOOKAHEAD, Diag, Pose, PoseBatch, UplinkBatch, UplinkTx
from isac_ota.protocol.schema import Kind, Phase
from isac_ota.reference import make_reference
from isac_ota.runtime.schedule import Schedule


UL, DL = ctl.UL_SLOTS, ctl.DL_SLOTS


@dataclass
class _Dl:
    k: int
    opened: float
    z: np.ndarray
    have: np.ndarray
    a: complex | None = None
    air_closed: bool = False
    expect: np.ndarray | None = None   # samples the channel emulator delivered (from its 'dl' marker)
    held: bool = False                 # lockstep: held past its phase timeout while the channel emulator was gone


class AgentCore:
    def __init__(self, scenario, run: str, uavs: list[int], vehicles: dict, sender: str):
        self.sc = scenario
        self.run = run
        self.uavs = list(uavs)
        self.idx = {n: i for i, n in enumerate(self.uavs)}
        self.vehicles = vehicles
        self.sender = sender
        self.K = scenario.swarm.periods
        self.dt = scenario.swarm.dt
        self.em = scenario.emulation
        self.realtime = self.em.clock == "realtime"
        self.ref = make_reference(scenario, self.K)
        self.gamma = ctl.run_gamma(scenario)
        self.t0: float | None = None
        self.started = False
        self.k = 0
        self.dl: _Dl | None = None
        self.pending: dict[int, list] = {}     # frames of a period not begun yet
        self.last_control = {}
        self.last_u = {n: None for n in self.uavs}
        self.done = False
        self.stats = {"dl_lost": 0, "deadline_misses": 0, "failsafe": 0, "late": 0, "periods": 0,
                      "rejected_window": 0, "joined_at": 0, "controlled": 0}
        self.latency_ms: list[float] = []
        self.batch = bool(getattr(self.em, "batch", False))   # POSE_BATCH / UPLINK_BATCH out
        self._uav_arr = np.array(self.uavs, np.int64)
        self._rows_cache: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}
        self._pose_sent = -1   # the last period whose POSE went out
        # lockstep: the channel emulator's liveliness (uav_agent/main.py sets a callable, None = always up). While
        # the channel emulator is gone the agent holds its period instead of closing it on the phase timeout (so
        # the agents cannot run ahead of a restarted channel emulator); when it is back the period's POSE
        # and uplink go out again (the new one has none of them), at most RESEND times
        self.air_alive = None
        self._air_up = True
        self._resend_left = 0
        self.stats.update({"held": 0, "resent": 0, "caught_up": 0, "skipped": 0})

    RESEND = 3

    def start(self, now: float, t0: float | None = None, config: dict | None = None) -> list:
        """START; a late joiner (a restarted agent) gets the period the run is at in ``config['k']``
        and begins there (real time: at the next period start of the schedule)."""
        if self.started:
            return []
        self.started = True
        self.t0 = now if t0 is None else t0
        for n in self.uavs:
            self.last_control[n] = max(now, self.t0)
        k = (config or {}).get("k", 0)
        k = k if isinstance(k, int) and 0 <= k <= self.K else 0
        if "k" in (config or {}) and self.realtime and now >= self.t0 + self.dt:   # a late joiner
            k = max(k, self.sched.period_at(now) + 1)
        if k > 0:
            self.stats["joined_at"] = k = min(k, self.K)
            if self.realtime and now < self._start_time(k):
                self.k = k        # begun by poll() at the period start
                return []
            return self._begin(k, now)
        if self.realtime and now < self.t0:
            # POSE (0) now, not at the period start: the channel emulator draws period 0's channels and the BS
            # has its CHANNEL_STATE before t0, as for every later period (sent after the last apply)
            return self._poses(0, now)
        return self._begin(0, now)

    @property
    def sched(self) -> Schedule:
        return Schedule(self.t0, self.dt, self.em)

    def _start_time(self, k: int) -> float:
        return self.sched.start(k)

    # -- period -------------------------------------------------------------------------------
    def _begin(self, k: int, now: float) -> list:
        self.k = k
        out = []
        final = k >= self.K
        states = None   # read once for this call's POSE_BATCH and UPLINK_BATCH (50 state() calls, ~0.7 ms)
        if self._pose_sent != k:   # realtime: usually sent already, right after the last apply
            states = self._states() if self.batch else None
            out += self._poses(k, now, states)
        if final:
            self.dl = None
            self.done = True
            return out
        base = self._start_time(k) if self.realtime else now
        if self.batch:   # all 6 slots of all hosted UAVs in one UPLINK_BATCH at the period start
            out.append((max(now, base), self._uplink_batch(k, states)))
        for n in ([] if self.batch else self.uavs):
            e = self.vehicles[n].state() - self.ref.x[k][n]
            s = ctl.uav_uplink_samples(self.sc, n, k, e, self.gamma)
            for t in range(UL):
                at = self.sched.uplink_slot(k, t) if self.realtime else now
                out.append((max(now, at), UplinkTx(self.run, k, t, self.sender, 0, complex(s[t]), n)))
        m = len(self.uavs)
        self.dl = _Dl(k, base if self.realtime else now, np.zeros((m, DL), complex), np.zeros((m, DL), bool))
        for f in self.pending.pop(k, []):
            self._store(f)
        return out + self._try_apply(now)

    def _poses(self, k: int, now: float, states: np.ndarray | None = None) -> list:
        self._pose_sent = k
        if self.batch:   # one POSE_BATCH for all hosted UAVs
            return [(now, self._pose_batch(k, states))]
        out = []
        for n in self.uavs:
            x = self.vehicles[n].state()
            ref = self.ref.x[min(k, self.K)][n]
            u = self.last_u[n]
            out.append((now, Pose(self.run, k, 0, self.sender, 0, n, x, ref, u)))
        return out

    def deadline(self) -> float:
        if self.realtime:
            return self.sched.apply(self.dl.k)
        # lockstep: the channel emulator closes the uplink at most phase_timeout after the period reached it and the
        # downlink at most phase_timeout after that; its end-of-downlink DIAG is the agent's signal.
        # Timing out at one phase_timeout (as before) ran out before the channel emulator's forced close whenever
        # another agent was missing, so every agent lost the period.  Ours guards a silent channel emulator only.
        return self.dl.opened + 3 * self.em.phase_timeout_s

    def _states(self) -> np.ndarray:
        return np.array([self.vehicles[n].state() for n in self.uavs], float)

    def _pose_batch(self, k: int, states: np.ndarray | None = None) -> PoseBatch:
        kk = min(k, self.K)
        states = self._states() if states is None else states
        refs = np.array([self.ref.x[kk][n] for n in self.uavs], float)
        us = [self.last_u[n] for n in self.uavs]
        controls = None if any(u is None for u in us) else np.array(us, float)
        return PoseBatch(self.run, k, 0, self.sender, 0, self._uav_arr, states, refs, controls)

    def _uplink_batch(self, k: int, states: np.ndarray | None = None) -> UplinkBatch:
        """Every hosted UAV's 6 samples (``ctl.uav_uplink_samples`` row by row; without observation noise
        all rows at once, the same numbers); ``states``: read already in this call (by the POSE_BATCH)."""
        if states is None:
            states = self._states()
        E = states - self.ref.x[k][self._uav_arr]
        if self.sc.swarm.obs_noise_std > 0:
            s = np.empty((len(self.uavs), UL), ctl.WIRE)
            for i, n in enumerate(self.uavs):
                s[i] = ctl.uav_uplink_samples(self.sc, n, k, E[i], self.gamma)
        else:
            s = ctl.wire(self.gamma * E)
        return UplinkBatch(self.run, k, 0, self.sender, 0, self._uav_arr, s)

    def _store(self, f) -> None:
        d = self.dl
        if f.KIND == Kind.UAV_RX_BATCH:   # the whole downlink of the period: self-contained
            js, ii = self._rows(f.uavs)   # the batch's rows of our UAVs, and their rows here
            rx = f.received[js] & ~d.have[ii]
            d.z[ii] = np.where(rx, f.samples[js], d.z[ii])
            d.have[ii] |= rx
            if d.a is None:
                d.a = np.full(DL, np.nan, complex)
            d.a[:] = np.where(f.received.any(axis=0), f.scale, np.nan)
            d.air_closed = True
            d.expect = np.zeros_like(d.have)
            d.expect[ii] = f.received[js]
            return
        if f.KIND == Kind.UAV_RX:
            i = self.idx.get(f.uav)
            if i is not None and not d.have[i, f.slot]:
                d.z[i, f.slot] = f.sample
                d.have[i, f.slot] = True
                if d.a is None:
                    d.a = np.full(DL, np.nan, complex)
                d.a[f.slot] = f.a
        elif f.KIND == Kind.DIAG:
            d.air_closed = True
            # what the channel emulator will not deliver: lost samples and slots the BS never sent
            expect = np.zeros_like(d.have)
            end = f.phase_end
            for t in end.slots:
                expect[:, t] = True
            for n, t in end.lost:
                i = self.idx.get(n)
                if i is not None:
                    expect[i, t] = False
            d.expect = expect

    def _rows(self, uavs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(js, ii): the rows j of a batch's ``uavs`` (strictly increasing, validated) that are ours, and
        their rows i in this agent's arrays; cached per roster (the channel emulator sends the same one
        every period)."""
        key = uavs.tobytes()
        hit = self._rows_cache.get(key)
        if hit is None:
            pairs = [(j, self.idx[int(n)]) for j, n in enumerate(uavs) if int(n) in self.idx]
            hit = (np.array([j for j, _ in pairs], np.intp), np.array([i for _, i in pairs], np.intp))
            if len(self._rows_cache) > 64:   # rosters change only on a reconfiguration
                self._rows_cache.clear()
            self._rows_cache[key] = hit
        return hit

    def on_frame(self, f, now: float) -> list:
        kind = f.KIND
        if kind not in (Kind.UAV_RX, Kind.UAV_RX_BATCH) and not (kind == Kind.DIAG and f.sender == "air"
                                                          and f.phase_end is not None
                                                          and f.phase_end.phase == Phase.DL):
            return []
        if kind == Kind.UAV_RX and f.uav not in self.idx:
            return []
        if self.dl is not None and f.period == self.dl.k:
            self._store(f)
            return self._try_apply(now)
        cur = self.dl.k if self.dl is not None else self.k - 1
        if cur < f.period < self.K:
            if f.period > cur + 1 + PERIOD_LOOKAHEAD:   # absurd: kept nowhere
                self.stats["rejected_window"] += 1
                return []
            self.pending.setdefault(f.period, []).append(f)
            return self._try_apply(now)   # lockstep: the channel emulator ahead of us closes our period at once
        if f.period >= self.K:
            self.stats["rejected_window"] += 1
            return []
        if kind == Kind.UAV_RX:
            self.stats["late"] += 1
        elif kind == Kind.UAV_RX_BATCH:   # late: its samples count as lost (already, at the apply)
            self.stats["late"] += int(f.received.sum())
        return []

    def _try_apply(self, now: float, force: bool = False) -> list:
        d = self.dl
        if d is None:
            return []
        # complete: every sample the channel emulator delivers is in, and with it the scaling a of every slot it is in
        complete = d.a is not None and (
            (bool(d.have.all()) and not np.isnan(d.a).any()) or
            (d.air_closed and bool(np.all(d.have | ~d.expect))
             and not np.isnan(d.a[d.expect.any(axis=0)]).any()))
        if not complete and not self.realtime and d.air_closed and d.expect is not None and not d.expect.any():
            # lockstep: the channel emulator closed the period with nothing for our UAVs (its uplink closed on the phase
            # timeout before the BS's downlink had a channel, every sample lost): nothing will come
            complete = True
        if not (complete or force):
            if self._air_ahead():   # behind the channel emulator: this period is over for every other role
                self.stats["caught_up"] += 1
                return self._apply(now, timed_out=True)
            return []
        return self._apply(now, timed_out=not complete)

    def _apply(self, now: float, timed_out: bool) -> list:
        d, k = self.dl, self.dl.k
        a = d.a
        if a is not None or d.air_closed:
            self._resend_left = 0   # the channel emulator answered: in step again
        lost = int((~d.have).sum())
        self.stats["dl_lost"] += lost
        failsafe = 0
        U = None
        if a is not None:   # every hosted UAV's u = Re{a z} + feed-forward at once (row by row the same numbers)
            aa = np.where(np.isnan(a), 0, a)  # a slot whose scaling never came gives no control
            aa = aa.real if not np.any(aa.imag) else aa
            U = ctl.uav_acceleration(d.z, aa) + self.ref.a[k][self._uav_arr]
            got = d.have.any(axis=1).tolist()
        for i, n in enumerate(self.uavs):
            v = self.vehicles[n]
            if U is not None and got[i]:
                self.stats["controlled"] += 1   # (UAV, period)s with control applied: 0 = the loop never closed
                u = U[i]
                self.last_control[n] = now
                v.command_accel(u)
                self.last_u[n] = u
            else:
                failsafe += self._no_control(n, k, now)
            v.step(self.dt)
        self.stats["failsafe"] += failsafe
        self.stats["deadline_misses"] += int(timed_out)
        self.stats["periods"] += 1
        lat = max(0.0, 1e3 * (now - d.opened))
        self.latency_ms.append(lat)
        diag = Diag(self.run, k, 0, self.sender, 0, t_period_ms=lat, lost_slots=lost,
                    lost_slots_total=self.stats["dl_lost"], deadline_miss=bool(timed_out),
                    deadline_misses_total=self.stats["deadline_misses"],
                    extra={"uavs": [self.uavs[0], self.uavs[-1]], "failsafe": failsafe,
                           "failsafe_total": self.stats["failsafe"], "a_missing": a is None,
                           "clipped_total": self.clipped_total()})
        self.dl = None
        out = [(now, diag)]
        nxt = k + 1
        if self.realtime:   # behind the schedule: periods whose apply time passed are skipped, not run late
            while nxt < self.K and now >= self.sched.apply(nxt):
                out += self._skip(nxt, now)
                nxt += 1
        if self.realtime and nxt <= self.K and now < self._start_time(nxt):
            self.k = nxt          # begun by poll() at the period start
            # the pose of the next period is known now (the vehicle has stepped): report it at once, so the
            # channel emulator draws its channels in the idle rest of this period, off the next one's uplink
            return out + self._poses(nxt, now)
        return out + self._begin(nxt, now)

    def _skip(self, k: int, now: float) -> list:
        """Real time, behind the schedule (a stall, a starved CPU): period k's apply time passed before it
        began, so it is not run at all (no POSE, no uplink: the channel emulator and the BS are past it).
        Its control counts as lost, as a deadline miss, and its DIAG says so; each vehicle gets what a
        period without control gets (the reference feed-forward, or the failsafe hold) and steps dt,
        so an in-process vehicle's time keeps up with the wall clock.  Without the skip a late agent
        worked off every missed period, each one late, and never caught up (issue 14)."""
        m = len(self.uavs)
        failsafe = 0
        for n in self.uavs:
            failsafe += self._no_control(n, k, now)
            self.vehicles[n].step(self.dt)
        self.stats["failsafe"] += failsafe
        self.stats["dl_lost"] += m * DL
        self.stats["deadline_misses"] += 1
        self.stats["periods"] += 1
        self.stats["skipped"] += 1
        return [(now, Diag(self.run, k, 0, self.sender, 0, lost_slots=m * DL, lost_slots_total=self.stats["dl_lost"],
                           deadline_miss=True, deadline_misses_total=self.stats["deadline_misses"],
                           extra={"uavs": [self.uavs[0], self.uavs[-1]], "failsafe": failsafe,
                                  "failsafe_total": self.stats["failsafe"], "a_missing": True,
                                  "skipped": True, "clipped_total": self.clipped_total()}))]

    def _no_control(self, n: int, k: int, now: float) -> int:
        """UAV n in a period without control: the failsafe hold once the last control is older than
        failsafe_s (returns 1), else the reference feed-forward alone (returns 0)."""
        v = self.vehicles[n]
        if now - self.last_control[n] > self.em.failsafe_s:
            v.hold()
            self.last_u[n] = np.zeros(3)
            return 1
        u = np.asarray(self.ref.a[k][n], float)
        v.command_accel(u)
        self.last_u[n] = u
        return 0

    def clipped_total(self) -> int:
        """Commands clipped to the vehicles' achievable acceleration / speed, all hosted UAVs."""
        return int(sum(getattr(self.vehicles[n], "clipped", 0) for n in self.uavs))

    def clipped_per_uav(self) -> dict:
        return {str(n): int(getattr(self.vehicles[n], "clipped", 0)) for n in self.uavs}

    # -- time ---------------------------------------------------------------------------------
    def _nothing_from_air(self) -> bool:
        d = self.dl
        return d is not None and d.a is None and not d.air_closed and not d.have.any()

    def _air_ahead(self) -> bool:
        """Lockstep: the channel emulator sent frames of a later period and none of this one: it closed this period
        without us (our link was down, or we held while it went on): close it at once, as missed."""
        return (not self.realtime and self._nothing_from_air()
                and any(k > self.dl.k for k in self.pending))

    def _resend(self, now: float) -> list:
        """The held period again: its POSE and uplink to the (restarted) channel emulator, a new phase timeout."""
        self._resend_left -= 1
        self.stats["resent"] += 1
        self._pose_sent = -1
        return self._begin(self.dl.k, now)

    def poll(self, now: float) -> list:
        if not self.started or self.done:
            return []
        out: list = []
        if not self.realtime and self.air_alive is not None:
            up = bool(self.air_alive())
            if up and not self._air_up:   # the channel emulator is back: our held period to it again
                self._resend_left = self.RESEND
                if self._nothing_from_air():
                    out += self._resend(now)
            self._air_up = up
        if self.dl is None:
            if self.realtime and now >= self._start_time(self.k):
                while self.k < self.K and now >= self.sched.apply(self.k):   # woke up past it (frozen)
                    out += self._skip(self.k, now)
                    self.k += 1
                if self.k >= self.K or now >= self._start_time(self.k):
                    return out + self._begin(self.k, now)
            return out
        if now >= self.deadline():
            if not self.realtime and self._nothing_from_air() and not self._air_ahead():
                if not self._air_up:        # the channel emulator is gone: hold the period (counted once)
                    if not self.dl.held:
                        self.dl.held = True
                        self.stats["held"] += 1
                    return out
                if self._resend_left > 0:   # back, but our frames went before it had START
                    return out + self._resend(now)
            return out + self._try_apply(now, force=True)
        return out

    def next_deadline(self) -> float | None:
        if not self.started or self.done:
            return None
        if self.dl is not None and not self._air_up and not self.realtime:
            return None   # held: poll() every loop turn (50 ms) sees the channel emulator come back
        if self.dl is None:
            return self._start_time(self.k) if self.realtime else None
        return self.deadline()
