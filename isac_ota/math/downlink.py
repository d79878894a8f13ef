"""Downlink OTA control dispatch with a sensing-SNR floor: problems P2, P2-1, P2-2 and Algorithm 2.

Model (Section "Downlink OTA Control Signal Dispatch & Sensing Optimizations", NOTES 8-14)
------------------------------------------------------------------------------------------
The BS sends zeta[t] = W_T u~[t] + v s[t], t = 1..3, UAV n recovers u^(n) = a z^(n).  With the
paper's change of variables (com_variables) W~ = a W_T, v~ = a v, a~ = a^2, problem P2-1 is

    min  ||H W~ - I_N||_F^2 ||u||^2/3 + ||H v~||^2 + a~ N sigma^2              (isac1_1_obj, NOTES 8)
    s.t. ||G W~ u~[t]||^2 + ||G v~||^2 >= a~ D gamma_SNR,   t = 1, 2, 3          (isac1_1_c1)
         per-antenna power <= a~ P_BS                                            (isac1_1_c2, NOTES 10)

with D = Nr sigma^2 (``snr_noise='Nr'``, NOTES 9) or N sigma^2 (``'printed'``).  The per-antenna
power row is, by ``power_form``:

* ``'per-slot'`` (default): |[W~ u~[t]]_m|^2 + |v~_m|^2 <= a~ P_BS for every antenna m and slot t,
  i.e. the power actually radiated in each slot (solved by ``downlink_slot``, see there).
* ``'printed'``: ||[W~]_{m,:}||^2 + |v~_m|^2 <= a~ P_BS on the raw u~ (as printed; it treats u~[t]
  as unit power although ||u||^2 is 1e3..1e4, so the radiated power exceeds P_BS).
* ``'normalised'``: the BS sends the unit-power symbols ubar[t] = u~[t] / s_t with
  s_t = ||u~[t]|| / sqrt(N) (so ||ubar[t]||^2 = N) and the paper's row ||[W~]_m||^2 + |v~_m|^2 <= a~ P_BS
  applies to them (expected per-antenna power for unit-power symbols).  P2-1 is solved with ubar in
  place of u~ (its first weight is then ||ubar||^2/3 = N).  The s_t are known to the UAVs:
  the BS transmits zeta[t] = W_T ubar[t] + v s[t] and UAV n recovers u_t^(n) = s_t a z_t^(n), i.e.
  its receive scaling in slot t is ``a * slot_scale[t]`` (``DownlinkSolution.zeta`` and
  ``DownlinkSolution.uav_scale`` do this).  The expected dispatch error of the real u is then
  (1/3) sum_t s_t^2 E||a z_t - ubar_t||^2 <= (||u||^2 / (3N)) * [P2-1 objective on ubar], which is
  the physical objective reported.

G is rank one (G = beta psi(alpha, Nr) psi(alpha, Nt)^T), so ||G x||^2 = kappa |b^H x|^2 with
kappa = ||G||_2^2 and b the unit right singular vector: every SNR row is a scalar condition.

SCA (Algorithm 2, P2-2): each convex quadratic on the left of (isac1_1_c1) is replaced by its
first-order minoriser at the current point,

    ||G x||^2 >= 2 Re{(G x0)^H G x} - ||G x0||^2,   x = W~ u~[t]  and  x = v~       (taylor2, NOTES 11)

which is tight at x0, so the current point stays feasible and the objective never increases.
``taylor='printed'`` uses the main-text eq. (taylor3) instead, whose linear term is
2 ||u~[t]||^2 Re tr(W~0^H G^H G (W~ - W~0)) (u~ u~^T replaced by ||u~||^2 I).  It is tight at W~0 but
NOT a minoriser (its gradient is wrong), so an iterate can violate the true SNR row: the achieved
``snr`` is reported honestly and ``status`` says 'snr-violated' when that happens.

Scaling (NOTES 14): the solvers see H/h0 (h0 = rms of H), u~/u0 (u0 = rms of u) and a~ in units of
u0^2/(h0^2 P_BS); the problem is then  min N||Hs W^ - I||^2 + ||Hs v^||^2 + nu a^  with
nu = N sigma^2/(h0^2 P_BS), rows |x^_mt|^2 + |v^_m|^2 <= a^ and SNR rows |b^H x^_t|^2 + |b^H v^|^2 >= q a^,
q = D gamma / (kappa P_BS).  Everything reported is mapped back to physical units.

Feasibility cap (raised as ``DownlinkInfeasible`` before any solve):
with per-antenna power P_BS the largest echo power of a slot is
max |b^H x|^2 s.t. |x_m|^2 <= P_BS, i.e. kappa P_BS ||b||_1^2 (phases of x aligned with b; for the ULA
||b||_1^2 = Nt), so

    gamma_max = kappa P_BS ||b||_1^2 / D = beta^2 Nr Nt^2 P_BS / D

(= beta^2 Nt^2 P_BS / sigma^2 with D = Nr sigma^2: 66.4 dB at the amplitude beta 1.1e-4, 7.2 dB with
the printed beta).  It is attained by the sensing beam alone (v = sqrt(P_BS) b/|b|, W = 0), so in the
per-slot form it is exact for all three slots at once.  For the row forms ('printed', 'normalised')
a slot can also be lit through W: gamma_max = kappa P_BS ||b||_1^2 max(1, mu/rho) / D with
mu = max_{||z||=1} min_t |z^H u[t]|^2 (rho = 1 for normalised symbols).  mu is bracketed by
[1 / min_{|e_t|=1} e^H (U U^T)^-1 e, min_t ||u[t]||^2]; a gamma above the certified lower end
raises too (the message gives both ends).

Solvers (``cfg.solver``): ``'cvxpy'`` states P2-2 literally in W~ (complex variables, CLARABEL);
``'fast'`` solves the same P2-2 sequence through its Lagrange dual (``_Dual``, ``_dual_ipm``): Nt power
multipliers mu plus 3 SNR multipliers nu with one equality (stationarity in a~), maximised by a
primal-dual (Mehrotra) interior-point method whose every iteration costs one (two when v != 0)
Nt x Nt Hermitian inverse and an (Nt+3) x (Nt+3) Cholesky; it stops on a relative duality gap of
1e-7 (primal point recovered exactly feasible) and warm-starts from the previous period's
multipliers.  This and what follows is the row power forms' path ('normalised', 'printed'); the
per-slot form has its own duals in ``downlink_slot`` (3 Nt power multipliers on the reduced problem in
X = W u~^T) and ``_solve_per_slot`` orchestrates them.

Both solvers first solve the SNR-free problem (no sensing rows, v = 0: per-antenna-power
regularised zero forcing); when it meets the true SNR it is optimal for P2-1 and the SCA stops after
that one solve.  Otherwise the SCA starts from the best of: that optimum steered onto the target
(``_steer_point``), the previous period's point, ``_initial_point``.

P2-1 through its own dual (``solver='fast'``, ``taylor='corrected'``, ``_P21_DUAL``; ``_NCDual``,
``_nc_ipm``): with the TRUE quadratic SNR rows and multipliers z = (mu, lam) the Lagrangian in W is a
quadratic whose minimiser is W = X (N Hs^H + b r^T), r = us^T (lam o c), with the echo amplitudes c
from the 3 x 3 system (I - beta M Lam) c = b^H X N Hs^H us^T (beta = b^H X b, M = us us^T); it exists
iff beta lam_max(Lam^1/2 M Lam^1/2) < 1.  The v part is homogeneous, bounded iff
gv(z) = 1/(b^H (A + diag mu)^-1 b) - sum(lam) >= 0 (concave), and its multiplier tau gives
v = sqrt(tau) Kv^-1 b / (b^H Kv^-1 b).  The dual (concave, Nt + 3 variables) is maximised by a
Mehrotra IPM (one Nt x Nt inverse for W, one Cholesky for v, an (Nt+3) Cholesky per iteration; the
Hessian is the SCA dual's plus a rank-3 Woodbury term).  Its value lower-bounds P2-1 (weak duality),
so the recovered point (x*(z), steered onto the true SNR) with relative gap <= 1e-6 (``_P21_TOL``) is a CERTIFIED
global optimum: no SCA outer loop.  When the dual optimum lies on the W-domain boundary (the
Lagrangian in W singular, seen on small 'printed' instances) the gap does not close and the SCA above
runs instead (``DownlinkSolution.method`` = 'sca').  After two consecutive SNR-active periods (a
P2-1-dual or SCA-fallback period counts: the SCA ends strictly inside the row) step 0 is skipped and
the IPM starts from the last multipliers.  The v row gv >= 0 is carried with a slack
(gv(z) = sg is a Newton residual): a trial point may sit a little outside the v-domain, where the v
part of the Lagrangian is bounded by gv ||v||^2 >= gv Nt a_max (a_max = f_best / nu, as any point
better than the best one has nu a <= f), so the bound stays valid without cutting the step at the
concave edge.  A trial step whose x*(z) blows up (max power row > ``_BLOW`` times the power level y:
z running into the W-domain edge, where phi -> -inf) is halved.

Real time (``solve_downlink(..., deadline=...)``, fast solver): every interior-point loop checks the
clock; at the deadline the best FEASIBLE point seen is returned with ``status = 'time-limit'`` (see
``solve_downlink``).  Offline and lockstep solves never pass a deadline.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np
import scipy.linalg as sla

__all__ = ["DownlinkSolution", "DownlinkInfeasible", "Status", "Method", "solve_downlink", "snr_cap",
           "p21_objective"]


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



class DownlinkInfeasible(ValueError):
    """gamma_SNR above what any per-antenna-power-feasible transmission can give."""


@dataclass
class DownlinkSolution:
    W_T: np.ndarray      # (Nt, N) complex precoder, un-tilded (W_T = W~_T / a)
    v: np.ndarray        # (Nt,) complex sensing beam (v = v~ / a)
    a: float             # UAV receive scaling (a = sqrt(a~))
    objective: float     # P2-1 objective value at the solution (physical units)
    objective_history: list = field(default_factory=list)  # per SCA iteration, physical units
    snr: np.ndarray = None   # (3,) achieved sensing SNR per downlink slot (linear)
    iterations: int = 0
    solver: str = "cvxpy"
    status: Status = Status.OPTIMAL
    max_power: float = 0.0   # W, max over antennas (and slots) of the constrained per-antenna power
    slot_scale: np.ndarray = None  # (3,) s_t: 1 except for power_form='normalised' (W_T acts on u~[t]/s_t)
    gap: float = float("nan")      # fast solver: relative duality gap of the last convex solve
    ipm_iterations: int = 0        # fast solver: interior-point iterations over the whole solve
    method: Method = Method.SCA    # snr-free (step 0 optimal), p21-dual (P2-1's dual, certified), sca, time-limit
    solve_ms: float = 0.0
    # internal: scaled SCA point for warm starts
    _warm: dict | None = field(default=None, repr=False)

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


# ----------------------------------------------------------------------------------------------
# problem data (scaled)
# ----------------------------------------------------------------------------------------------
@dataclass
class _Data:
    N: int
    Nt: int
    Hs: np.ndarray        # (N, Nt) H / h0
    us: np.ndarray        # (3, N) transmitted symbols / u0  (rows)
    b: np.ndarray         # (Nt,) unit right singular vector of G
    kappa: float          # ||G||_2^2
    q: float              # scaled SNR level
    nu: float             # scaled noise weight
    rho: float            # row-form weight on ||W_m||^2 (printed: 1/u0^2, normalised: 1)
    form: str             # 'slot' | 'rows'
    taylor: str
    h0: float
    u0: float             # variable scale of u in the tilde -> scaled map
    obj_scale: float      # physical objective = obj_scale * scaled objective
    slot_scale: np.ndarray
    p_bs: float
    D: float
    gamma: float
    unorm2: np.ndarray    # (3,) ||us[t]||^2


def _rank_one(G: np.ndarray) -> tuple[np.ndarray, float]:
    # G = sigma w b^H: G^H times its strongest column is parallel to b (one product instead of a
    # 60 x 60 SVD, 0.6 ms); the SVD only decides when the Frobenius residual says "not rank one"
    cn = np.einsum("ij,ij->j", G.real, G.real) + np.einsum("ij,ij->j", G.imag, G.imag)
    x = G.conj().T @ G[:, int(np.argmax(cn))]
    nx = float(np.linalg.norm(x))
    if nx > 0:
        # one power-iteration step: G from complex64 wire data is rank one only to ~1e-7, and the
        # SVD's b is the top singular vector (the step shrinks the direction error by s2/s1)
        x = G.conj().T @ (G @ (x / nx))
        b = x / float(np.linalg.norm(x))
        Gb = G @ b
        kappa = float(np.vdot(Gb, Gb).real)
        if float(cn.sum()) - kappa <= 1e-13 * kappa:
            return b, kappa
    U, s, Vh = np.linalg.svd(G, full_matrices=False)
    if s[0] <= 0:
        raise ValueError("G is zero: no echo, the sensing SNR cannot be met")
    if len(s) > 1 and s[1] > 1e-6 * s[0]:
        raise ValueError(f"G must be rank one (G = beta psi_r psi_t^T); sigma_2/sigma_1 = {s[1] / s[0]:.2e}")
    return Vh[0].conj(), float(s[0] ** 2)


def _prepare(u_slots, H_dl, G, sigma2, gamma_snr, p_bs, cfg) -> _Data:
    u = np.asarray(u_slots, float)
    H = np.asarray(H_dl, complex)
    N, Nt = H.shape
    if u.shape != (3, N):
        raise ValueError(f"u_slots must be (3, N={N}), got {u.shape}")
    if G.shape[1] != Nt:
        raise ValueError(f"G must have Nt={Nt} columns, got {G.shape}")
    Nr = G.shape[0]
    b, kappa = _rank_one(np.asarray(G, complex))
    h0 = float(np.sqrt(np.mean(np.abs(H) ** 2)))
    if not h0 > 0:
        raise ValueError("H_dl is zero")
    D = (Nr if cfg.snr_noise == "Nr" else N) * sigma2
    unorm = float(np.sum(u ** 2))
    u0raw = math.sqrt(unorm / (3 * N)) if unorm > 0 else 1.0
    if cfg.power_form == "normalised":
        st = np.linalg.norm(u, axis=1) / math.sqrt(N)
        st = np.where(st > 0, st, 1.0)
        us = u / st[:, None]
        u0, rho, form = 1.0, 1.0, "rows"
    else:
        st = np.ones(3)
        us = u / u0raw
        u0 = u0raw
        form = "slot" if cfg.power_form == "per-slot" else "rows"
        rho = 1.0 / u0raw ** 2 if form == "rows" else 1.0
    return _Data(N=N, Nt=Nt, Hs=H / h0, us=us, b=b, kappa=kappa, q=D * gamma_snr / (kappa * p_bs),
                 nu=N * sigma2 / (h0 ** 2 * p_bs), rho=rho, form=form, taylor=cfg.taylor, h0=h0, u0=u0,
                 obj_scale=u0raw ** 2, slot_scale=st, p_bs=p_bs, D=D, gamma=gamma_snr,
                 unorm2=np.sum(us ** 2, axis=1))


def _mu_bounds(us: np.ndarray) -> tuple[float, float]:
    """Bracket mu = max_{||z||=1} min_t |z^H u[t]|^2 (z complex, u[t] real rows of us)."""
    n2 = np.sum(us ** 2, axis=1)
    ub = float(np.min(n2))
    if ub <= 0:
        return 0.0, 0.0
    lb = 0.0
    M = us @ us.T
    if np.linalg.matrix_rank(M) == 3:
        Mi = np.linalg.inv(M)
        ph = np.linspace(0, 2 * np.pi, 73)[:-1]
        e2, e3 = np.exp(1j * ph)[:, None], np.exp(1j * ph)[None, :]
        val = (Mi[0, 0] + Mi[1, 1] + Mi[2, 2] + 2 * Mi[0, 1] * np.real(e2) + 2 * Mi[0, 2] * np.real(e3)
               + 2 * Mi[1, 2] * np.real(np.conj(e2) * e3))
        lb = float(1.0 / np.min(val))
    # single-direction candidates z = u[s]/||u[s]|| and the normalised sum
    for z in list(us) + [us.sum(0)]:
        nz = np.linalg.norm(z)
        if nz > 0:
            lb = max(lb, float(np.min((us @ z / nz) ** 2)))
    return min(lb, ub), ub


def snr_cap(u_slots, G, sigma2, p_bs, cfg, N: int | None = None) -> tuple[float, float]:
    """(certified, upper) bounds on the largest achievable min_t SNR (linear); equal for 'per-slot'."""
    u = np.asarray(u_slots, float)
    N = u.shape[1] if N is None else N
    b, kappa = _rank_one(np.asarray(G, complex))
    D = (G.shape[0] if cfg.snr_noise == "Nr" else N) * sigma2
    base = kappa * p_bs * float(np.sum(np.abs(b))) ** 2 / D
    if cfg.power_form == "per-slot":
        return base, base
    if cfg.power_form == "normalised":
        st = np.linalg.norm(u, axis=1) / math.sqrt(N)
        us, rho = u / np.where(st > 0, st, 1.0)[:, None], 1.0
    else:
        us, rho = u, 1.0
    lb, ub = _mu_bounds(us)
    return base * max(1.0, lb / rho), base * max(1.0, ub / rho)


def _check_cap(d: _Data, cfg, u_slots, G, sigma2) -> None:
    # the sensing beam alone reaches kappa P_BS ||b||_1^2 / D in every form: below it no bracket is needed
    if d.gamma <= d.kappa * d.p_bs * float(np.sum(np.abs(d.b))) ** 2 / d.D * (1 - 1e-9):
        return
    lo, hi = snr_cap(u_slots, G, sigma2, d.p_bs, cfg, d.N)
    g = d.gamma
    if g > hi * (1 + 1e-9):
        raise DownlinkInfeasible(
            f"gamma_SNR = {10 * np.log10(g):.2f} dB is infeasible: the per-antenna power P_BS = {d.p_bs:g} W caps "
            f"the echo SNR at gamma_max = kappa P_BS ||b||_1^2 / D = {hi:.4g} ({10 * np.log10(hi):.2f} dB) "
            f"[power_form={cfg.power_form}, snr_noise={cfg.snr_noise}]")
    if g > lo * (1 + 1e-9):
        raise DownlinkInfeasible(
            f"gamma_SNR = {10 * np.log10(g):.2f} dB: no feasible point can be certified; the cap lies in "
            f"[{lo:.4g}, {hi:.4g}] ([{10 * np.log10(lo):.2f}, {10 * np.log10(hi):.2f}] dB) for power_form={cfg.power_form}")


# ----------------------------------------------------------------------------------------------
# scaled-problem helpers (W is the scaled W^ acting on the rows of us)
# ----------------------------------------------------------------------------------------------
def _objective(d: _Data, W, v, a) -> float:
    R = d.Hs @ W
    R[np.diag_indices(d.N)] -= 1.0
    return float(d.N * np.vdot(R, R).real + np.vdot(d.Hs @ v, d.Hs @ v).real + d.nu * a)


def _power(d: _Data, W, v) -> np.ndarray:
    """Per-antenna power rows (scaled, in units of a^): (Nt, 3) for 'slot', (Nt,) for 'rows'."""
    if d.form == "slot":
        X = W @ d.us.T
        return np.abs(X) ** 2 + (np.abs(v) ** 2)[:, None]
    return d.rho * np.sum(np.abs(W) ** 2, axis=1) + np.abs(v) ** 2


def _snr_terms(d: _Data, W, v) -> np.ndarray:
    """|b^H x_t|^2 + |b^H v|^2 per slot (scaled: SNR = this / (q a^) * gamma)."""
    c = d.b.conj() @ (W @ d.us.T)
    return np.abs(c) ** 2 + abs(np.vdot(d.b, v)) ** 2


def _snr_rows(d: _Data, W0, v0):
    """Linearised SNR rows at (W0, v0):  Re{<Aw_t, W>} + Re{<av, v>} >= q a + e_t  as arrays.

    Returned as (Aw (3, Nt, N), av (Nt,), e (3,)) with <A, W> = sum conj(A) * W  ... i.e. row t reads
    2 Re{ sum(conj(Aw_t) W) + conj(av) . v } - e_t >= q a.
    """
    bH = d.b.conj()
    x0 = W0 @ d.us.T              # (Nt, 3)
    c = bH @ x0                   # (3,)
    dv = np.vdot(d.b, v0)         # b^H v0
    av = d.b * dv                 # conj(av).v = conj(dv) b^H v ... (b * dv)^H v = conj(dv) b^H v
    if d.taylor == "corrected":
        # 2 Re{conj(c_t) b^H W u_t}: coefficient matrix of W is conj(conj(c_t) b^* u_t^T) = c_t b u_t^T
        Aw = np.einsum("t,m,tn->tmn", c, d.b, d.us)
        e = np.abs(c) ** 2 + abs(dv) ** 2
    else:
        # eq. (taylor3): |c_t|^2 + 2||u_t||^2 Re{(b^H W0)^* . (b^H (W - W0))}
        r0 = bH @ W0              # (N,)
        Aw = np.einsum("t,m,n->tmn", d.unorm2, d.b, r0)
        e = -np.abs(c) ** 2 + 2 * d.unorm2 * np.vdot(r0, r0).real + abs(dv) ** 2
    return Aw, av, e


def _row_value(Aw, av, e, W, v) -> np.ndarray:
    return 2 * np.real(np.einsum("tmn,mn->t", Aw.conj(), W) + np.vdot(av, v)) - e


# ----------------------------------------------------------------------------------------------
# initial point
# ----------------------------------------------------------------------------------------------
def _initial_point(d: _Data):
    """A feasible point of P2-1: regularised ZF + an aligned sensing beam, best-scaled.

    All rows are invariant under (W, v, a) -> (cW, cv, c^2 a), so the unit-power point is rescaled by
    the c that minimises the objective.
    """
    W, v, a = _initial_unit(d)
    HW, Hv = d.Hs @ W, d.Hs @ v
    den = d.N * np.vdot(HW, HW).real + np.vdot(Hv, Hv).real + d.nu * a
    cs = d.N * np.trace(HW).real / den if den > 0 else 1.0
    if cs > 0:
        W, v, a = cs * W, cs * v, cs * cs * a
    return W, v, a


def _initial_unit(d: _Data):
    """Unit-power (a^ = 1) feasible point."""
    Hs, N, Nt = d.Hs, d.N, d.Nt
    reg = 1e-3 * np.trace(Hs @ Hs.conj().T).real / N
    W = Hs.conj().T @ np.linalg.solve(Hs @ Hs.conj().T + reg * np.eye(N), np.eye(N))
    pw = _power(d, W, np.zeros(Nt))
    W = W / math.sqrt(float(np.max(pw)))
    s = _snr_terms(d, W, np.zeros(Nt))
    B = float(np.sum(np.abs(d.b))) ** 2
    phase_b = np.where(np.abs(d.b) > 0, d.b / np.maximum(np.abs(d.b), 1e-300), 1.0)
    q = d.q * (1 + 1e-9)
    if np.min(s) >= q:
        return W, np.zeros(Nt, complex), 1.0
    smin = float(np.min(s))
    if q <= B:
        theta = min(1.0, max(0.0, (q - smin) / max(B - smin, 1e-300)) * (1 + 1e-9))
        theta = min(theta, 1.0)
        return W * math.sqrt(1 - theta), math.sqrt(theta) * phase_b, 1.0
    # row form with gamma above the v-only cap: light the target through W = b z^H / sqrt(rho)
    best = None
    for z in list(d.us) + [d.us.sum(0)] + _equalisers(d.us):
        nz = np.linalg.norm(z)
        if nz == 0:
            continue
        z = z / nz
        Ws = np.outer(phase_b, z.conj()) / math.sqrt(d.rho)
        val = float(np.min(_snr_terms(d, Ws, np.zeros(Nt))))
        if best is None or val > best[0]:
            best = (val, Ws)
    Ws = best[1]
    for theta in np.linspace(0.0, 1.0, 41)[1:]:
        Wc = (1 - theta) * W + theta * Ws
        Wc = Wc / math.sqrt(float(np.max(_power(d, Wc, np.zeros(Nt)))))
        if np.min(_snr_terms(d, Wc, np.zeros(Nt))) >= q:
            return Wc, np.zeros(Nt, complex), 1.0
    raise DownlinkInfeasible("no feasible initial point found for the row power form")


def _equalisers(us):
    M = us @ us.T
    if np.linalg.matrix_rank(M) < 3:
        return []
    Mi = np.linalg.inv(M)
    ph = np.linspace(0, 2 * np.pi, 73)[:-1]
    e2, e3 = np.meshgrid(np.exp(1j * ph), np.exp(1j * ph), indexing="ij")
    val = (Mi[0, 0] + Mi[1, 1] + Mi[2, 2] + 2 * Mi[0, 1] * np.real(e2) + 2 * Mi[0, 2] * np.real(e3)
           + 2 * Mi[1, 2] * np.real(np.conj(e2) * e3))
    i = np.unravel_index(np.argmin(val), val.shape)
    e = np.array([1.0, e2[i], e3[i]])
    # z with z^H u_t = conj(e_t) c : z = U^T Mi conj(e)
    return [us.T @ (Mi @ e.conj())]


# ----------------------------------------------------------------------------------------------
# P2-2 with cvxpy (reference)
# ----------------------------------------------------------------------------------------------
def _cvxpy_p22(d: _Data, W0, v0, a0, snr_rows: bool = True):
    import cvxpy as cp

    N, Nt = d.N, d.Nt
    W = cp.Variable((Nt, N), complex=True)
    v = cp.Variable(Nt, complex=True)
    a = cp.Variable(nonneg=True)
    obj = d.N * cp.sum_squares(d.Hs @ W - np.eye(N)) + cp.sum_squares(d.Hs @ v) + d.nu * a
    cons = []
    if d.form == "slot":
        X = W @ d.us.T
        for t in range(3):
            cons.append(cp.square(cp.abs(X[:, t])) + cp.square(cp.abs(v)) <= a)
    else:
        cons.append(d.rho * cp.sum(cp.square(cp.abs(W)), axis=1) + cp.square(cp.abs(v)) <= a)
    Aw, av, e = _snr_rows(d, W0, v0)
    for t in range(3 if snr_rows else 0):
        lhs = 2 * cp.real(cp.sum(cp.multiply(Aw[t].conj(), W)) + av.conj() @ v) - e[t]
        cons.append(lhs >= d.q * a)
    prob = cp.Problem(cp.Minimize(obj), cons)
    try:
        prob.solve(solver="CLARABEL")
    except cp.SolverError:
        return None
    if prob.status not in ("optimal", "optimal_inaccurate") or W.value is None:
        return None
    Wv, vv, av_ = W.value, v.value, float(a.value)
    # tighten a^ to the smallest value the rows allow (solver tolerance), keep SNR rows
    return Wv, vv, av_


# ----------------------------------------------------------------------------------------------
# P2-2 fast solver: a primal-dual interior-point method on the Lagrange dual (row power forms)
# ----------------------------------------------------------------------------------------------
class _Dual:
    """The Lagrange dual of P2-2 (row power forms) at one linearisation point.

    Scaled P2-2:  min f0(W, v) + nu0 a   s.t.  p_m = rho ||w_m||^2 + |v_m|^2 <= a      (m = 1..Nt)
                                               l_t = 2 Re{b^H W conj(g_t)} + 2 Re{conj(dv) b^H v} - e_t >= q a
    with f0 = N ||Hs W - I||^2 + ||Hs v||^2 and the rows of ``Gm`` the g_t (``k`` = 0 or 3 SNR rows;
    corrected minoriser: g_t = c_t us_t, c_t = b^H W0 us_t, dv = b^H v0, e_t = |c_t|^2 + |dv|^2).
    Multipliers z = (mu (Nt), nu (k)) >= 0; stationarity in a gives E^T z = nu0 with E = [1; -q].
    For fixed z the minimiser is (two Nt x Nt Hermitian solves)

        (N A + rho diag mu) W = N Hs^H + b r^T,  r = sum_t nu_t g_t;   (A + diag mu) v = b dv sum(nu)

    (A = Hs^H Hs), phi(z) = L(x*(z), z), grad phi = (p(x*), -l(x*)) and the Hessian is closed form.
    """

    def __init__(self, d: _Data, A, Gm=None, e=None, dv=0.0):
        self.d, self.A = d, A
        self.Nt, self.N = d.Nt, d.N
        self.k = 0 if Gm is None else Gm.shape[0]
        self.Gm = np.zeros((0, d.N), complex) if Gm is None else Gm
        self.e = np.zeros(0) if e is None else np.asarray(e, float)
        self.dv = complex(dv)
        self.use_v = self.k > 0 and abs(self.dv) > 0
        self.E = np.concatenate([np.ones(self.Nt), -d.q * np.ones(self.k)])
        self.NA = d.N * A
        self.NHH = d.N * d.Hs.conj().T
        self.NH = d.N * d.Hs
        self.di = np.diag_indices(self.Nt)
        self.zero_v = np.zeros(self.Nt, complex)
        self.zero_l = np.zeros(0)
        self.bc = d.b.conj()
        self.GmH = self.Gm.conj().T          # (N, k)

    def evaluate(self, z, hess=True):
        d, Nt, k, rho = self.d, self.Nt, self.k, self.d.rho
        mu, nu = z[:Nt], z[Nt:]
        K = self.NA.copy()
        K[self.di] += rho * mu
        X = _hpd_inv(K)
        W = X @ self.NHH
        if k:
            Xb = X @ d.b
            r = nu @ self.Gm
            W += np.outer(Xb, r)
        Wr, Wi = W.real, W.imag
        pw = rho * (np.einsum("ij,ij->i", Wr, Wr) + np.einsum("ij,ij->i", Wi, Wi))
        v = self.zero_v
        if k:
            Y = W @ self.GmH                                       # (Nt, k)
            lv = 2 * np.real(self.bc @ Y) - self.e
            if self.use_v:
                Kv = self.A.copy()
                Kv[self.di] += mu
                Xv = _hpd_inv(Kv)
                Xvb = Xv @ d.b
                S = self.dv * nu.sum()
                v = Xvb * S
                pw = pw + np.abs(v) ** 2
                bv = complex(self.bc @ v)
                lv = lv + 2 * np.real(np.conj(self.dv) * bv)
        else:
            lv = self.zero_l
        out = dict(W=W, v=v, p=pw, l=lv)
        if hess:
            n = Nt + k
            H = np.empty((n, n))
            Om = W @ W.conj().T
            H[:Nt, :Nt] = 2 * rho * rho * np.real(X * Om.T)
            if self.use_v:
                H[:Nt, :Nt] += 2 * np.real(Xv * np.outer(v.conj(), v))
            if k:
                B = -2 * rho * np.real(Xb[:, None] * Y.conj())              # (Nt, k)
                bXb = float(np.real(self.bc @ Xb))
                C = 2 * bXb * np.real(self.Gm.conj() @ self.Gm.T)          # [s, t] = 2 bXb Re{g_t^T conj(g_s)}
                if self.use_v:
                    B = B - 2 * np.real(Xvb * np.conj(v) * self.dv)[:, None]
                    C = C + 2 * abs(self.dv) ** 2 * float(np.real(self.bc @ Xvb))
                H[:Nt, Nt:] = B
                H[Nt:, :Nt] = B.T
                H[Nt:, Nt:] = C
            out["H"] = H
        return out


def _hpd_inv(K):
    """Inverse of a Hermitian positive definite matrix (Cholesky, LAPACK potrf/potri)."""
    c, info = _potrf(K, lower=False, clean=False, overwrite_a=True)
    if info != 0:
        raise np.linalg.LinAlgError("not positive definite")
    X, info = _potri(c, lower=False, overwrite_c=True)
    if info != 0:
        raise np.linalg.LinAlgError("potri failed")
    return _herm_upper(X)


_UPPER: dict = {}


def _herm_upper(X):
    """The Hermitian matrix whose upper triangle (diagonal included) is that of X (LAPACK leaves the
    lower triangle unspecified)."""
    n = X.shape[0]
    m = _UPPER.get(n)
    if m is None:
        m = _UPPER[n] = np.triu(np.ones((n, n), bool))
    return np.where(m, X, X.conj().T)


_potrf, _potri, _potrs_c = sla.lapack.get_lapack_funcs(("potrf", "potri", "potrs"), (np.zeros(1, complex),))
_dpotrf, _dpotrs = sla.lapack.get_lapack_funcs(("potrf", "potrs"), (np.zeros(1),))


def _primal(d: _Data, ev, x0):
    """A feasible primal point from the dual's minimiser: a = max p; if an SNR row is short, move toward
    the (feasible) linearisation point x0 = (W0, v0, a0) along the segment (p convex, l affine)."""
    W, v, p, lv = ev["W"], ev["v"], ev["p"], ev["l"]
    a = float(np.max(p))
    if lv.size == 0 or np.min(lv) >= d.q * a:
        return W, v, a, 0.0
    W0, v0, a0, l0 = x0
    # theta: largest in [0, 1] with theta a + (1 - theta) a0 <= min_t (theta l_t + (1 - theta) l0_t) / q
    if np.min(l0 - d.q * a0) < 0:       # x0 is not feasible for this P2-2 (accelerated linearisation)
        return W, v, a, 1.0
    th = 1.0
    for t in range(lv.size):
        num = l0[t] / d.q - a0
        den = (a - lv[t] / d.q) + num
        if den > 0:
            th = min(th, num / den)
    th = max(0.0, min(1.0, th * (1 - 1e-12)))
    Wt, vt = th * W + (1 - th) * W0, th * v + (1 - th) * v0
    at = float(np.max(_power(d, Wt, vt)))
    return Wt, vt, at, 1.0 - th


def _dual_ipm(d: _Data, dual: _Dual, x0, z0=None, tol=1e-7, max_iter=60, deadline=None):
    """Maximise phi over {z >= 0, E^T z = nu0} by a primal-dual (Mehrotra) interior-point method.

    KKT of min -phi: -grad phi - s + y E = 0, E^T z = nu0, z s = 0; at the solution y = a and s the
    primal slacks (a - p_m, l_t - q a).  Stop when the duality gap of the recovered feasible primal
    point, f(x, a) - phi(z) (phi(z) is a lower bound since z stays dual feasible), is <= tol f.
    """
    Nt, k = dual.Nt, dual.k
    n = Nt + k
    E = dual.E
    nu0 = d.nu
    if z0 is None or z0.size != n:
        z = np.concatenate([np.full(Nt, nu0 / Nt), np.zeros(k)])
        if k:
            z[Nt:] = nu0 / (d.q * Nt) if d.q > 0 else nu0 / Nt
            z[:Nt] = (nu0 + d.q * z[Nt:].sum()) / Nt
    else:
        z = np.maximum(np.asarray(z0, float), 0.0)
        zu = np.concatenate([np.full(Nt, nu0 / Nt), np.full(k, nu0 / (max(d.q, 1e-300) * Nt))])
        if k:
            zu[:Nt] = (nu0 + d.q * zu[Nt:].sum()) / Nt
        z = 0.95 * z + 0.05 * zu
        # restore E^T z = nu0 on the mu block
        z[:Nt] += (nu0 - float(E @ z)) / Nt
        if np.min(z[:Nt]) <= 0:
            z = zu
    ev = dual.evaluate(z)
    a = float(np.max(ev["p"]))
    y = a
    g = np.concatenate([-ev["p"], ev["l"]])
    s = y * E - g
    floor = 1e-3 * max(abs(y), 1e-300)
    s = np.maximum(s, floor)
    best = None
    gap = best_gap = np.inf
    stall = 0
    it = 0
    interrupted = False
    for it in range(1, max_iter + 1):
        Wp, vp, ap, moved = _primal(d, ev, x0) if k else (ev["W"], ev["v"], float(np.max(ev["p"])), 0.0)
        if moved:
            fp = _objective(d, Wp, vp, ap)
            phi = (_objective(d, ev["W"], ev["v"], 0.0) + float(z[:Nt] @ ev["p"]) - float(z[Nt:] @ ev["l"]))
            gap = fp - phi
        else:   # x = x*(z) itself: f - phi = nu0 a - mu.p + nu.l (no cancellation)
            gap = nu0 * ap - float(z[:Nt] @ ev["p"]) + float(z[Nt:] @ ev["l"])
            fp = None
        if best is None or gap < best[5]:
            best = (Wp, vp, ap, fp, z.copy(), gap)
        if deadline is not None and time.perf_counter() >= deadline:
            interrupted = True  # under a deadline: the caller checks the point's true SNR
            break
        fscale = nu0 * ap if fp is None else fp      # nu0 a <= f: a conservative scale
        if gap <= tol * fscale:
            break
        stall = stall + 1 if (gap > 0.5 * best_gap and gap < 1e-4 * fscale) else 0
        best_gap = min(best_gap, gap)
        if stall >= 3:          # rounding floor (cond(N A + diag mu) ~ 1/min mu): keep the best point
            break
        H = ev["H"]
        g = np.concatenate([-ev["p"], ev["l"]])
        rd = g - s + y * E
        mu_c = float(z @ s) / n
        M = H + np.diag(s / z)
        L, info = _dpotrf(M, lower=True, clean=False, overwrite_a=True)
        if info != 0:
            break
        Mi_E = _dpotrs(L, E, lower=True)[0]
        EMiE = float(E @ Mi_E)

        def solve(rc):
            Mi_rhs = _dpotrs(L, -rd - rc / z, lower=True)[0]
            dy = float(E @ Mi_rhs) / EMiE
            dz = Mi_rhs - dy * Mi_E
            ds = (-rc - s * dz) / z
            return dz, ds, dy

        # predictor
        rc = z * s
        dz, ds, dy = solve(rc)
        alpha = _max_step_all((z, dz), (s, ds))
        mu_aff = float((z + alpha * dz) @ (s + alpha * ds)) / n
        sigma = (mu_aff / mu_c) ** 3 if mu_c > 0 else 0.0
        # corrector
        rc = z * s + dz * ds - sigma * mu_c
        dz, ds, dy = solve(rc)
        alpha = min(1.0, 0.99 * _max_step_all((z, dz), (s, ds)))
        zn = z + alpha * dz
        corr = (nu0 - float(E @ zn)) / Nt      # keep E^T z = nu0 exactly (rounding)
        if np.min(zn[:Nt]) + corr > 0:
            zn[:Nt] += corr
        z, s, y = zn, s + alpha * ds, y + alpha * dy
        ev = dual.evaluate(z)
    Wp, vp, ap, fp, zb, gap = best
    if fp is None:
        fp = _objective(d, Wp, vp, ap)
    return Wp, vp, ap, dict(z=zb, gap=gap / max(abs(fp), 1e-300), iters=it, interrupted=interrupted)


def _max_step_all(*pairs) -> float:
    """min over (x, dx) pairs of the largest step keeping x + alpha dx >= 0 (inf if none limits):
    one pass over the concatenated vectors instead of a call per pair."""
    x = np.concatenate([p[0] for p in pairs])
    dx = np.concatenate([p[1] for p in pairs])
    neg = dx < 0
    if not neg.any():
        return np.inf
    return float(np.min(x[neg] / -dx[neg]))


def _fast_p22(d: _Data, W0, v0, a0, cache: dict, z0=None, tol=1e-7):
    """P2-2 (row power forms) through its dual; returns (W, v, a, info) or 'unsupported'."""
    if d.form != "rows":
        return "unsupported"
    if "A" not in cache:
        cache["A"] = d.Hs.conj().T @ d.Hs
    Aw, av, e = _snr_rows(d, W0, v0)
    # every Aw_t is rank one, b g_t^T:  g_t = Aw_t^T conj(b)  (||b|| = 1)
    Gm = np.einsum("tmn,m->tn", Aw, d.b.conj())
    dv = np.vdot(d.b, v0)
    dual = _Dual(d, cache["A"], Gm, e, dv)
    l0 = _row_value(Aw, av, e, W0, v0)
    return _dual_ipm(d, dual, (W0, v0, a0, l0), z0=z0, tol=tol)


def _fast_p22_at(d: _Data, c0, dv0, x0, cache: dict, z0=None, tol=1e-7):
    """P2-2 linearised at the echo amplitudes c0 (3,) and b^H v0 = dv0 (corrected minoriser, valid for
    any c0); x0 = (W, v, a) is a point of P2-1 used for the feasibility repair when it is feasible."""
    if "A" not in cache:
        cache["A"] = d.Hs.conj().T @ d.Hs
    Gm = c0[:, None] * d.us
    e = np.abs(c0) ** 2 + abs(dv0) ** 2
    dual = _Dual(d, cache["A"], Gm, e, dv0)
    W0, v0, a0 = x0
    l0 = 2 * np.real(np.conj(c0) * (d.b.conj() @ (W0 @ d.us.T)) + np.conj(dv0) * np.vdot(d.b, v0)) - e
    return _dual_ipm(d, dual, (W0, v0, a0, l0), z0=z0, tol=tol, deadline=cache.get("deadline"))


def _lin_params(d: _Data, W, v) -> np.ndarray:
    c = d.b.conj() @ (W @ d.us.T)
    dv = np.vdot(d.b, v)
    return np.concatenate([c.real, c.imag, [dv.real, dv.imag]])


def _fast_sca(d: _Data, W, v, a, hist, tol, max_iter, cache, z_sca, info):
    """The SCA of Algorithm 2 with Anderson acceleration of the linearisation point.

    The P2-2 of an iteration depends on the current point only through y = (c_t = b^H W u_t, b^H v)
    (8 reals): the SCA is the fixed-point map y -> y(x*(y)).  Anderson (depth 3) extrapolates y; the
    minoriser is valid at ANY y, so the accelerated P2-2's solution is checked against the true SNR and
    accepted only when it is feasible and lowers the objective; otherwise the plain SCA step is taken
    from the current point, so the history stays non-increasing and every iterate is feasible."""
    Ys, Fs = [], []
    ipm_tol = 1e-4
    n_ipm = 0
    status = "max_iter"
    it = 0
    y = _lin_params(d, W, v)
    n_acc = 0
    deadline = cache.get("deadline")
    for it in range(1, max_iter + 1):
        if deadline is not None and time.perf_counter() >= deadline:
            cache["expired"] = True     # the current iterate is feasible: it is the answer
            status = "time-limit"
            it -= 1
            break
        cand = []
        if len(Ys) >= 2:
            Gr = np.array(Fs) - np.array(Ys)            # residuals g_i = F(y_i) - y_i
            dG, dF = np.diff(Gr, axis=0), np.diff(np.array(Fs), axis=0)
            gam = np.linalg.lstsq(dG.T, Gr[-1], rcond=None)[0]
            cand.append(Fs[-1] - gam @ dF)
        cand.append(y)                                 # the plain SCA step
        accepted = None
        for j, yc in enumerate(cand):
            c0 = yc[0:3] + 1j * yc[3:6]
            dv0 = complex(yc[6], yc[7])
            Wn, vn, an, inf = _fast_p22_at(d, c0, dv0, (W, v, a), cache, z0=z_sca, tol=ipm_tol)
            n_ipm += inf["iters"]
            an = max(an, float(np.max(_power(d, Wn, vn))))
            if np.min(_snr_terms(d, Wn, vn)) < d.q * an * (1 - 1e-9):
                continue
            on = p21_objective(d, Wn, vn, an)
            if on > hist[-1] * (1 + 1e-12):
                continue
            accepted = (yc, Wn, vn, an, on, inf)
            n_acc += j == 0 and len(cand) == 2
            break
        if accepted is None:
            # no candidate improved: converged, or (deadline) the P2-2 solves were cut short
            status = "time-limit" if deadline is not None and time.perf_counter() >= deadline else "optimal"
            it -= 1
            break
        yc, W, v, a, on, inf = accepted
        z_sca = inf["z"]
        info["gap"] = inf["gap"]
        y_new = _lin_params(d, W, v)
        Ys.append(yc)
        Fs.append(y_new)
        if len(Ys) > 4:
            Ys.pop(0)
            Fs.pop(0)
        y = y_new
        hist.append(on)
        rel = abs(hist[-2] - on) / max(abs(on), 1e-300)
        if rel <= tol:
            if ipm_tol > 1e-7:
                ipm_tol = 1e-7
                continue
            status = "optimal"
            break
        ipm_tol = max(1e-7, min(ipm_tol, 1e-2 * rel))
    info["ipm_iters"] = info.get("ipm_iters", 0) + n_ipm
    info["accelerated"] = n_acc
    return W, v, a, it, status, z_sca


def _fast_free(d: _Data, cache: dict, z0=None, tol=1e-7):
    """The SNR-free problem (k = 0, v = 0): per-antenna-power regularised zero forcing, Nt multipliers."""
    if "A" not in cache:
        cache["A"] = d.Hs.conj().T @ d.Hs
    dual = _Dual(d, cache["A"])
    return _dual_ipm(d, dual, (None, None, None, None), z0=z0, tol=tol, deadline=cache.get("deadline"))


# ----------------------------------------------------------------------------------------------
# P2-1 directly: the Lagrange dual with the TRUE quadratic SNR rows (no SCA outer loop)
# ----------------------------------------------------------------------------------------------
class _NCDual:
    """Lagrange dual of P2-1 itself (row power forms).  Multipliers z = (mu (Nt), lam (3)) >= 0 with
    E^T z = nu0 (stationarity in a).  For fixed z the Lagrangian in W,

        N||Hs W - I||^2 + rho sum mu_m ||w_m||^2 - sum_t lam_t |b^H W us_t|^2,

    is a convex quadratic iff beta lam_max(L M L) < 1 (beta = b^H X b, X = (N A + rho diag mu)^-1,
    M = us us^T, L = diag sqrt(lam)); its minimiser is W = X N Hs^H + X b r^T with r = us^T (lam o c)
    and the echo amplitudes c = b^H W us^T from the 3 x 3 system (I - beta M Lam) c = b^H X N Hs^H us^T.
    The v part, ||Hs v||^2 + sum mu |v_m|^2 - (sum lam) |b^H v|^2, is bounded (minimum 0 at v = 0) iff
    Z = A + diag mu - (sum lam) b b^H >= 0: the dual is  max phi_W(z)  s.t. z >= 0, E^T z = nu0, Z >= 0,
    a concave maximisation whose value lower-bounds P2-1 at every dual-feasible z (weak duality)."""

    def __init__(self, d: _Data, A):
        self.d, self.A = d, A
        self.Nt, self.N = d.Nt, d.N
        self.E = np.concatenate([np.ones(d.Nt), -d.q * np.ones(3)])
        self.NA = d.N * A
        self.NHH = d.N * d.Hs.conj().T
        self.di = np.diag_indices(d.Nt)
        self.bc = d.b.conj()
        self.b = np.ascontiguousarray(d.b, complex)
        self.M = d.us @ d.us.T
        self.Mt = tuple(tuple(r) for r in self.M.tolist())     # Python floats for _sym3_max_eig
        self.Mh = np.linalg.cholesky(self.M + 1e-300 * np.eye(3)) if np.linalg.matrix_rank(self.M) == 3 else None

    def domain(self, z):
        """The cheap half of ``evaluate``: None when z is outside the dual domain, else the two
        Cholesky factors and the scalars the domain test needs (no inverse, no minimiser), so a
        rejected line-search trial costs two factorisations."""
        Nt, rho = self.Nt, self.d.rho
        mu, lam = z[:Nt], z[Nt:]
        if np.min(mu) <= 0 or np.min(lam) < 0:
            return None
        K = self.NA.copy()
        K.flat[::Nt + 1] += rho * mu
        cK, info = _potrf(K, lower=False, clean=False, overwrite_a=True)
        if info != 0:
            return None
        Xb = _potrs_c(cK, self.b, lower=False)[0]
        beta = float(np.real(self.bc @ Xb))
        wdom = beta * _sym3_max_eig(self.Mt, lam)
        self.margin = wdom
        if wdom >= 1 - 1e-12:
            return None
        # v block: Z = A + diag mu - sum(lam) b b^H >= 0  <=>  g = 1 - sum(lam) b^H Kv^-1 b > 0
        Kv = self.A.copy()
        Kv.flat[::Nt + 1] += mu
        cv, info = _potrf(Kv, lower=False, clean=False, overwrite_a=True)
        if info != 0:
            return None
        y = _potrs_c(cv, self.b, lower=False)[0]
        fv = float(np.real(self.bc @ y))
        L = float(lam.sum())
        g = 1.0 - L * fv
        self.margin = max(wdom, L * fv)
        if not fv > 0:
            return None
        # the v row gv = 1/fv - sum(lam) may be < 0 here: the IPM carries it with a slack, and
        # ``_nc_phi`` bounds the v part then (no line-search cut-backs at the concave v-domain edge)
        return dict(cK=cK, Xb=Xb, beta=beta, cv=cv, y=y, fv=fv, g=g, z=z)

    def evaluate(self, z, hess=True):
        """None when z is outside the dual domain; else W, c, p, phi (= phi_W) and, with hess, the
        gradient / Hessian of -phi_W and of the barrier pieces."""
        dm = self.domain(z)
        return None if dm is None else self.complete(dm, hess)

    def complete(self, dm, hess=True):
        """``evaluate`` from the factors of ``domain``: the minimiser W, its rows and echoes, and the
        derivatives."""
        d, Nt, rho = self.d, self.Nt, self.d.rho
        z, Xb, beta = dm["z"], dm["Xb"], dm["beta"]
        lam = z[Nt:]
        Xu, info = _potri(dm["cK"], lower=False, overwrite_c=True)
        if info != 0:
            return None
        X = _herm_upper(Xu)
        rW0 = Xb.conj() @ self.NHH                      # b^H X N Hs^H  (N,)
        cf = d.us @ rW0                                 # (3,)
        S = np.eye(3) - beta * self.M * lam[None, :]    # I - beta M Lam
        try:
            Si = _inv3(S)
        except np.linalg.LinAlgError:
            return None
        c = Si @ cf
        r = d.us.T @ (lam * c)
        W = X @ self.NHH
        W += Xb[:, None] * r[None, :]
        p = rho * np.einsum("ij,ij->i", W, W.conj()).real
        l = c.real ** 2 + c.imag ** 2
        out = dict(W=W, c=c, p=p, l=l, X=X, Si=Si, **dm)
        return self.hessian(out) if hess else out

    def hessian(self, out):
        """Add the gradient and Hessian of -phi_W to a ``complete(..., hess=False)`` result."""
        d, Nt, rho = self.d, self.Nt, self.d.rho
        W, c, X, Xb, beta = out["W"], out["c"], out["X"], out["Xb"], out["beta"]
        lam = out["z"][Nt:]
        n = Nt + 3
        # -phi_W: gradient (-p, l); Hessian 2 Re tr(J_i^H Q^-1 J_j), Q^-1 = X + rank-3 (Woodbury)
        H = np.empty((n, n))
        Om = W @ W.conj().T
        H[:Nt, :Nt] = 2 * rho * rho * np.real(X * Om.T)
        Gm = c[:, None] * d.us
        Y = W @ Gm.conj().T
        B = -2 * rho * np.real(Xb[:, None] * Y.conj())
        C = 2 * beta * np.real(Gm.conj() @ Gm.T)
        H[:Nt, Nt:] = B
        H[Nt:, :Nt] = B.T
        H[Nt:, Nt:] = C
        Kap = np.empty((n, 3), complex)
        Kap[:Nt] = rho * Xb.conj()[:, None] * (W @ d.us.T)
        Kap[Nt:] = -(c[:, None] * beta) * self.M
        T = lam[:, None] * out["Si"]                   # Lam S^-1
        T = 0.5 * (T + T.T)
        H += 2 * np.real(Kap.conj() @ T @ Kap.T)
        out["grad"] = np.concatenate([-out["p"], out["l"]])
        out["H"] = H
        return out


def _inv3(S):
    """Inverse of a 3 x 3 matrix by cofactors (np.linalg.solve's call overhead is ~30 us; this runs on
    every line-search trial of the P2-1 dual)."""
    (a, b, c), (d, e, f), (g, h, i) = S.tolist()
    A, B, C = e * i - f * h, f * g - d * i, d * h - e * g
    det = a * A + b * B + c * C
    if det == 0:
        raise np.linalg.LinAlgError("singular 3 x 3 system")
    return np.array([[A, c * h - b * i, b * f - c * e],
                     [B, a * i - c * g, c * d - a * f],
                     [C, b * g - a * h, a * e - b * d]]) / det


def _sym3_max_eig(M, lam) -> float:
    """Largest eigenvalue of L M L, L = diag(sqrt(lam)), M symmetric 3 x 3 (the trigonometric closed
    form in Python floats: a tenth of eigvalsh's call overhead, it runs on every line-search trial)."""
    (m00, m01, m02), (_, m11, m12), (_, _, m22) = M if isinstance(M, tuple) else M.tolist()
    l0, l1, l2 = (max(float(x), 0.0) for x in lam)
    a00, a11, a22 = m00 * l0, m11 * l1, m22 * l2
    a01, a02, a12 = m01 * math.sqrt(l0 * l1), m02 * math.sqrt(l0 * l2), m12 * math.sqrt(l1 * l2)
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    q = (a00 + a11 + a22) / 3.0
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p2 = b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * p1
    if p2 <= 1e-300:
        return q
    p = math.sqrt(p2 / 6.0)
    det = (b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02) + a02 * (a01 * a12 - b11 * a02))
    r = max(-1.0, min(1.0, det / (2.0 * p ** 3)))
    return q + 2.0 * p * math.cos(math.acos(r) / 3.0)


def _nc_phi(d: _Data, ev) -> float:
    """phi(z) = L(x*(z), z): the dual value, a lower bound on the (scaled) P2-1 optimum."""
    z = ev["z"]
    R = d.Hs @ ev["W"]
    R[np.diag_indices(d.N)] -= 1.0
    return float(d.N * np.vdot(R, R).real) + float(z[:d.Nt] @ ev["p"]) - float(z[d.Nt:] @ ev["l"])


def _nc_ipm(d: _Data, cache: dict, z0, tol=1e-7, max_iter=80, tau0=None):
    """Maximise the P2-1 dual (``_NCDual``) by a primal-dual (Mehrotra) interior-point method.

    Minimise F0 = -phi_W(z) s.t. z >= 0 (slacks s), E^T z = nu0 (multiplier y, = a at the solution) and
    the v-domain row gv(z) = 1/(b^H Kv^-1 b) - sum(lam) >= 0 (concave; multiplier tau = |b^H v|^2).
    The primal point: W = W*(z), v = sqrt(tau) Kv^-1 b / (b^H Kv^-1 b), a = max power row; steered onto
    the true SNR if a row is short (``_steer_point``); the stop is the CERTIFIED relative duality gap
    f(x) - phi(z) <= tol f (phi(z) lower-bounds P2-1 at every dual-feasible z).  Returns
    (W, v, a, info) or None."""
    if "A" not in cache:
        cache["A"] = d.Hs.conj().T @ d.Hs
    dual = _NCDual(d, cache["A"])
    if dual.Mh is None:
        return None
    Nt = d.Nt
    n = Nt + 3
    E = dual.E
    nu0 = d.nu
    zu = np.concatenate([np.full(Nt, nu0 / Nt), np.full(3, nu0 / (max(d.q, 1e-300) * Nt))])
    zu[:Nt] = (nu0 + d.q * zu[Nt:].sum()) / Nt
    z = np.maximum(np.asarray(z0, float), 0.0) if z0 is not None and len(z0) == n else zu.copy()
    z = 0.95 * z + 0.05 * zu
    z[:Nt] *= (nu0 + d.q * float(z[Nt:].sum())) / float(z[:Nt].sum())   # E^T z = nu0, mu > 0
    ev = dual.domain(z)
    k = 0
    while (ev is None or dual.margin > _M0) and k < 30:
        # outside the domain or hugging its edge (e.g. last period's multipliers on this period's
        # channel): shrink lam by the margin (beta lam_max(L M L) < 1 and sum(lam) b^H Kv^-1 b < 1),
        # rebalance mu
        z[Nt:] *= min(0.9, _M0 / max(getattr(dual, "margin", 2.0), 1e-300))
        z[:Nt] *= (nu0 + d.q * float(z[Nt:].sum())) / float(z[:Nt].sum())
        ev = dual.domain(z)       # the domain test only; the minimiser once the start is chosen
        k += 1
    if ev is not None:
        ev = dual.complete(ev)
    if ev is None:
        return None

    def gv_parts(ev):
        fv, yv = ev["fv"], ev["y"]
        ay = np.abs(yv) ** 2
        gval = 1.0 / fv - float(z[Nt:].sum())
        grad = np.concatenate([ay / fv ** 2, -np.ones(3)])
        return gval, grad

    def gv_hess(ev):
        fv, yv = ev["fv"], ev["y"]
        ay = np.abs(yv) ** 2
        Xv, _ = _potri(ev["cv"], lower=False, overwrite_c=False)
        Xv = _herm_upper(Xv)
        Hf = 2 * np.real(np.conj(yv)[:, None] * Xv * yv[None, :])
        Hm = 2 * np.outer(ay, ay) / fv ** 3 - Hf / fv ** 2
        Hg = np.zeros((n, n))
        Hg[:Nt, :Nt] = Hm
        return Hg

    a = float(np.max(ev["p"]))
    y = a
    gval, ggrad = gv_parts(ev)
    tau = 1e-6 * nu0 * a / max(gval, 1e-300) if not tau0 else 0.95 * tau0 + 1e-6 * nu0 * a / max(gval, 1e-300)
    s = y * E + ev["grad"] - tau * ggrad
    s = np.maximum(s, 1e-3 * max(abs(y), 1e-300) * np.abs(E))
    best = None
    phib = -np.inf
    it = 0
    n_eval = 1
    blow = 0
    sg = gval
    deadline = cache.get("deadline")
    for it in range(1, max_iter + 1):
        if deadline is not None and time.perf_counter() >= deadline:
            cache["expired"] = True
            # the current iterate steered onto the SNR: usually far better than the start points
            vv = math.sqrt(max(tau, 0.0)) * ev["y"] / ev["fv"]
            cand = _steer_point(d, ev["W"], vv)
            if cand[0] is not None:
                fp = _objective(d, *cand)
                if best is None or fp < best[3]:
                    best = (cand[0], cand[1], cand[2], fp, z.copy(), tau)
            break
        gval, ggrad = gv_parts(ev)
        rg = gval - sg           # the v row gv(z) = sg, sg > 0, is a residual of the Newton system
        vv = math.sqrt(max(tau, 0.0)) * ev["y"] / ev["fv"]
        W = ev["W"]
        pw = ev["p"] + np.abs(vv) ** 2
        ap = float(np.max(pw))
        feas = np.min(ev["l"] + abs(np.vdot(d.b, vv)) ** 2) >= d.q * ap * (1 + 1e-9)
        compl = float(z @ s) + tau * sg
        cand = None
        near = compl <= 1e2 * tol * nu0 * max(abs(y), ap) or it == max_iter
        if (near or feas) and (gval >= 0 or best is not None):
            # gv < 0: v^H Z v >= gv ||v||^2 >= gv Nt a_max with a_max = f_best / nu (any point better
            # than the best one has nu a <= f), so the bound stays valid
            ev["phi"] = _nc_phi(d, ev) + (min(gval, 0.0) * Nt * best[3] / nu0 if gval < 0 else 0.0)
            phib = max(phib, ev["phi"])
        if feas:
            cand = (W, vv, ap)
        elif near:
            # near the optimum (complementarity small): the steered point certifies the gap
            cand = _steer_point(d, W, vv)
            if cand[0] is None:
                cand = None
        if cand is not None:
            fp = _objective(d, *cand)
            if best is None or fp < best[3]:
                best = (cand[0], cand[1], cand[2], fp, z.copy(), tau)
        if best is not None and best[3] - phib <= tol * abs(best[3]):
            break
        # the W-domain boundary (beta lam_max(L M L) -> 1; x*(z) blows up, a >> y): the P2-1 dual
        # does not close its gap there (seen as a stall); give up early, the SCA takes over
        # (replay of a 300-period 60 dB trajectory: 3 iterations with a > 5 y on the edge flag 116 of the
        # 147 attempts that never close, at iteration ~19 instead of ~28, and 3 of 232 that do)
        blow = blow + 1 if (ap > 5 * abs(y) and getattr(dual, "margin", 0.0) > 0.999) else 0
        if blow >= 3:
            break
        # residuals
        r1 = ev["grad"] - s - tau * ggrad + y * E
        mu_c = (float(z @ s) + tau * sg) / (n + 1)
        H0 = ev["H"] - tau * gv_hess(ev) if tau > _GV_HESS * nu0 * abs(y) else ev["H"]
        Mx = H0 + np.diag(s / z) + (tau / sg) * np.outer(ggrad, ggrad)
        L, info = _dpotrf(Mx, lower=True, clean=False, overwrite_a=True)
        if info != 0:
            break
        Mi_E = _dpotrs(L, E, lower=True)[0]
        EMiE = float(E @ Mi_E)

        def solve(rz, rt):
            # rz = target z*s - (z s) terms; rt = target tau*sg - tau sg; the v row linearised,
            # gv + ggrad dz = sg + dsg
            rhs = -r1 + rz / z + ggrad * ((rt - tau * rg) / sg)
            Mi = _dpotrs(L, rhs, lower=True)[0]
            dy = float(E @ Mi) / EMiE
            dz = Mi - dy * Mi_E
            ds = (rz - s * dz) / z
            dsg = rg + float(ggrad @ dz)
            dtau = (rt - tau * dsg) / sg
            return dz, ds, dtau, dy, dsg

        dz, ds, dtau, dy, dsg = solve(-z * s, -tau * sg)
        ts, dts = np.array([tau, sg]), np.array([dtau, dsg])
        al = min(1.0, _max_step_all((z, dz), (s, ds), (ts, dts)))
        mu_aff = (float((z + al * dz) @ (s + al * ds)) + (tau + al * dtau) * (sg + al * dsg)) / (n + 1)
        sigma = min(1.0, (mu_aff / mu_c) ** 3) if mu_c > 0 else 0.0
        dz, ds, dtau, dy, dsg = solve(sigma * mu_c - z * s - dz * ds, sigma * mu_c - tau * sg - dtau * dsg)
        ts, dts = np.array([tau, sg]), np.array([dtau, dsg])
        alpha = min(1.0, 0.99 * _max_step_all((z, dz), (s, ds), (ts, dts)))
        en = None
        for _ in range(30):
            zn = z + alpha * dz
            zn[:Nt] += (nu0 - float(E @ zn)) / Nt
            if np.min(zn) > 0:
                dm = dual.domain(zn)      # a rejected trial costs two factorisations only
                n_eval += 1
                if dm is not None:
                    en = dual.complete(dm, hess=False)
                    # x*(z) blowing up (z running into the W-domain edge, where phi -> -inf): shorter step
                    if en is not None and (float(np.max(en["p"])) <= _BLOW * max(abs(y + alpha * dy), ap) or alpha < 1e-3):
                        en = dual.hessian(en)     # only for the accepted trial
                        break
                en = None
            alpha *= 0.5
        if en is None:
            break
        z, s, tau, y, ev = zn, s + alpha * ds, tau + alpha * dtau, y + alpha * dy, en
        sg += alpha * dsg
    if best is None:
        return None
    Wb, vb, ab, fb, zb, taub = best
    return Wb, vb, ab, dict(z=zb, tau=taub, gap=(fb - phib) / abs(fb), iters=it, evals=n_eval, f=fb)


# ----------------------------------------------------------------------------------------------
# Algorithm 2
# ----------------------------------------------------------------------------------------------
def p21_objective(d: _Data, W, v, a) -> float:
    """Physical P2-1 objective of a scaled point."""
    return d.obj_scale * _objective(d, W, v, a)


def _repair(d: _Data, W, v, a):
    """Make a (solver-tolerance) point exactly feasible: a^ = max(a^, max power rows), then check SNR."""
    a = max(float(a), float(np.max(_power(d, W, v))))
    return W, v, a


def _with_objective(d: _Data, W, v, a):
    return W, v, a, (p21_objective(d, W, v, a) if W is not None else None)


def _offer(info, W, v, a, f) -> None:
    """Keep the best feasible point seen (``info['best']``): what a solve stopped by its deadline returns."""
    if W is not None and (info.get("best") is None or f < info["best"][3]):
        info["best"] = (W, v, a, f)


def _p21_attempt(d: _Data, cache: dict, z0, hist, info, tau0=None):
    """Solve P2-1 through its own dual (``_nc_ipm``); accept the point when its certified relative gap
    is <= _P21_ACCEPT and it does not raise the history.  Returns (W, v, a) or None (SCA fallback; the
    multipliers found are kept for the warm start either way)."""
    res = _nc_ipm(d, cache, z0, tol=_P21_TOL, tau0=tau0)
    if res is None:
        info["method"] = "sca"          # the SCA fallback runs
        return None
    W, v, a, inf = res
    info["ipm_iters"] = info.get("ipm_iters", 0) + inf["iters"]
    info["z_nc"] = inf["z"]
    info["tau_nc"] = inf["tau"]
    f = p21_objective(d, W, v, a)
    _offer(info, W, v, a, f)        # feasible (or steered onto the SNR): a time-limit answer
    # a dual value above a feasible objective is no bound (the 3x3 echo system near singular at the
    # W-domain edge): it certifies nothing, so the SCA decides
    valid = inf["gap"] >= -1e-9
    below = not hist or f <= hist[-1] * (1 + 1e-9)
    if not (valid and inf["gap"] <= _P21_ACCEPT and below):
        info["method"] = "sca"          # the SCA fallback runs
        return None
    hist.append(f)
    info["gap"] = inf["gap"]
    info["method"] = "p21-dual"
    return W, v, a


def solve_downlink(u_slots, H_dl, G, sigma2, gamma_snr, p_bs, cfg, warm=None,
                   deadline: float | None = None) -> DownlinkSolution:
    """Algorithm 2: SCA on P2-1 via the convex problems P2-2 (see the module docstring).

    Step 0 (both solvers): solve the SNR-free convex problem (P2-2 without the sensing rows, v = 0).
    If its solution meets the TRUE sensing SNR it is globally optimal for P2-1 and the SCA has
    converged in one solve.  Otherwise the SCA runs from a feasible point (warm or ``_initial_point``).

    Raises ``DownlinkInfeasible`` (before solving) when gamma_snr exceeds the SNR cap
    gamma_max = kappa P_BS ||b||_1^2 / D (= beta^2 Nr Nt^2 P_BS / D for the ULA; per-slot form).

    ``deadline`` (a ``time.perf_counter()`` value; fast solver only): a real-time BS must send by then.
    The P2-1 dual and the SCA stop at it and the best FEASIBLE point found so far is returned with
    ``status = 'time-limit'`` (candidates: the P2-1 dual's feasible or steered points, the SNR-free
    optimum steered onto the target, last period's point, the generic initial point; the SCA's own
    iterates are feasible).  Feasibility never depends on the deadline, only optimality.
    """
    t_start = time.perf_counter()
    d = _prepare(u_slots, H_dl, G, sigma2, gamma_snr, p_bs, cfg)
    _check_cap(d, cfg, u_slots, G, sigma2)
    solver = cfg.solver
    ws = warm._warm if (warm is not None and getattr(warm, "_warm", None) is not None
                        and warm._warm.get("shape") == (d.Nt, d.N) and warm._warm.get("form") == d.form) else None
    if d.form == "slot":
        out = _solve_per_slot(d, cfg, G, t_start, ws, deadline, solver)
        if out is not None:
            return out
        # the slots' symbols are linearly dependent (e.g. N < 3): the literal cvxpy statement in W
        solver = "cvxpy"
    # the generic initial point is only needed by the cvxpy path and the SCA fallback (0.4 ms at N=50)
    hist: list = []
    W = v = a = None
    if solver != "fast":
        W, v, a = _initial_point(d)
        hist = [p21_objective(d, W, v, a)]
    cache: dict = {} if deadline is None or solver != "fast" else {"deadline": float(deadline)}
    info = {"gap": float("nan")}
    use_p21 = solver == "fast" and d.taylor == "corrected" and _P21_DUAL
    Wf = vf = None

    def expired() -> bool:
        return "deadline" in cache and (cache.get("expired", False) or time.perf_counter() >= cache["deadline"])

    def best_so_far() -> DownlinkSolution:
        # the deadline passed: the best feasible point known (there is always one, the initial point)
        for pt in _sca_starts(d, Wf, vf, ws):
            _offer(info, *_with_objective(d, *pt))
        if info.get("best") is None:
            W0, v0, a0 = _initial_point(d)
            _offer(info, W0, v0, a0, p21_objective(d, W0, v0, a0))
        Wb, vb, ab, fb = info["best"]
        info["method"] = "time-limit"
        return _finish(d, Wb, vb, ab, [fb], 0, solver, "time-limit", G, t_start, info, ws)

    z_nc = None if ws is None else ws.get("z_nc")
    if use_p21 and z_nc is not None and z_nc.size == d.Nt + 3 and ws.get("active_run", 0) >= 2:
        # last period's SNR row was active: solve P2-1's dual directly from its multipliers (it also
        # covers an SNR-slack period: the lam -> 0), no step 0
        out = _p21_attempt(d, cache, z_nc, hist, info, tau0=ws.get("tau_nc"))
        if out is not None:
            return _finish(d, *out, hist, 1, solver, "optimal", G, t_start, info, ws)
        if expired():
            return best_so_far()
    # ---- step 0: SNR-free problem
    if solver == "fast":
        Wf, vf, af, inf0 = _fast_free(d, cache, z0=None if ws is None else ws.get("z_free"))
        info["z_free"] = inf0["z"]
        info["gap"] = inf0["gap"]
        info["ipm_iters"] = info.get("ipm_iters", 0) + inf0["iters"]
    else:
        res = _cvxpy_p22(d, W, v, a, snr_rows=False)
        Wf = None
        if res is not None:
            Wf, vf, af = _repair(d, *res)
    if solver == "fast" and inf0.get("interrupted"):
        # stopped by the deadline: not the SNR-free optimum, so no optimality claim; a candidate only
        if np.min(_snr_terms(d, Wf, vf)) >= d.q * af * (1 + 1e-9):
            _offer(info, Wf, vf, af, p21_objective(d, Wf, vf, af))
        return best_so_far()
    if Wf is not None:
        of = p21_objective(d, Wf, vf, af)
        if np.min(_snr_terms(d, Wf, vf)) >= d.q * af * (1 + 1e-9) and (not hist or of <= hist[-1] * (1 + 1e-9)):
            hist.append(of)
            info["method"] = "snr-free"
            return _finish(d, Wf, vf, af, hist, 1, solver, "optimal", G, t_start, info, ws)
    if expired():
        return best_so_far()
    if use_p21:
        out = _p21_attempt(d, cache, np.concatenate([info["z_free"], np.zeros(3)]), hist, info)
        if out is not None:
            return _finish(d, *out, hist, 1, solver, "optimal", G, t_start, info, ws)
        if expired():
            return best_so_far()
    # ---- SCA from a feasible point: the SNR-free optimum steered onto the target, the warm point or
    # the generic initial point, whichever is best
    if not hist:
        W, v, a = _initial_point(d)
        hist = [p21_objective(d, W, v, a)]
    for sW, sv, sa in _sca_starts(d, Wf, vf, ws):
        osp = p21_objective(d, sW, sv, sa)
        if osp < hist[0]:
            W, v, a = sW, sv, sa
            hist = [osp]
    status = "max_iter"
    it = 0
    z_sca = None if ws is None else ws.get("z_sca")
    tol = cfg.sca_tol
    max_iter = cfg.sca_max_iter
    n_ipm = info.get("ipm_iters", 0)
    if solver == "fast" and d.taylor == "corrected" and _ANDERSON:
        W, v, a, it, status, z_sca = _fast_sca(d, W, v, a, hist, tol, max_iter, cache, z_sca, info)
        info["z_sca"] = z_sca
        return _finish(d, W, v, a, hist, it, solver, status, G, t_start, info, ws)
    ipm_tol = 1e-4
    for it in range(1, max_iter + 1):
        if solver == "fast":
            # inexact SCA: each P2-2 to a duality gap well below the last objective change (the
            # iterate is always exactly feasible, so this only affects the progress), final 1e-7
            Wn, vn, an, inf = _fast_p22(d, W, v, a, cache, z0=z_sca, tol=ipm_tol)
            z_sca = inf["z"]
            info["gap"] = inf["gap"]
            n_ipm += inf["iters"]
            res = (Wn, vn, an)
        else:
            res = _cvxpy_p22(d, W, v, a)
        if res is None:
            status = "solver-failed" if it > 1 else "infeasible-fallback"
            it -= 1
            break
        Wn, vn, an = _repair(d, *res)
        on = p21_objective(d, Wn, vn, an)
        if d.taylor == "corrected" and np.min(_snr_terms(d, Wn, vn)) < d.q * an * (1 - 1e-7):
            # solver tolerance left the SNR row short: keep the previous (feasible) point
            status = "optimal"
            it -= 1
            break
        if on > hist[-1] * (1 + 1e-9):
            status = "optimal"
            it -= 1
            break
        W, v, a = Wn, vn, an
        hist.append(on)
        rel = abs(hist[-2] - on) / max(abs(on), 1e-300)
        if rel <= tol:
            if solver == "fast" and ipm_tol > 1e-7:
                ipm_tol = 1e-7          # converged on inexact solves: finish with one exact solve
                continue
            status = "optimal"
            break
        ipm_tol = max(1e-7, min(ipm_tol, 1e-2 * rel))
    info["z_sca"] = z_sca
    info["ipm_iters"] = n_ipm
    return _finish(d, W, v, a, hist, it, solver, status, G, t_start, info, ws)


_ANDERSON = True          # fast SCA: Anderson-accelerated linearisation points (see _fast_sca)
# fast solver, taylor='corrected': solve P2-1 through its own Lagrange dual (``_nc_ipm``, certified
# global optimum when the gap closes); the SCA (Algorithm 2) is the fallback.  False: the SCA only.
_P21_DUAL = True
_P21_TOL = 1e-6           # stop: certified relative duality gap (= the acceptance level)
_P21_ACCEPT = 1e-6        # accept the P2-1 dual's point below this gap, else fall back to the SCA
# P2-1 dual start: lam shrunk until the domain margin is <= _M0, so the IPM starts off the edge where
# its first steps would be tiny (a warm start from last period's multipliers sits right on it)
_M0 = 0.9
# P2-1 dual line search: a trial whose x*(z) has a power row above _BLOW times the level y is halved
# (c50/c60 replays: 1.5 certified 250/300 and 221/300 periods, 10: 237 and fewer, none: 233 / 178)
_BLOW = 1.5
# the v row's curvature term -tau Hess(gv) enters the Newton matrix only when its multiplier tau
# (= |b^H v|^2) exceeds this fraction of nu y: below it the term changes the step by O(tau) and costs
# an Nt x Nt inverse per iteration (60 dB replay: median 16.0 -> 13.4 ms, the same certified periods;
# the certificate does not depend on it)
_GV_HESS = 1e-3
_SLOT_WARM_P21 = False
_SLOT_RELAX = True       # per-slot: the SNR-free step through the slot relaxations first (downlink_slot.free_relaxed)


def _steer_point(d: _Data, Wf, vf):
    """A feasible point near the SNR-free optimum Wf: W = Wf + beta b z^H with z^H us_t = e_t, the phase
    of c_t = b^H Wf us_t, so every slot's echo amplitude grows to |c_t| + beta; the smallest feasible
    beta is 0 or a root of one antenna's quadratic (row forms; bisection for the per-slot form), then
    the point is best-scaled (all rows are scale invariant)."""
    c = d.b.conj() @ (Wf @ d.us.T)
    M = d.us @ d.us.T
    if np.linalg.matrix_rank(M) < 3:
        return None, None, None
    e = np.where(np.abs(c) > 0, c / np.maximum(np.abs(c), 1e-300), 1.0)
    z = d.us.T @ np.linalg.solve(M, np.conj(e))          # us_t^T z = conj(e_t)  ->  z^H us_t = e_t
    D = np.outer(d.b, z.conj())
    v0 = np.asarray(vf, complex)
    # along W = Wf + beta D every echo amplitude is |c_t| + beta and (row forms) every power row is a
    # quadratic in beta: ok(beta) costs O(Nt + 3) instead of a product with us
    ac = np.abs(c)
    dv2 = abs(np.vdot(d.b, v0)) ** 2
    p0 = _power(d, Wf, v0)
    scale = float(np.sqrt(np.max(p0)))
    if d.form == "rows":
        p1 = 2 * d.rho * np.real(np.conj(d.b) * (Wf @ z))
        p2 = d.rho * np.abs(d.b) ** 2 * float(np.vdot(z, z).real)

        def ok_all(betas):   # ok() on a whole set of beta at once
            bb = betas[:, None]
            snr = np.min((ac[None, :] + bb) ** 2, axis=1) + dv2
            return snr >= d.q * np.max(p0[None, :] + bb * (p1[None, :] + bb * p2[None, :]), axis=1) * (1 + 1e-9)

        # for beta >= 0 the weakest slot is the one with the smallest |c_t|, so ok(beta) is
        # f_m(beta) = (|c|min + beta)^2 + |b^H v|^2 - q' (p0 + beta p1 + beta^2 p2)_m >= 0 for every
        # antenna m: the smallest feasible beta is 0 or a root of one f_m (taken just above the root)
        qq = d.q * (1 + 1e-9)
        cm = float(np.min(ac))
        A2 = 1.0 - qq * p2
        B1 = 2.0 * cm - qq * p1
        C0 = cm * cm + dv2 - qq * p0
        disc = B1 * B1 - 4.0 * A2 * C0
        okd = disc >= 0
        sq = np.sqrt(np.where(okd, disc, 0.0))
        qr = -0.5 * (B1 + np.where(B1 >= 0, sq, -sq))
        with np.errstate(divide="ignore", invalid="ignore"):
            roots = np.concatenate([np.where(okd, qr / A2, np.nan), np.where(okd, C0 / qr, np.nan)])
        roots = roots[np.isfinite(roots) & (roots > 0)]
        cands = np.concatenate([[0.0], np.sort(roots) * (1 + 1e-12)])
        okv = ok_all(cands)
        if not okv.any():
            return None, None, None
        hi = float(cands[int(np.argmax(okv))])
    else:
        def ok(beta):
            W = Wf + beta * D
            return np.min(_snr_terms(d, W, v0)) >= d.q * float(np.max(_power(d, W, v0))) * (1 + 1e-9)

        hi = scale
        for _ in range(60):
            if ok(hi):
                break
            hi *= 2.0
        else:
            return None, None, None
        lo = 0.0
        for _ in range(50):
            mid = 0.5 * (lo + hi)
            if ok(mid):
                hi = mid
            else:
                lo = mid
            if hi - lo <= 1e-10 * hi:
                break
    W = Wf + hi * D
    a = float(np.max(_power(d, W, v0)))
    HW, Hv = d.Hs @ W, d.Hs @ v0
    den = d.N * np.vdot(HW, HW).real + np.vdot(Hv, Hv).real + d.nu * a
    cs = d.N * np.trace(HW).real / den if den > 0 else 1.0
    if cs > 0:
        W, v0, a = cs * W, cs * v0, cs * cs * a
    return W, v0, a


def _sca_starts(d: _Data, Wf, vf, ws):
    """Feasible starts besides the initial point, in order: the SNR-free optimum steered onto the
    target, last period's point (as is if still feasible, else steered for this period's channel and u)."""
    out = []
    if Wf is not None:
        out.append(_steer_point(d, Wf, vf))
    if ws is not None:
        pt = _warm_point(d, ws)
        out.append(pt if pt[0] is not None else _steer_point(d, ws["W"], ws["v"]))
    return [pt for pt in out if pt[0] is not None]


def _warm_point(d: _Data, w: dict):
    W, v = w["W"], w["v"]
    a = float(np.max(_power(d, W, v)))
    if not a > 0 or np.min(_snr_terms(d, W, v)) < d.q * a * (1 + 1e-9):
        return None, None, None
    return W, v, a


def _finish(d: _Data, W, v, a, hist, it, solver, status, G, t_start, info=None, ws=None) -> DownlinkSolution:
    # scaled -> physical.  The symbols W_T multiplies are tx = u0 * us (raw u~, or ubar when
    # normalised, u0 = 1): W~ tx_t = u0 W^ us_t / h0  =>  W~ = W^/h0,  v~ = u0 v^/h0,
    # a~ = u0^2 a^ / (h0^2 P_BS);  W_T = W~/a, v = v~/a, a = sqrt(a~).
    aa = math.sqrt(d.u0 ** 2 * a / (d.h0 ** 2 * d.p_bs))
    W_T = W / (d.h0 * aa)
    v_T = d.u0 * v / (d.h0 * aa)
    tx = d.us * d.u0
    Gc = np.asarray(G, complex)
    X = W_T @ tx.T
    snr = (np.sum(np.abs(Gc @ X) ** 2, axis=0) + np.sum(np.abs(Gc @ v_T) ** 2)) / d.D
    if d.form == "slot":
        maxp = float(np.max(np.abs(X) ** 2 + (np.abs(v_T) ** 2)[:, None]))
    else:
        maxp = float(np.max(np.sum(np.abs(W_T) ** 2, axis=1) + np.abs(v_T) ** 2))
    if d.taylor == "printed" and np.min(snr) < d.gamma * (1 - 1e-6):
        status = "snr-violated"
    info = info or {}
    sol = DownlinkSolution(W_T=W_T, v=v_T, a=aa, objective=hist[-1], objective_history=list(hist),
                           snr=snr, iterations=it, solver=solver, status=Status(status), max_power=maxp,
                           slot_scale=d.slot_scale.copy(), gap=float(info.get("gap", float("nan"))),
                           ipm_iterations=int(info.get("ipm_iters", 0)), method=Method(info.get("method", "sca")),
                           solve_ms=1e3 * (time.perf_counter() - t_start))
    # SNR-active: the sensing row shaped this period's solution (the SCA's iterates end strictly
    # inside the row, so its periods count too; only a step-0 (SNR-free) optimum is not)
    active = bool(np.min(snr) <= d.gamma * (1 + 1e-6)) or info.get("method") in ("p21-dual", "sca")
    w = {"W": W, "v": v, "shape": (d.Nt, d.N), "form": d.form, "snr_active": active,
         # consecutive SNR-active periods: from 2 on the next period skips step 0 (see solve_downlink)
         "active_run": (ws.get("active_run", 0) + 1 if ws is not None else 1) if active else 0}
    for key in ("z_free", "z_sca", "z_nc", "tau_nc", "z_slot_free", "z_slot", "tau_slot", "z_slot_sca"):   # dual warm starts: keep the last known multipliers
        val = info.get(key)
        if val is None and ws is not None:
            val = ws.get(key)
        if val is not None:
            w[key] = val
    sol._warm = w
    return sol


def _solve_per_slot(d: _Data, cfg, G, t_start, ws, deadline, solver):
    """P2-1 with the per-slot power rows (``downlink_slot``): the reduced problem in X = W us^T.

    fast: the SNR-free problem through its slot relaxations (``downlink_slot.free_relaxed``: one or
    two slots' power rows, the rest met in Hs's null space), else its full dual (3 Nt multipliers); if
    its optimum meets the true SNR it is optimal ('snr-free').  Otherwise P2-1's own dual from those
    multipliers (or, after two SNR-active periods, from last period's);
    a relative gap <= 1e-6 is a certified optimum ('p21-dual').  An uncertified
    period returns the best feasible point found when a deadline is set ('time-limit'), else runs the
    SCA (Algorithm 2) with cvxpy in the reduced variables from it ('sca', at most cfg.sca_max_iter
    P2-2 solves).  cvxpy: step 0 and the SCA in the reduced variables.  None when the reduction does
    not apply (rank(us) < 3)."""
    from isac_ota.math import downlink_slot as dsl

    sd = dsl.SlotData(d)
    if not sd.ok:
        return None
    sc = d.obj_scale
    info: dict = {"gap": float("nan"), "ipm_iters": 0}
    zero = np.zeros(d.Nt, complex)

    def done(X, v, a, hist, it, status, method):
        info["method"] = method
        return _finish(d, sd.W_of(X), v, a, [sc * h for h in hist], it, solver, status, G, t_start, info, ws)

    def snr_ok(X, v, a):
        return np.min(sd.snr_terms(X, v)) >= d.q * a * (1 + 1e-9)

    def initial():
        W0, v0, _ = _initial_point(d)
        X0 = W0 @ d.us.T
        return X0, v0, float(np.max(sd.power(X0, v0)))

    cands = []          # feasible points (X, v, a, f): the answer of an uncertified, deadline-bound period

    def offer(X, v, a):
        if X is not None and snr_ok(X, v, a):
            cands.append((X, v, a, sd.objective(X, v, a)))

    def best():
        if not cands:
            offer(*initial())
        return min(cands, key=lambda c: c[3])

    if solver == "cvxpy":
        X0, v0, a0 = initial()
        f0 = sd.objective(X0, v0, a0)
        res = dsl.cvxpy_p22(sd, X0, v0, snr_rows=False)
        if res is not None and snr_ok(*res) and sd.objective(*res) <= f0 * (1 + 1e-9):
            return done(*res, [f0, sd.objective(*res)], 1, "optimal", "snr-free")
        start = (X0, v0, a0, f0)
        if res is not None:
            st = sd.steer(res[0], res[1])
            if st[0] is not None and sd.objective(*st) < f0:
                start = (*st, sd.objective(*st))
        X, v, a, hist, it, status = dsl.cvxpy_sca(sd, *start[:3], cfg.sca_tol, cfg.sca_max_iter)
        return done(X, v, a, hist, it, status, "sca")

    if deadline is not None:
        # real time: cheap feasible points first (regularised zero forcing at uniform multipliers, ~0.1 ms
        # each), so a period whose budget ends before the first interior-point iteration still sends a
        # good precoder (the generic initial point is ~1e3 x the optimum's objective at N = 10, 20 dB)
        c0 = d.nu / sd.P
        for c in (0.1 * c0, c0, 10 * c0):
            Xr = sd.ridge(c)
            if snr_ok(Xr, zero, float(np.max(sd.power(Xr, zero)))):
                offer(*sd.best_scale(Xr, zero, float(np.max(sd.power(Xr, zero)))))
            else:
                offer(*sd.steer(Xr, zero))
    z_act = None if ws is None else ws.get("z_slot")
    if _SLOT_WARM_P21 and z_act is not None and z_act.size == sd.P + 3 and ws.get("active_run", 0) >= 2:
        z0, tau0 = z_act, ws.get("tau_slot")
    else:
        # the slot relaxations first (Nt x Nt systems, ~10 iterations, for one kept slot): usually
        # tight, and then certified directly or, with an SNR row short, the start of P2-1's dual;
        # else the full 3 Nt dual
        rl = dsl.free_relaxed(sd, deadline=deadline) if _SLOT_RELAX else None
        if rl is not None:
            info["ipm_iters"] += rl["iters"]
        if rl is not None and rl["power_ok"]:
            Xf, af = rl["X"], rl["a"]
            info["z_slot_free"] = rl["z"]
            info["gap"] = rl["gap"]
            if rl["snr_ok"] and snr_ok(Xf, zero, af) and rl["gap"] <= dsl._ACCEPT:
                return done(Xf, zero, af, [sd.objective(Xf, zero, af)], 1, "optimal", "snr-free")
            offer(*sd.steer(Xf, zero))
            z0, tau0 = np.concatenate([rl["z"], np.zeros(3)]), None
            fr = False
        else:
            fr = dsl.free_ipm(sd, z0=None if ws is None else ws.get("z_slot_free"), deadline=deadline)
        if fr is False:
            pass
        elif fr is None:
            z0, tau0 = None, None
        else:
            Xf, af, inf = fr
            info["z_slot_free"] = inf["z"]
            info["ipm_iters"] += inf["iters"]
            info["gap"] = inf["gap"]
            if snr_ok(Xf, zero, af) and inf["gap"] <= dsl._ACCEPT and not inf["interrupted"]:
                return done(Xf, zero, af, [sd.objective(Xf, zero, af)], 1, "optimal", "snr-free")
            st = sd.steer(Xf, zero)
            offer(*st)
            z0, tau0 = np.concatenate([inf["z"], np.zeros(3)]), None
    if deadline is None or time.perf_counter() < deadline:
        res = dsl.slot_ipm(sd, z0=z0, tau0=tau0, deadline=deadline)
        if res is not None:
            X, v, a, inf = res
            info["z_slot"], info["tau_slot"] = inf["z"], inf["tau"]
            info["ipm_iters"] += inf["iters"]
            offer(X, v, a)
            if -1e-9 <= inf["gap"] <= dsl._ACCEPT and snr_ok(X, v, a):
                info["gap"] = inf["gap"]
                return done(X, v, a, [sd.objective(X, v, a)], 1, "optimal", "p21-dual")
    X, v, a, f = best()
    if not dsl._fits(deadline, sd.P, 3.0):      # an SCA step is a few interior-point iterations
        return done(X, v, a, [f], 0, "time-limit", "time-limit")
    # uncertified (P2-1's Lagrangian relaxation not tight, or its dual optimum on the W-domain edge):
    # Algorithm 2 from the best feasible point, every P2-2 through its own dual
    X, v, a, hist, it, status, z, n = dsl.fast_sca(sd, X, v, a, cfg.sca_tol, cfg.sca_max_iter, deadline,
                                                   None if ws is None else ws.get("z_slot_sca"))
    info["z_slot_sca"] = z
    info["ipm_iters"] += n
    return done(X, v, a, hist, it, status, "sca")
