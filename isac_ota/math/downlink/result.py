"""What a solve returns and carries to the next period: ``DownlinkSolution`` with its ``Status`` and
``Method``, ``SolveInfo`` (what the orchestration collects on the way), ``WarmStart`` (the scaled
point and the multipliers the next period starts from), ``IPMInfo`` (one interior-point solve's
outcome) and ``DownlinkInfeasible``."""
from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

import numpy as np

class Status(StrEnum):
    """How a solve ended (str-valued: logs, DIAG and comparisons with the plain strings read the same)."""
    OPTIMAL = "optimal"                    # certified (snr-free, p21-dual) or the SCA's stop rule met
    MAX_ITER = "max_iter"                  # the SCA ran cfg.sca_max_iter iterations
    TIME_LIMIT = "time-limit"              # the deadline passed: the best feasible point found
    SNR_VIOLATED = "snr-violated"          # taylor='printed' (not a minoriser) left an SNR row short
    SOLVER_FAILED = "solver-failed"        # a P2-2 solve failed after the first SCA step
    INFEASIBLE_FALLBACK = "infeasible-fallback"   # the first P2-2 solve failed: the start point


class Method(StrEnum):
    """What produced the point: step 0, P2-1's own dual, Algorithm 2, or the deadline's best point."""
    SNR_FREE = "snr-free"
    P21_DUAL = "p21-dual"
    SCA = "sca"
    TIME_LIMIT = "time-limit"
    NO_CONTROL = "no-control"   # every u~ is zero (no uplink arrived, none before): the sensing beam alone

class DownlinkInfeasible(ValueError):
    """gamma_SNR above what any per-antenna-power-feasible transmission can give."""


@dataclass
class IPMInfo:
    """One interior-point solve: the multipliers of the point returned, its relative duality gap (of
    the problem that IPM solves), iterations; ``tau`` the v-row multiplier (P2-1 duals), ``f`` the
    scaled objective when the IPM computed it, ``interrupted`` when a deadline stopped it."""
    z: np.ndarray | None
    gap: float
    iters: int
    tau: float = 0.0
    f: float | None = None
    evals: int = 0
    interrupted: bool = False


@dataclass
class WarmStart:
    """What the next period starts from (scaled): last period's point and every dual's multipliers
    (each kept from the last period that computed it)."""
    W: np.ndarray
    v: np.ndarray
    shape: tuple[int, int]           # (Nt, N): a warm start of another size is ignored
    form: str                        # 'slot' | 'rows'
    snr_active: bool                 # the sensing row shaped this period's solution
    active_run: int                  # consecutive SNR-active periods (from 2 on, step 0 is skipped)
    z_free: np.ndarray | None = None        # row forms: SNR-free dual
    z_sca: np.ndarray | None = None         # row forms: P2-2 dual of the SCA
    z_nc: np.ndarray | None = None          # row forms: P2-1 dual
    tau_nc: float | None = None
    z_slot_free: np.ndarray | None = None   # per-slot: SNR-free dual (or a relaxation's, embedded)
    z_slot: np.ndarray | None = None        # per-slot: P2-1 dual
    tau_slot: float | None = None
    z_slot_sca: np.ndarray | None = None    # per-slot: P2-2 dual of the SCA


# the multipliers a WarmStart carries over (SolveInfo has the same fields)
WARM_KEYS = ("z_free", "z_sca", "z_nc", "tau_nc", "z_slot_free", "z_slot", "tau_slot", "z_slot_sca")


@dataclass
class SolveInfo:
    """What one ``solve_downlink`` collects: the last convex solve's gap, interior-point iterations,
    the method that produced the point (None: the SCA), the best feasible point seen (a deadline's
    answer) and the multipliers for the next period's ``WarmStart``."""
    gap: float = float("nan")
    ipm_iters: int = 0
    method: Method | None = None
    accelerated: int = 0
    best: tuple[Any, Any, float, float] | None = None     # (W, v, a, physical objective)
    z_free: np.ndarray | None = None
    z_sca: np.ndarray | None = None
    z_nc: np.ndarray | None = None
    tau_nc: float | None = None
    z_slot_free: np.ndarray | None = None
    z_slot: np.ndarray | None = None
    tau_slot: float | None = None
    z_slot_sca: np.ndarray | None = None

    def offer(self, W, v, a, f) -> None:
        """Keep the best feasible point seen (``best``): what a solve stopped by its deadline returns."""
        if W is not None and (self.best is None or f < self.best[3]):
            self.best = (W, v, a, f)


@dataclass
class DownlinkSolution:
    W_T: np.ndarray      # (Nt, N) complex precoder, un-tilded (W_T = W~_T / a)
    v: np.ndarray        # (Nt,) complex sensing beam (v = v~ / a)
    a: float             # UAV receive scaling (a = sqrt(a~))
    objective: float     # P2-1 objective value at the solution (physical units)
    objective_history: list = field(default_factory=list)  # per SCA iteration, physical units
    snr: np.ndarray = field(default_factory=lambda: np.zeros(3))  # (3,) achieved sensing SNR per slot (linear)
    iterations: int = 0
    solver: str = "cvxpy"
    status: Status = Status.OPTIMAL
    max_power: float = 0.0   # W, max over antennas (and slots) of the constrained per-antenna power
    slot_scale: np.ndarray = field(default_factory=lambda: np.ones(3))  # (3,) s_t: 1 except for 'normalised'
    gap: float = float("nan")      # fast solver: relative duality gap of the last convex solve
    ipm_iterations: int = 0        # fast solver: interior-point iterations over the whole solve
    method: Method = Method.SCA    # snr-free (step 0 optimal), p21-dual (P2-1's dual, certified), sca, time-limit
    solve_ms: float = 0.0
    warm: WarmStart | None = field(default=None, repr=False)    # the next period's start (scaled)

    def zeta(self, u_slots: np.ndarray, s: np.ndarray) -> np.ndarray:
        """(Nt, 3) transmitted samples zeta[t] = W_T u~[t]/s_t + v s[t] (s_t = slot_scale)."""
        u = np.asarray(u_slots, float) / self.slot_scale[:, None]
        return self.W_T @ u.T + np.outer(self.v, np.asarray(s))

    def slot_power(self, u_slots: np.ndarray) -> np.ndarray:
        """(Nt, 3) expected per-antenna power of the transmitted slots, W: |[W_T u~[t]/s_t]_m|^2 + |v_m|^2
        (E|s[t]|^2 = 1, the radar symbol independent of the data), whatever ``power_form`` constrained."""
        X = self.W_T @ (np.asarray(u_slots, float) / self.slot_scale[:, None]).T
        return np.abs(X) ** 2 + (np.abs(self.v) ** 2)[:, None]

    def dl_power_w_max(self, u_slots: np.ndarray) -> float:
        """max over antennas and slots of ``slot_power``: what the BS radiates at most, W (vs P_BS)."""
        return float(np.max(self.slot_power(u_slots)))

    @property
    def uav_scale(self) -> np.ndarray:
        """(3,) the UAVs' receive scaling per slot: u_t^(n) = uav_scale[t] z_t^(n) (= a s_t)."""
        return self.a * self.slot_scale
