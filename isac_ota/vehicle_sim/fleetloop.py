"""One event loop for a fleet of built-in vehicles: one selector over every vehicle's socket, no thread
per vehicle, and the real-time physics of every vehicle in the common flight case stepped in one
vectorised numpy call (issue 14 section 1).

Each vehicle is still a :class:`~isac_ota.vehicle_sim.server.VehicleServer` (same protocol code, same
bytes on the wire); only who runs it changes: :class:`FleetLoop` instead of one ``serve_forever``
thread each.  Opt-in (`isac-ota vehicle --fleet --loop`): at N=50 it used half the CPU of the threaded
host (benchmarks/vehicle_fleet_results.txt), but under a load average of 45-60 (7 sessions on 2 cores)
its one thread lost lockstep ACKs where the 0.25 s command timeout applies; re-measure idle, then make
it the default.  Physics: every real-time vehicle is advanced to the same ``now`` at each wake-up (before
the messages that woke the loop are handled, as the threaded server does: a vehicle flies on the old
command until the new one arrives).  :func:`step_batch` steps, together, the vehicles that are armed,
airborne (no ground contact possible within the step), under an acceleration-only target that cannot
time out within the step, without dead time, with equal parameters; the rest step one by one
(:meth:`PointMass.step`).  The batch uses the same substeps and formulas as the scalar model; results
agree to rounding (np.hypot vs math.hypot), tested against it.  Lockstep vehicles step on their own
MAV_CMD_USER_1 as before.
"""
from __future__ import annotations

import math
import selectors
import threading
import time

import numpy as np

from .model import PointMass


def _eligible(m: PointMass, dt: float) -> bool:
    P, tgt = m.params, m.target
    if not m.armed or tgt is None or tgt.pos is not None or tgt.vel is not None or tgt.acc is None:
        return False
    if m.braking or m.rtl_phase is not None or P.delay > 0.0:
        return False
    if m.t + dt - tgt.t > P.guid_timeout - 1e-9:        # may time out within the step
        return False
    return m.p[2] + max(P.vel_max_down, 0.0) * dt < -0.05   # no ground contact within the step


_KEYS: dict[int, tuple] = {}   # id(params) -> (params, its values): the group key, built once per parameter set
                               # (ModelParams is frozen: its values cannot change under the cache)


def step_batch(models: list[PointMass], dt: float) -> int:
    """Advance every model by dt; the eligible ones of a shared parameter set in one vectorised
    integration.  Returns how many were batched."""
    if dt <= 0 or not models:
        return 0
    groups: dict[tuple, list[PointMass]] = {}
    keys = _KEYS
    for m in models:
        if _eligible(m, dt):
            P = m.params
            pk = keys.get(id(P))
            if pk is None or pk[0] is not P:
                if len(keys) > 4096:
                    keys.clear()
                pk = keys[id(P)] = (P, tuple(vars(P).values()))
            g = groups.get(pk[1])
            if g is None:
                groups[pk[1]] = [m]
            else:
                g.append(m)
        else:
            m.step(dt)
    batched = 0
    for group in groups.values():
        if len(group) == 1:
            group[0].step(dt)
            continue
        _integrate(group, dt)
        batched += len(group)
    return batched


def _integrate(group: list[PointMass], dt: float) -> None:
    P = group[0].params
    n = max(1, int(math.ceil(dt / P.substep - 1e-9)))
    h = dt / n
    p, v, a, r = _state_arrays(group)
    acc = np.array([m.target.acc for m in group], dtype=float)
    # the commanded acceleration of an acceleration-only target is constant over the step
    nxy = np.hypot(acc[:, 0], acc[:, 1])
    sc = np.where(nxy > P.accel_max_xy, P.accel_max_xy / np.where(nxy > 0, nxy, 1.0), 1.0)
    a_cmd = acc.copy()
    a_cmd[:, :2] *= sc[:, None]
    a_cmd[:, 2] = np.clip(a_cmd[:, 2], -P.accel_max_z, P.accel_max_z)
    k = 1.0 - math.exp(-h / P.tau) if P.tau > 0 else 1.0
    ramp = P.jerk_max_xy < math.inf or P.jerk_max_z < math.inf
    gz = P.gain if P.gain_z is None else P.gain_z
    dz = P.drag if P.drag_z is None else P.drag_z
    for _ in range(n):
        x = a_cmd
        if ramp:
            d = x - r
            dn = np.hypot(d[:, 0], d[:, 1])
            step = P.jerk_max_xy * h
            f = np.where(dn <= step, 1.0, step / np.where(dn > 0, dn, 1.0))
            r[:, :2] += d[:, :2] * f[:, None]
            r[:, 2] += np.clip(d[:, 2], -P.jerk_max_z * h, P.jerk_max_z * h)
            x = r
        a += (x - a) * k
        if P.plain:
            a_net = a - P.drag * v
        else:
            a_net = np.empty_like(a)
            a_net[:, :2] = P.gain * a[:, :2] - P.drag * v[:, :2]
            a_net[:, 2] = gz * a[:, 2] - dz * v[:, 2] - P.climb_bias
        v_free = v + a_net * h
        v[:] = v_free
        vn = np.hypot(v[:, 0], v[:, 1])
        over = vn > P.vel_max_xy
        if over.any():
            v[over, :2] *= (P.vel_max_xy / vn[over])[:, None]
        v[:, 2] = np.clip(v[:, 2], -P.vel_max_up, P.vel_max_down)
        if P.limit_accel_at_speed:
            hit = over & (vn > 0)
            if hit.any():
                u = v[hit, :2] / np.hypot(v[hit, 0], v[hit, 1])[:, None]
                for arr in (a, r):
                    c = np.einsum("ij,ij->i", arr[hit, :2], u)
                    arr[hit, :2] -= np.maximum(c, 0.0)[:, None] * u
            zhit = v_free[:, 2] != v[:, 2]
            if zhit.any():
                for arr in (a, r):
                    same = zhit & (arr[:, 2] * v[:, 2] > 0)
                    arr[same, 2] = 0.0
        p += v * h
    # p, v, a, r were updated in place: every model's state is its row of them already
    for m in group:
        t = m.t
        for _ in range(n):
            t += h
        m.t = t


_BLOCKS: dict[tuple, tuple] = {}   # the ids of a group's models -> (p, v, a, r arrays, their row views)


def _state_arrays(group: list[PointMass]) -> tuple:
    """The group's states as (len(group), 3) arrays p, v, a, r, of which each model's ``p``, ``v``, ``a``,
    ``r`` are the row views: the same arrays as the last call while the group is the same models and
    none of their states was replaced since (a scalar step, a reset: a model then holds arrays of its
    own), so a fleet that flies batched tick after tick is not gathered and scattered each tick."""
    ids = tuple(map(id, group))
    blk = _BLOCKS.get(ids)
    if blk is not None:
        rows = blk[4]
        if all(m.p is rp and m.v is rv and m.a is ra and m.r is rr
               for m, (rp, rv, ra, rr) in zip(group, rows)):
            return blk[:4]
    arrs = tuple(np.array([getattr(m, f) for m in group], dtype=float) for f in ("p", "v", "a", "r"))
    rows = []
    for i, m in enumerate(group):
        m.p, m.v, m.a, m.r = (x[i] for x in arrs)
        rows.append((m.p, m.v, m.a, m.r))
    if len(_BLOCKS) > 64:
        _BLOCKS.clear()
    _BLOCKS[ids] = (*arrs, rows)
    return arrs


class FleetLoop:
    """Serve many VehicleServers (constructed, not started) from one thread and one selector."""

    def __init__(self, servers):
        self.servers = list(servers)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.wakeups = 0
        self.batched = 0
        self._ops: list = []                 # (fn, done event, [result]) run by the loop thread
        self._ops_lock = threading.Lock()

    def start(self) -> "FleetLoop":
        for s in self.servers:
            s.prepare()
        self._thread = threading.Thread(target=self.run, name="vehicle-fleet", daemon=True)
        self._thread.start()
        return self

    def call(self, fn, timeout: float = 10.0):
        """Run fn() in the loop thread between two iterations (e.g. restart a vehicle: close it and
        serve a new one on its port); returns its result, raises its exception."""
        if self._thread is None or not self._thread.is_alive():
            return fn()
        done, box = threading.Event(), []
        with self._ops_lock:
            self._ops.append((fn, done, box))
        if not done.wait(timeout):
            raise TimeoutError("fleet loop did not run the call")
        if box and isinstance(box[0], BaseException):
            raise box[0]
        return box[0] if box else None

    def add(self, srv) -> None:
        """Serve one more (started clocks); loop thread only (use call())."""
        srv.prepare()
        self.servers.append(srv)

    def remove(self, srv) -> None:
        """Stop serving srv (the caller closes it); loop thread only (use call())."""
        if srv in self.servers:
            self.servers.remove(srv)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=3.0)
        for s in self.servers:
            s.close()

    def run(self) -> None:
        sel = selectors.DefaultSelector()
        fds: dict = {}                       # server -> registered fd

        def register(s):
            fd = s.conn.fd
            if fds.get(s) == fd:
                return
            if s in fds:
                try:
                    sel.unregister(fds.pop(s))
                except (KeyError, ValueError, OSError):
                    pass
            try:
                sel.register(fd, selectors.EVENT_READ, s)
                fds[s] = fd
            except (ValueError, OSError):
                pass

        for s in self.servers:
            register(s)
        last = time.monotonic()
        next_eof = 0.0
        while not self._stop.is_set():
            with self._ops_lock:
                ops, self._ops = self._ops, []
            for fn, done, box in ops:
                try:
                    box.append(fn())
                except BaseException as e:   # noqa: BLE001 - handed to the caller
                    box.append(e)
                done.set()
            if ops:
                for s in [s for s in fds if s not in self.servers]:
                    try:
                        sel.unregister(fds.pop(s))
                    except (KeyError, ValueError, OSError):
                        pass
                for s in self.servers:
                    register(s)
            now = time.monotonic()
            wait = min([s._wait_s(now) for s in self.servers] or [0.05])
            try:
                events = sel.select(wait)
            except OSError:
                events = []
            self.wakeups += 1
            now = time.monotonic()
            dt = min(now - last, 0.2)
            last = now
            rt = [s for s in self.servers if not s.lockstep]
            for s in rt:
                s._lock.acquire()
            try:
                self.batched += step_batch([s.model for s in rt], dt)
            finally:
                for s in rt:
                    s._lock.release()
            for key, _ in events:
                s = key.data
                try:
                    s.pump()
                except (OSError, ValueError) as e:
                    s._log(f"recv error: {e}")
            for s in self.servers:
                with s._lock:
                    s._periodic(now)
            if now >= next_eof:
                next_eof = now + 0.1
                for s in self.servers:
                    s._check_tcp_eof()
            for s in self.servers:
                register(s)                  # tcpin: the fd changes on accept / hang-up
        sel.close()
