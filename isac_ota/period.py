"""The BS side of one period, once: every caller that runs the BS goes through here.

``bs_period`` is the BS's work between the uplink's reception and the downlink's transmission:
u_k = Re{W_R r_k} from the received slots (``BSController.uplink_control``; a missing slot goes to
the ``received`` mask), the downlink solve (Algorithm 2 or the ideal downlink) and, unless the caller
defers it, the uplink sensing (W_S, MUSIC).  ``sense_echo`` is the downlink sensing on the echo
slots that came back.  The four places that run a BS period call them with the same arguments:
the offline simulator (``isac_ota.sim._isac_period``), the BS process (``bs_controller.core.BSCore``,
which defers the uplink sensing until its DL_TX is out and owns the real-time deadline), the offline
re-run of a log (``isac_ota.analysis.rerun_bs.OfflineBS``) and ``benchmarks/bs_period.py``.
So a lockstep run, its re-run and the simulator compute the same numbers by construction.

Pure apart from the ``BSController``'s period-to-period memory (the previous slots that stand in for
lost ones, the downlink warm start), which is the BS's state by design.
"""
from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from isac_ota import controller as ctl
from isac_ota.constants import NO_ESTIMATE, UL_SLOTS
from isac_ota.math.music import MusicResult


def sensing_value(x: float) -> float:
    """A SENSING field (alpha_ul, alpha_dl, snr_db): the value, or NO_ESTIMATE for nan / inf."""
    return float(x) if math.isfinite(x) else NO_ESTIMATE


def uplink_slots(slots: Mapping[int, np.ndarray], nr: int) -> tuple[np.ndarray, np.ndarray | None]:
    """(R (Nr, 6), received (6,) bool or None when all arrived) from the slots that arrived
    {slot: (Nr,) samples}; a missing slot is a zero column (``BSController.uplink_control`` replaces it)."""
    received = np.array([t in slots for t in range(UL_SLOTS)])
    R = np.column_stack([np.asarray(slots[t])[:nr] if received[t] else np.zeros(nr, ctl.WIRE)
                         for t in range(UL_SLOTS)])
    return R, None if received.all() else received


@dataclass
class BSPeriod:
    """What the BS computed in period k."""
    k: int
    up: ctl.UplinkResult
    down: ctl.DownlinkResult | None     # None: the downlink solve failed (``error``): no DL_TX this period
    error: ValueError | None = None     # DownlinkInfeasible and friends
    t_downlink_ms: float = 0.0          # wall time of the whole downlink step (solve, zeta, wire)
    cpu_downlink_ms: float = 0.0        # its process (CPU) time

    @property
    def snr_db(self) -> float:
        """The downlink's min achieved sensing SNR in dB (nan: ideal downlink or no solution)."""
        if self.down is None or self.down.solution is None:
            return float("nan")
        sol: Any = self.down.solution   # a DownlinkSolution (isac_ota/math/downlink.py)
        return float(10 * np.log10(np.min(sol.snr)))

    def solver(self) -> tuple[str, int, float]:
        """(status, iterations, objective) as the BS's DIAG carries them: ('ideal', 0, 0.0) for the ideal
        downlink, ('failed', 0, 0.0) when the solve failed."""
        if self.down is None:
            return "failed", 0, 0.0
        if self.down.solution is None:
            return "ideal", 0, 0.0
        sol = self.down.solution
        obj = float(getattr(sol, "objective", 0.0) or 0.0)
        return (str(getattr(sol, "status", "ok")), int(getattr(sol, "iterations", 0) or 0),
                obj if math.isfinite(obj) else 0.0)

    def method(self) -> str:
        """How the downlink was solved (DownlinkSolution.method: snr-free, p21-dual, sca, time-limit;
        the solver named when it is not the fast path); '' for the ideal downlink."""
        if self.down is None or self.down.solution is None:
            return ""
        sol: Any = self.down.solution
        how = str(getattr(sol, "method", "?"))
        if getattr(sol, "solver", "fast") != "fast":
            how += f" ({sol.solver})"
        return how


def bs_period(bs: ctl.BSController, k: int, csi, R: np.ndarray, received: np.ndarray | None, gamma: float,
              *, deadline: float | None = None, sense: bool = True) -> BSPeriod:
    """The BS side of period k: the uplink control from R (Nr, 6) with its ``received`` mask (None: all
    slots arrived), the downlink solve (``deadline``: a ``time.perf_counter()`` value by which the solver
    returns its best feasible point, real time only) and, with ``sense``, the uplink sensing (without it
    the caller runs ``bs.uplink_sensing(p.up)`` later).  A failing solve (ValueError) is returned in
    ``error`` with ``down`` None, not raised."""
    up = bs.uplink_control(csi, R, received=received, gamma=gamma)
    if sense:
        bs.uplink_sensing(up)
    w0, c0 = time.perf_counter(), time.process_time()
    try:
        down = bs.downlink(k, csi, up.u, deadline=deadline)
    except ValueError as exc:
        return BSPeriod(k, up, None, exc)
    return BSPeriod(k, up, down, None, 1e3 * (time.perf_counter() - w0), 1e3 * (time.process_time() - c0))


def sense_echo(bs: ctl.BSController, echo: Mapping[int, np.ndarray] | np.ndarray, nr: int | None = None
               ) -> MusicResult | None:
    """The downlink sensing on the echo slots received ({slot: (Nr,) samples} in slot order, or an
    (Nr, T) array); None (no estimate) without any or with fewer than ``radar.min_snapshots``."""
    if isinstance(echo, Mapping):
        if not echo:
            return None
        echo = np.column_stack([np.asarray(echo[t])[:nr] for t in sorted(echo)])
    return bs.sense_downlink(echo)
