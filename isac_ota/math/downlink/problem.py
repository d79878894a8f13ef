"""One period's problem, scaled (``_Data``, ``prepare``; docs/model.md "The downlink solver:
derivations", "Scaling"), the rank-one echo channel, the feasibility cap (``snr_cap``, ``_check_cap``:
``DownlinkInfeasible`` before any solve) and the scaled problem's objective, power and SNR rows."""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

from isac_ota.math.downlink.options import SolverOptions
from isac_ota.math.downlink.result import DownlinkInfeasible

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
    chan: ChannelPrep     # what depends on the channels only (A, the QR of Hs^H)


class ChannelPrep:
    """The part of a period's downlink problem that depends on the channels (H_dl, G) only, not on the
    control u: b and kappa of G (``rank_one``), h0 and Hs = H / h0, and on first use A = Hs^H Hs and the
    QR of Hs^H (``null_qr``).  A real-time BS builds it when the period's CHANNEL_STATE arrives
    (``warm_up``), before its uplink slots, so that work is off the path between BS_RX and DL_TX
    (issue 14 section 1); ``prepare`` builds it inline otherwise.  The same operations on the same
    arrays either way: the same numbers, bit for bit."""

    def __init__(self, H_dl: np.ndarray, G: np.ndarray):
        self.H, self.G = H_dl, G          # the arrays it was built from (``prepare`` checks identity)
        H = np.asarray(H_dl, complex)
        self.b, self.kappa = rank_one(np.asarray(G, complex))
        h0 = float(np.sqrt(np.mean(np.abs(H) ** 2)))
        if not h0 > 0:
            raise ValueError("H_dl is zero")
        self.h0, self.Hs = h0, H / h0

    def warm_up(self) -> ChannelPrep:
        """Compute the lazy parts now (A and the QR; not A's eigendecomposition, which only the full
        duals and the time limit's points need)."""
        self.A
        self.null_qr
        return self

    @functools.cached_property
    def A(self) -> np.ndarray:
        return self.Hs.conj().T @ self.Hs

    @functools.cached_property
    def null_qr(self):
        """(Vn, Hp) from the complete QR of Hs^H = Q [R1; 0] when Hs is well conditioned, N < Nt: Vn =
        Q[:, N:] an orthonormal basis of Hs's null space, Hp = Q[:, :N] R1^-H = Hs^+.  None otherwise (the
        callers then use A's eigendecomposition).  "Well conditioned": LAPACK's estimate of R1's reciprocal
        1-norm condition number above 1e-6 (trcon, ~26 us), i.e. cond(Hs) below ~1e6, the scale of
        ``SlotData._eig``'s eigenvalue cut at 1e-12 (cond_2 and cond_1 differ by at most a factor N; R1's
        diagonal alone, without pivoting, does not bound it).  Measured (60 x 50, load ~4): 0.33 ms
        against eigh's 0.87 ms."""
        N, Nt = self.Hs.shape
        if N >= Nt:
            return None
        Q, R = sla.qr(self.Hs.conj().T, mode="full", check_finite=False)
        R1 = R[:N]
        trcon = sla.get_lapack_funcs("trcon", (R1,))
        rcond, info = trcon(R1, norm="1", uplo="U", diag="N")
        if info != 0 or not rcond > 1e-6:
            return None
        Hp = sla.solve_triangular(R1, Q[:, :N].conj().T, lower=False, check_finite=False).conj().T
        return Q[:, N:], Hp


def rank_one(G: np.ndarray) -> tuple[np.ndarray, float]:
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


def prepare(u_slots, H_dl, G, sigma2, gamma_snr, p_bs, cfg, chan: ChannelPrep | None = None) -> _Data:
    """The scaled problem of one period; ``chan``: its channels' ``ChannelPrep`` built ahead from these
    same H_dl and G arrays (any other is ignored and built anew)."""
    u = np.asarray(u_slots, float)
    H = np.asarray(H_dl, complex)
    N, Nt = H.shape
    if u.shape != (3, N):
        raise ValueError(f"u_slots must be (3, N={N}), got {u.shape}")
    if G.shape[1] != Nt:
        raise ValueError(f"G must have Nt={Nt} columns, got {G.shape}")
    Nr = G.shape[0]
    if chan is None or chan.H is not H_dl or chan.G is not G:
        chan = ChannelPrep(H_dl, G)
    b, kappa, h0 = chan.b, chan.kappa, chan.h0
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
    return _Data(N=N, Nt=Nt, Hs=chan.Hs, us=us, b=b, kappa=kappa, q=D * gamma_snr / (kappa * p_bs),
                 nu=N * sigma2 / (h0 ** 2 * p_bs), rho=rho, form=form, taylor=cfg.taylor, h0=h0, u0=u0,
                 obj_scale=u0raw ** 2, slot_scale=st, p_bs=p_bs, D=D, gamma=gamma_snr,
                 unorm2=np.sum(us ** 2, axis=1), chan=chan)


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
    b, kappa = rank_one(np.asarray(G, complex))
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
def objective(d: _Data, W, v, a) -> float:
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


def linear_snr_rows(d: _Data, W0, v0):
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



def p21_objective(d: _Data, W, v, a) -> float:
    """Physical P2-1 objective of a scaled point."""
    return d.obj_scale * objective(d, W, v, a)


def repair(d: _Data, W, v, a):
    """Make a (solver-tolerance) point exactly feasible: a^ = max(a^, max power rows), then check SNR."""
    a = max(float(a), float(np.max(_power(d, W, v))))
    return W, v, a


def _with_objective(d: _Data, W, v, a):
    return W, v, a, (p21_objective(d, W, v, a) if W is not None else None)



@dataclass
class Run:
    """One solve's shared state on the row forms' path (was a string-keyed cache): the options, the
    deadline (None: offline), whether a loop hit it."""
    opts: SolverOptions
    deadline: float | None = None
    expired: bool = False

    def gram(self, d: _Data) -> np.ndarray:
        """A = Hs^H Hs, computed once per channel draw (``ChannelPrep.A``)."""
        return d.chan.A
