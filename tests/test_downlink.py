"""Downlink SCA (Algorithm 2, P2-1/P2-2): the fast dual solver against the cvxpy reference, feasibility,
monotonicity, infeasible caps."""
from __future__ import annotations

import time

import numpy as np
import pytest

from isac_ota.config import DownlinkConfig
from isac_ota.math import downlink as dl
from isac_ota.math.downlink import (linalg, p21_dual, p22_dual, problem, reference_cvxpy, slot, slot_p21, slot_p22,
                                    slot_relax, starts)

SIGMA2 = 1e-11


def psi(theta, M):
    return np.exp(1j * np.pi * np.arange(M) * np.cos(theta))


def instance(N, Nt, seed, L=6, beta=1.1e-4, alpha=np.pi / 4, uscale=30.0):
    """Geometric channels h = sum_l rho_l psi(theta_l)^T, rho ~ sqrt(1e-3 d^-2.5), d ~ 50 m."""
    rng = np.random.default_rng(seed)
    H = np.zeros((N, Nt), complex)
    for n in range(N):
        d = rng.uniform(40.0, 60.0)
        for _ in range(L):
            rho = np.sqrt(1e-3 * d ** -2.5) * (rng.standard_normal() + 1j * rng.standard_normal()) / np.sqrt(2)
            H[n] += rho * psi(rng.uniform(0, np.pi), Nt)
    G = beta * np.outer(psi(alpha, Nt), psi(alpha, Nt))
    u = uscale * rng.standard_normal((3, N))
    return u, H, G


def check_feasible(sol, u, gamma, form, p_bs=1.0, tol=1e-6):
    assert np.all(sol.snr >= gamma * (1 - tol)), (10 * np.log10(sol.snr), 10 * np.log10(gamma))
    if form == "per-slot":
        pw = np.max(np.abs(sol.W_T @ u.T) ** 2 + (np.abs(sol.v) ** 2)[:, None])
    else:
        pw = np.max(np.sum(np.abs(sol.W_T) ** 2, axis=1) + np.abs(sol.v) ** 2)
    assert pw <= p_bs * (1 + tol)
    assert sol.max_power <= p_bs * (1 + tol)
    h = np.array(sol.objective_history)
    assert np.all(np.diff(h) <= 1e-9 * np.abs(h[:-1]))
    assert np.isclose(sol.objective, h[-1])


def cap_db(u, G, cfg):
    return 10 * np.log10(dl.snr_cap(u, G, SIGMA2, 1.0, cfg)[0])


def pair(u, H, G, gamma, form, **kw):
    ref = dl.solve_downlink(u, H, G, SIGMA2, gamma, 1.0, DownlinkConfig(solver="cvxpy", power_form=form, **kw))
    fast = dl.solve_downlink(u, H, G, SIGMA2, gamma, 1.0, DownlinkConfig(solver="fast", power_form=form, **kw))
    return ref, fast


@pytest.mark.parametrize("form", ["normalised", "printed"])
@pytest.mark.parametrize("seed", [0, 3])
def test_fast_matches_cvxpy_snr_slack(form, seed):
    """SNR slack: the SNR-free optimum (v = 0) meets the true SNR, one solve, both solvers agree."""
    u, H, G = instance(6, 10, seed)
    gamma = 1.0      # 0 dB: far below what zero forcing lights the target with at this size
    ref, fast = pair(u, H, G, gamma, form)
    for sol in (ref, fast):
        check_feasible(sol, u, gamma, form)
        assert sol.iterations == 1 and sol.status == "optimal"
    # relative duality gap (stop at 1e-7; the printed scaling's near-zero-forcing conditioning floors it ~1e-6)
    assert fast.solver == "fast" and fast.gap <= (1e-6 if form == "normalised" else 1e-5)
    assert np.linalg.norm(fast.v) ** 2 < 1e-12
    # equal within 1e-4, or better than the reference (CLARABEL is inexact on the printed scaling)
    assert fast.objective <= ref.objective * (1 + 1e-4)
    assert fast.objective >= ref.objective * (1 - 1e-2)


@pytest.mark.parametrize("form", ["normalised", "printed"])
@pytest.mark.parametrize("N,Nt,seed,margin_db", [(6, 10, 1, 10.0), (8, 12, 2, 8.0)])
def test_fast_matches_cvxpy_snr_active(form, N, Nt, seed, margin_db):
    u, H, G = instance(N, Nt, seed)
    gamma = 10 ** ((cap_db(u, G, DownlinkConfig(power_form=form)) - margin_db) / 10)
    ref, fast = pair(u, H, G, gamma, form, sca_max_iter=40)
    for sol in (ref, fast):
        check_feasible(sol, u, gamma, form)
    assert fast.solver == "fast"
    assert np.min(fast.snr) <= gamma * 1.001          # the sensing row binds
    assert ref.iterations >= 2
    # the fast path solves P2-1 through its own dual (a certified optimum) or, when that dual's optimum
    # sits on the boundary of its W domain (the Lagrangian in W singular), falls back to the SCA
    assert fast.method in ("p21-dual", "sca") and (fast.method == "sca" or fast.gap <= 1e-6)
    assert fast.objective <= ref.objective * (1 + 1e-4)
    assert fast.objective >= ref.objective * (1 - 1e-2)


@pytest.mark.parametrize("form", ["normalised", "printed"])
@pytest.mark.parametrize("N,Nt,seed,margin_db", [(10, 12, 11, 3.0), (12, 16, 12, 12.0), (8, 10, 13, 1.0)])
def test_p21_dual_vs_cvxpy_snr_active(form, N, Nt, seed, margin_db):
    """SNR-active instances: the P2-1 dual path is within 1e-4 of (or below) the cvxpy SCA, feasible to
    1e-6, and its certified gap bounds it against ANY feasible point, the reference's included."""
    u, H, G = instance(N, Nt, seed)
    gamma = 10 ** ((cap_db(u, G, DownlinkConfig(power_form=form)) - margin_db) / 10)
    ref, fast = pair(u, H, G, gamma, form)
    for sol in (ref, fast):
        check_feasible(sol, u, gamma, form)
    assert np.min(fast.snr) <= gamma * 1.001
    assert fast.objective <= ref.objective * (1 + 1e-4)
    # the P2-1 dual certifies its point, or (dual optimum on its W-domain boundary) the SCA takes over
    assert fast.method in ("p21-dual", "sca")
    if fast.method == "p21-dual":
        assert fast.iterations == 1 and fast.gap <= 1e-6
        # weak duality: the dual value (1 - gap) f lower-bounds every feasible objective
        assert fast.objective * (1 - fast.gap) <= ref.objective * (1 + 1e-9)
    if form == "normalised":
        assert fast.method == "p21-dual"


def test_p21_dual_and_sca_fallback_agree():
    """With the P2-1 dual switched off the fast path is the SCA (Algorithm 2); both reach the same
    optimum within 1e-4 (the SCA from above)."""
    u, H, G = instance(10, 12, 11)
    cfg = DownlinkConfig(solver="fast", power_form="normalised", sca_max_iter=200, sca_tol=1e-9)
    gamma = 10 ** ((cap_db(u, G, cfg) - 3.0) / 10)
    p21 = dl.solve_downlink(u, H, G, SIGMA2, gamma, 1.0, cfg)
    sca = dl.solve_downlink(u, H, G, SIGMA2, gamma, 1.0, cfg, options=dl.SolverOptions(p21_dual=False))
    assert p21.method == "p21-dual" and sca.method == "sca" and sca.iterations >= 2
    for sol in (p21, sca):
        check_feasible(sol, u, gamma, "normalised")
    assert p21.objective <= sca.objective * (1 + 1e-7)
    assert sca.objective <= p21.objective * (1 + 1e-4)


def test_p21_dual_warm_start_skips_step0():
    """After two SNR-active periods the next one goes straight to the P2-1 dual from the last
    multipliers (no step 0) and reaches the cold-start optimum."""
    u, H, G = instance(10, 12, 11)
    cfg = DownlinkConfig(solver="fast", power_form="normalised")
    gamma = 10 ** ((cap_db(u, G, cfg) - 3.0) / 10)
    rng = np.random.default_rng(3)
    warm = None
    for k in range(3):
        Hk = H * (1 + 0.03 * k * rng.standard_normal(H.shape))
        uk = u * (1 + 0.01 * k)
        sol = dl.solve_downlink(uk, Hk, G, SIGMA2, gamma, 1.0, cfg, warm=warm)
        assert sol.method == "p21-dual" and sol.warm is not None and sol.warm.snr_active and sol.warm.z_nc is not None
        assert sol.warm.active_run == k + 1
        check_feasible(sol, uk, gamma, "normalised")
        warm = sol
    cold = dl.solve_downlink(uk, Hk, G, SIGMA2, gamma, 1.0, cfg)
    assert cold.warm is not None and cold.warm.z_free is not None
    assert abs(sol.objective - cold.objective) <= 1e-6 * cold.objective


def test_p21_dual_derivatives():
    """NCDual: gradient (-p, |c|^2) and the Hessian of -phi_W (with the Woodbury term of the quadratic
    SNR rows) match finite differences of phi_W."""
    u, H, G = instance(5, 8, 7)
    d = problem.prepare(u, H, G, SIGMA2, 1e5, 1.0, DownlinkConfig(power_form="normalised"))
    du = p21_dual.NCDual(d, d.Hs.conj().T @ d.Hs)
    rng = np.random.default_rng(0)
    z = 1e-2 + np.abs(rng.standard_normal(d.Nt + 3)) * 1e-2
    z[d.Nt:] *= 1e-3
    ev = du.evaluate(z)
    assert ev is not None

    def phi(z):
        return du.phi(du.evaluate(z, hess=False))

    def grad(z):
        return du.evaluate(z)["grad"]

    n, h = z.size, 1e-7
    I = np.eye(n)
    gn = np.array([(phi(z + h * I[i]) - phi(z - h * I[i])) / (2 * h) for i in range(n)])
    assert np.abs(-gn - ev["grad"]).max() <= 1e-6 * np.abs(gn).max()
    Hn = np.column_stack([(grad(z + h * I[i]) - grad(z - h * I[i])) / (2 * h) for i in range(n)])
    assert np.abs(Hn - ev["H"]).max() <= 1e-5 * np.abs(Hn).max()


def test_dual_hessian_and_gap():
    """The closed-form dual gradient/Hessian (with the nu block and v) match finite differences."""
    u, H, G = instance(5, 8, 7)
    d = problem.prepare(u, H, G, SIGMA2, 1e5, 1.0, DownlinkConfig(power_form="normalised"))
    A = d.Hs.conj().T @ d.Hs
    W0, v0, _ = starts.initial_point(d)
    rng = np.random.default_rng(0)
    v0 = v0 + 0.1 * (rng.standard_normal(d.Nt) + 1j * rng.standard_normal(d.Nt))
    Aw, av, e = problem.linear_snr_rows(d, W0, v0)
    du = p22_dual.P22Dual(d, A, np.einsum("tmn,m->tn", Aw, d.b.conj()), e, np.vdot(d.b, v0))
    z = 1e-2 + np.abs(rng.standard_normal(d.Nt + 3)) * 1e-2

    def phi_grad(z):
        ev = du.evaluate(z, hess=False)
        return np.concatenate([ev["p"], -ev["l"]])

    H0 = du.evaluate(z)["H"]
    h = 1e-6
    Hn = np.column_stack([(phi_grad(z + h * np.eye(z.size)[i]) - phi_grad(z - h * np.eye(z.size)[i])) / (2 * h)
                          for i in range(z.size)])
    assert np.abs(Hn + H0).max() <= 1e-5 * np.abs(Hn).max()


def test_infeasible_gamma_raises_with_cap():
    u, H, G = instance(6, 10, 4)
    cfg = DownlinkConfig(solver="fast", power_form="per-slot")
    cap = dl.snr_cap(u, G, SIGMA2, 1.0, cfg)[0]
    assert np.isclose(cap, (1.1e-4) ** 2 * 10 ** 2 * 1.0 / SIGMA2)   # beta^2 Nt^2 P_BS / sigma^2
    for form in ("normalised", "printed", "per-slot"):
        c = DownlinkConfig(solver="fast", power_form=form)
        hi = dl.snr_cap(u, G, SIGMA2, 1.0, c)[1]
        with pytest.raises(dl.DownlinkInfeasible, match="gamma_max"):
            dl.solve_downlink(u, H, G, SIGMA2, 1.01 * hi, 1.0, c)
    # just below the certified cap is feasible
    cfgn = DownlinkConfig(solver="fast", power_form="normalised", sca_max_iter=3)
    lo = dl.snr_cap(u, G, SIGMA2, 1.0, cfgn)[0]
    sol = dl.solve_downlink(u, H, G, SIGMA2, 0.98 * lo, 1.0, cfgn)
    check_feasible(sol, u, 0.98 * lo, "normalised")


@pytest.mark.parametrize("N,Nt,seed,margin_db", [(6, 10, 0, 60.0), (6, 10, 1, 10.0), (8, 12, 2, 8.0), (8, 10, 13, 1.0)])
def test_per_slot_fast_matches_cvxpy(N, Nt, seed, margin_db):
    """Per-slot power (the default): the fast path (SNR-free dual, P2-1's own dual with 3 Nt + 3
    multipliers, else the SCA from its best point) is feasible to 1e-9 and within 1e-4 of (or below)
    the cvxpy reference.  (Measured, not tested: on (10, 12, 11, 3 dB) and (12, 16, 12, 12 dB) the
    uncertified periods' SCA ends 3e-3 above the reference's, a different local optimum.)"""
    u, H, G = instance(N, Nt, seed)
    gamma = 10 ** ((cap_db(u, G, DownlinkConfig(power_form="per-slot")) - margin_db) / 10)
    ref, fast = pair(u, H, G, gamma, "per-slot")
    for sol in (ref, fast):
        check_feasible(sol, u, gamma, "per-slot", tol=1e-9)
    assert fast.solver == "fast" and fast.method in ("snr-free", "p21-dual", "sca")
    if fast.method in ("snr-free", "p21-dual"):
        assert fast.gap <= 1e-6 and fast.objective * (1 - fast.gap) <= ref.objective * (1 + 1e-7)
    assert fast.objective <= ref.objective * (1 + 1e-4)


def test_per_slot_reduction_equals_the_literal_problem():
    """The reduced P2-2 in X = W us^T (reference_cvxpy.cvxpy_p22) has the optimum of the literal P2-2 in W."""

    u, H, G = instance(5, 8, 4)
    cfg = DownlinkConfig(solver="cvxpy", power_form="per-slot")
    gamma = 10 ** ((cap_db(u, G, cfg) - 6.0) / 10)
    d = problem.prepare(u, H, G, SIGMA2, gamma, 1.0, cfg)
    sd = slot.SlotData(d)
    W0, v0, a0 = starts.initial_point(d)
    Wl, vl, al = problem.repair(d, *reference_cvxpy.cvxpy_p22_rows(d, W0, v0, a0))
    Xr, vr, ar = reference_cvxpy.cvxpy_p22(sd, W0 @ d.us.T, v0)
    fl, fr = problem.objective(d, Wl, vl, al), sd.objective(Xr, vr, ar)
    assert abs(fl - fr) <= 1e-5 * fl
    # the W of the reduced point carries its slots and has its objective
    Wr = sd.W_of(Xr)
    assert np.allclose(Wr @ d.us.T, Xr, atol=1e-12 * np.abs(Xr).max())
    assert problem.objective(d, Wr, vr, ar) == pytest.approx(fr, rel=1e-10)


def test_per_slot_dual_derivatives():
    """SlotData: the gradient (-p, |c|^2) and Hessian of -phi match finite differences."""

    u, H, G = instance(5, 8, 7)
    d = problem.prepare(u, H, G, SIGMA2, 1e5, 1.0, DownlinkConfig(power_form="per-slot"))
    sd = slot.SlotData(d)
    rng = np.random.default_rng(0)
    z = 1e-2 + np.abs(rng.standard_normal(sd.P + 3)) * 1e-2
    z[sd.P:] *= 1e-3
    ev = sd.complete(sd.domain(z.copy()))

    def phi(z):
        return sd.phi(sd.complete(sd.domain(z.copy()), hess=False))

    def grad(z):
        return sd.complete(sd.domain(z.copy()))["grad"]

    n, h = z.size, 1e-7
    I = np.eye(n)
    gn = np.array([(phi(z + h * I[i]) - phi(z - h * I[i])) / (2 * h) for i in range(n)])
    assert np.abs(-gn - ev["grad"]).max() <= 1e-6 * np.abs(gn).max()
    Hn = np.column_stack([(grad(z + h * I[i]) - grad(z - h * I[i])) / (2 * h) for i in range(n)])
    assert np.abs(Hn - ev["H"]).max() <= 1e-5 * np.abs(Hn).max()


@pytest.mark.parametrize("N,Nt,seed,margin_db", [(8, 12, 2, 8.0), (10, 12, 11, 3.0), (12, 16, 12, 12.0)])
def test_beam_start_is_feasible_with_the_beam_on(N, Nt, seed, margin_db):
    """SlotData.beam_start: a feasible point of the per-slot P2-1 (power rows at a, every SNR row with the
    1e-9 margin) whose sensing beam carries the echo (v != 0, so an SCA from it can use v), from the
    SNR-free optimum; and steered points, P2-1's certified candidates, pass the SNR test the per-slot
    orchestration admits them with (q a (1 + 5e-10); they sit ON q a (1 + 1e-9), so a test at that margin
    dropped them by rounding)."""
    u, H, G = instance(N, Nt, seed)
    cfg = DownlinkConfig(power_form="per-slot")
    gamma = 10 ** ((cap_db(u, G, cfg) - margin_db) / 10)
    d = problem.prepare(u, H, G, SIGMA2, gamma, 1.0, cfg)
    sd = slot.SlotData(d)
    W0, v0, _ = starts.initial_point(d)
    Xf, vf, af = reference_cvxpy.cvxpy_p22(sd, W0 @ d.us.T, v0, snr_rows=False)
    X, v, a = sd.beam_start(Xf)
    assert X is not None and sd.feasible(X, v, a)
    assert abs(np.vdot(d.b, v)) ** 2 >= 0.5 * d.q * a          # the beam, not X, carries the echo
    Xs, vs, as_ = sd.steer(Xf, np.zeros(Nt, complex))
    assert Xs is not None and np.min(sd.snr_terms(Xs, vs)) >= d.q * as_ * (1 + 5e-10)


def _relax_case(N, Nt, seed):

    u, H, G = instance(N, Nt, seed)
    d = problem.prepare(u, H, G, SIGMA2, 1.0, 1.0, DownlinkConfig(power_form="per-slot"))
    sd = slot.SlotData(d)
    W0, v0, _ = starts.initial_point(d)
    Xc, vc, ac = reference_cvxpy.cvxpy_p22(sd, W0 @ d.us.T, v0, snr_rows=False)     # the SNR-free optimum
    return d, sd, sd.objective(Xc, vc, ac)


@pytest.mark.parametrize("N,Nt,seed", [(6, 10, 0), (5, 8, 0), (12, 16, 2), (10, 12, 1)])
def test_slot_relaxation_bound_and_certificate(N, Nt, seed):
    """free_relaxed: every dual point of a slot relaxation (any mu > 0, sum nu) lower-bounds the cvxpy
    SNR-free optimum; the returned point is feasible for ALL slots' rows, at most the certified gap
    above that bound, so cvxpy's optimum sits between the two.  (On (6, 10, 0), (5, 8, 0) and
    (12, 16, 2) the full 3 Nt dual ``free_ipm`` ends uncertified 6-13 % above the optimum.)"""

    d, sd, f_ref = _relax_case(N, Nt, seed)
    zero = np.zeros(d.Nt, complex)
    r = slot_relax.free_relaxed(sd)
    assert r is not None and r.power_ok and r.gap <= 1e-6
    X, a = r.X, r.a
    assert np.max(sd.power(X, zero)) <= a * (1 + 1e-12)
    f = sd.objective(X, zero, a)
    assert f == pytest.approx(r.f, rel=1e-12)
    assert f * (1 - r.gap) <= f_ref * (1 + 1e-7)
    assert f_ref <= f * (1 + 1e-6)
    rng = np.random.default_rng(seed)
    by_norm = [int(t) for t in np.argsort(-np.linalg.norm(d.us, axis=1), kind="stable")]
    for kept in [(by_norm[0],), (by_norm[1],), (by_norm[2],), tuple(by_norm[:2])]:
        rl = slot_relax.SlotRelax(sd, list(kept) + [t for t in range(3) if t not in kept], len(kept))
        k = rl.Vn.shape[1]
        for _ in range(3):
            mu = rng.uniform(0.05, 1.0, rl.n)
            mu *= d.nu / mu.sum()
            ev = rl.evaluate(mu)
            th = rng.standard_normal((3 - len(kept)) * k) + 1j * rng.standard_normal((3 - len(kept)) * k)
            phi = sd.objective(rl.slots(ev["XS"], th), zero, 0.0) + float(mu @ ev["p"])
            assert phi <= f_ref * (1 + 1e-7)


def test_null_qr_matches_the_eigendecomposition_and_falls_back():
    """SlotData.null_qr (the QR of Hs^H): Vn spans the null space A's eigendecomposition finds (same
    projector), Hp = Hs^+ (pinv), W_perp and the slot relaxations' free columns as from eigh; a
    rank-deficient Hs (a repeated UAV channel) has no QR answer and takes the eigendecomposition path,
    with the same relaxation certificate."""
    u, H, G = instance(6, 10, 0)
    d = problem.prepare(u, H, G, SIGMA2, 1.0, 1.0, DownlinkConfig(power_form="per-slot"))
    sd = slot.SlotData(d)
    Vn, Hp = sd.null_qr
    assert Vn.shape == (d.Nt, d.Nt - d.N)
    assert np.abs(Vn.conj().T @ Vn - np.eye(d.Nt - d.N)).max() <= 1e-13
    Ve = sd.V[:, sd.sig == 0]
    assert np.abs(Vn @ Vn.conj().T - Ve @ Ve.conj().T).max() <= 1e-10
    assert np.abs(Hp - np.linalg.pinv(d.Hs)).max() <= 1e-10 * np.abs(Hp).max()
    sd_e = slot.SlotData(d)
    sd_e.null_qr = None                                  # the eigendecomposition path
    assert np.abs(sd.Wperp() - sd_e.Wperp()).max() <= 1e-10 * np.abs(sd_e.Wperp()).max()
    assert sd.perp() == pytest.approx(sd_e.perp(), rel=1e-9, abs=1e-12)
    for perm, S in (([2, 0, 1], 1), ([1, 0, 2], 2)):
        rl, rl_e = slot_relax.SlotRelax(sd, perm, S), slot_relax.SlotRelax(sd_e, perm, S)
        assert np.abs(rl.Yzf - rl_e.Yzf).max() <= 1e-10 * np.abs(rl_e.Yzf).max()
        assert np.abs(rl.Vn @ rl.Vn.conj().T - rl_e.Vn @ rl_e.Vn.conj().T).max() <= 1e-10
    r, r_e = slot_relax.free_relaxed(sd), slot_relax.free_relaxed(sd_e)
    assert r.power_ok and r_e.power_ok and r.kept == r_e.kept
    assert r.f == pytest.approx(r_e.f, rel=1e-9)
    # rank-deficient Hs: no QR answer, the eigendecomposition path certifies the same relaxation
    H2 = H.copy()
    H2[1] = H2[0]
    d2 = problem.prepare(u, H2, G, SIGMA2, 1.0, 1.0, DownlinkConfig(power_form="per-slot"))
    sd2 = slot.SlotData(d2)
    assert sd2.ok and sd2.null_qr is None
    r2 = slot_relax.free_relaxed(sd2)
    assert r2 is not None and r2.power_ok and r2.gap <= 1e-6
    assert np.max(sd2.power(r2.X, np.zeros(d2.Nt, complex))) <= r2.a * (1 + 1e-12)
    R = d2.Hs @ sd2.Wperp() - (np.eye(d2.N) - sd2.Ub.T @ sd2.Ub)
    assert sd2.perp() == pytest.approx(float(d2.N * np.vdot(R, R).real), rel=1e-12)
    # ill-conditioned without a small pivot: Hs^H = Q K with K unit upper triangular, -c above the diagonal
    # (R's diagonal all ones, cond(K) 8.3e3 at c = 3, 5.1e6 at c = 10): QR only below the ~1e6 the eigenvalue
    # cut allows
    Q = np.linalg.qr(np.random.default_rng(3).standard_normal((d.Nt, d.N)))[0]
    for c, qr_ok in ((3.0, True), (10.0, False)):
        K = np.eye(d.N) + np.triu(-c * np.ones((d.N, d.N)), 1)
        H3 = (Q @ K).conj().T * np.abs(H).max()
        d3 = problem.prepare(u, H3, G, SIGMA2, 1.0, 1.0, DownlinkConfig(power_form="per-slot"))
        dg = np.abs(np.diagonal(np.linalg.qr(d3.Hs.conj().T)[1]))
        assert dg.min() >= 0.99 * dg.max()               # R's diagonal alone would pass both
        assert (slot.SlotData(d3).null_qr is not None) == qr_ok


@pytest.mark.parametrize("S,orig", [(1, True), (1, False), (2, True), (2, False)])
def test_slot_relaxation_derivatives(S, orig):
    """SlotRelax.evaluate: d phi / d mu = p and d p / d mu = -H (finite differences), both in the original
    basis (the default) and in A's eigenbasis, which agree to 1e-8."""

    u, H, G = instance(5, 8, 7)
    d = problem.prepare(u, H, G, SIGMA2, 1.0, 1.0, DownlinkConfig(power_form="per-slot"))
    sd = slot.SlotData(d)
    rl = slot_relax.SlotRelax(sd, [1, 0, 2] if S == 2 else [2, 0, 1], S)
    assert rl.orig
    rl.orig = orig
    zero = np.zeros(d.Nt, complex)
    th = np.zeros((3 - S) * rl.Vn.shape[1], complex)
    rng = np.random.default_rng(1)
    mu = d.nu * (0.2 + rng.uniform(size=rl.n)) / rl.n

    def phi(m):
        ev = rl.evaluate(m)
        return sd.objective(rl.slots(ev["XS"], th), zero, 0.0) + float(m @ ev["p"])

    ev = rl.evaluate(mu)
    rl.orig = not orig
    ev2 = rl.evaluate(mu)
    rl.orig = orig
    assert np.linalg.norm(ev2["x"] - ev["x"]) <= 1e-8 * np.linalg.norm(ev["x"])
    h = 1e-4 * float(mu.min())
    I = np.eye(rl.n)
    gn = np.array([(phi(mu + h * I[i]) - phi(mu - h * I[i])) / (2 * h) for i in range(rl.n)])
    assert np.abs(gn - ev["p"]).max() <= 1e-5 * np.abs(ev["p"]).max()
    Jn = np.column_stack([(rl.evaluate(mu + h * I[i])["p"] - rl.evaluate(mu - h * I[i])["p"]) / (2 * h)
                          for i in range(rl.n)])
    # the original basis sets H's upper triangle only (all the Newton step reads)
    Hu = np.triu(ev["H"])
    assert np.abs(np.triu(Jn) + Hu).max() <= 1e-5 * np.abs(Hu).max()


def test_per_slot_relaxation_path_agrees_with_the_full_dual():
    """solve_downlink with and without the relaxations (SolverOptions.slot_relax) on an SNR-slack period the
    full dual certifies: both 'snr-free', the same objective within the certified gaps."""
    u, H, G = instance(10, 12, 1)
    cfg = DownlinkConfig(power_form="per-slot")
    gamma = 10 ** ((cap_db(u, G, cfg) - 60.0) / 10)
    a = dl.solve_downlink(u, H, G, SIGMA2, gamma, 1.0, cfg)
    b = dl.solve_downlink(u, H, G, SIGMA2, gamma, 1.0, cfg, options=dl.SolverOptions(slot_relax=False))
    for sol in (a, b):
        check_feasible(sol, u, gamma, "per-slot", tol=1e-9)
        assert sol.method == "snr-free" and sol.gap <= 1e-6
    assert a.objective == pytest.approx(b.objective, rel=2e-6)
    assert a.ipm_iterations < b.ipm_iterations


def test_per_slot_deadline_returns_a_feasible_point():
    u, H, G = instance(10, 12, 11)
    cfg = DownlinkConfig(power_form="per-slot")
    gamma = 10 ** ((cap_db(u, G, cfg) - 3.0) / 10)

    sol = dl.solve_downlink(u, H, G, SIGMA2, gamma, 1.0, cfg, deadline=time.perf_counter() + 1e-4)
    assert sol.status in ("time-limit", "optimal")
    check_feasible(sol, u, gamma, "per-slot", tol=1e-9)


def test_rank_deficient_slots_use_the_literal_reference():
    u, H, G = instance(2, 6, 5)            # N = 2 < 3 slots: us us^T singular, no reduction
    sol = dl.solve_downlink(u, H, G, SIGMA2, 10.0, 1.0, DownlinkConfig(solver="fast", power_form="per-slot",
                                                                       sca_max_iter=3))
    assert sol.solver == "cvxpy"
    check_feasible(sol, u, 10.0, "per-slot")
    u, H, G = instance(4, 6, 5)
    sol = dl.solve_downlink(u, H, G, SIGMA2, 10.0, 1.0, DownlinkConfig(solver="cvxpy", taylor="printed",
                                                                       snr_noise="printed", sca_max_iter=3,
                                                                       power_form="normalised"))
    assert sol.status in ("optimal", "max_iter", "snr-violated")

def test_warm_start_reuses_multipliers():
    u, H, G = instance(6, 10, 8)
    cfg = DownlinkConfig(solver="fast", power_form="normalised")
    a = dl.solve_downlink(u, H, G, SIGMA2, 100.0, 1.0, cfg)
    b = dl.solve_downlink(u * 1.01, H, G, SIGMA2, 100.0, 1.0, cfg, warm=a)
    assert a.warm is not None and a.warm.z_free is not None and b.gap <= 1e-6
    check_feasible(b, u * 1.01, 100.0, "normalised")


def test_normalised_mapping_recovers_u():
    """With power_form='normalised' the UAV recovers u via uav_scale (noise-free check)."""
    u, H, G = instance(4, 8, 6)
    sol = dl.solve_downlink(u, H, G, SIGMA2, 10.0, 1.0, DownlinkConfig(solver="fast", power_form="normalised"))
    zeta = sol.zeta(u, np.zeros(3))
    z = H @ zeta                              # (N, 3)
    rec = z * sol.uav_scale[None, :]
    assert np.linalg.norm(rec - u.T) / np.linalg.norm(u) < 0.05


def test_p21_dual_point_with_an_invalid_bound_falls_back_to_sca(monkeypatch):
    """A 'dual value' above a feasible objective (negative gap) certifies nothing: the SCA decides."""
    fake_point = (np.zeros((2, 2)), np.zeros(2), 1.0)
    monkeypatch.setattr(p21_dual, "nc_ipm", lambda *a, **k: (*fake_point, dl.IPMInfo(z=None, tau=0.0, gap=-0.5,
                                                                                       iters=3, evals=3, f=1.0)))
    monkeypatch.setattr(p21_dual, "p21_objective", lambda *a, **k: 0.5)
    info = dl.SolveInfo()
    assert p21_dual.p21_attempt(None, None, None, [1.0], info) is None and info.method == "sca"
    # the same point with a valid, closed gap is accepted
    monkeypatch.setattr(p21_dual, "nc_ipm", lambda *a, **k: (*fake_point, dl.IPMInfo(z=None, tau=0.0, gap=1e-8,
                                                                                       iters=3, evals=3, f=1.0)))
    info = dl.SolveInfo()
    assert p21_dual.p21_attempt(None, None, None, [1.0], info) is not None and info.method == "p21-dual"


def test_max_step2_equals_max_step_all():
    """ipm._max_step2 (the simplex Newton step's step to the boundary) is _max_step_all on (z, dz), (s, ds)
    bit for bit: directions with and without negative entries, zeros, z = 0, wide magnitudes."""
    from isac_ota.math.downlink import ipm
    rng = np.random.default_rng(5)
    for n in (1, 3, 60, 180):
        for _ in range(300):
            z = rng.random(n) * 10.0 ** rng.uniform(-12, 3, n)
            s = rng.random(n) * 10.0 ** rng.uniform(-12, 3, n)
            z[rng.random(n) < 0.05] = 0.0
            dz = rng.standard_normal(n) * 10.0 ** rng.uniform(-9, 3, n) * (rng.random(n) < 0.7)
            ds = rng.standard_normal(n) * 10.0 ** rng.uniform(-9, 3, n) * (rng.random(n) < 0.7)
            for a, b in ((dz, ds), (np.abs(dz), ds), (dz, np.abs(ds)), (np.abs(dz), np.abs(ds))):
                assert ipm._max_step2(z, a, s, b) == linalg._max_step_all((z, a), (s, b))


def test_sym3_max_eig_matches_eigvalsh():
    # the W-domain test of the P2-1 dual runs on this closed form: it must equal LAPACK to rounding,
    # including zero multipliers and repeated eigenvalues
    rng = np.random.default_rng(3)
    cases = [(np.eye(3), np.ones(3)), (np.eye(3), np.zeros(3)), (np.ones((3, 3)), np.array([1.0, 0.0, 2.0]))]
    for _ in range(500):
        U = rng.standard_normal((3, 40))
        cases.append((U @ U.T, rng.exponential(size=3) * (rng.random(3) > 0.2)))
    for M, lam in cases:
        sl = np.sqrt(lam)
        ref = float(np.max(np.linalg.eigvalsh(sl[:, None] * M * sl[None, :])))
        assert abs(linalg.sym3_max_eig(M, lam) - ref) <= 1e-12 * max(ref, 1.0)


def test_rank_one_fast_path_and_rejection():
    rng = np.random.default_rng(5)
    a = np.exp(1j * rng.uniform(0, 6.3, 8))
    t = np.exp(1j * rng.uniform(0, 6.3, 6))
    G = 2e-4 * np.outer(a, t)
    b, kappa = problem.rank_one(G)
    assert np.isclose(np.linalg.norm(b), 1.0)
    assert np.isclose(kappa, np.linalg.norm(G, 2) ** 2, rtol=1e-12)
    assert np.isclose(abs(np.vdot(b, t.conj())) / np.linalg.norm(t), 1.0, rtol=1e-12)   # G = w b^H
    with pytest.raises(ValueError, match="rank one"):
        problem.rank_one(G + 1e-3 * np.max(np.abs(G)) * rng.standard_normal(G.shape))
    with pytest.raises(ValueError, match="zero"):
        problem.rank_one(np.zeros((4, 6), complex))


@pytest.mark.parametrize("budget_s", [-1.0, 0.002, 100.0])
def test_deadline_returns_a_feasible_point(budget_s):
    # a real-time BS passes its DL_TX deadline: a past deadline or one hit mid-solve gives the best
    # feasible point so far (status 'time-limit', never an infeasible one); a generous one changes nothing


    u, H, G = instance(12, 16, 4)
    cfg = DownlinkConfig(solver="fast", power_form="normalised")
    gamma = 10 ** ((cap_db(u, G, cfg) - 3.0) / 10)     # SNR-active: the P2-1 dual / SCA path runs
    free = dl.solve_downlink(u, H, G, SIGMA2, gamma, 1.0, cfg)
    assert free.method in ("p21-dual", "sca")
    sol = dl.solve_downlink(u, H, G, SIGMA2, gamma, 1.0, cfg, deadline=time.perf_counter() + budget_s)
    check_feasible(sol, u, gamma, "normalised")
    if budget_s < 0:
        assert sol.status == "time-limit" and sol.method == "time-limit"
    if budget_s > 10:
        assert sol.status != "time-limit"
        assert np.isclose(sol.objective, free.objective, rtol=1e-9)
    assert sol.objective >= free.objective * (1 - 1e-6)   # a deadline never beats the full solve


class _TickClock:
    """A deterministic clock for ``SolverOptions.clock``: every perf_counter() call advances 1 ms, so a
    deadline expires after a fixed number of the solver's checks."""

    def __init__(self):
        self.t = 0.0

    def perf_counter(self):
        self.t += 1e-3
        return self.t


def test_deadline_stops_the_sca_with_a_feasible_iterate():
    # the SCA fallback under a deadline: it stops between (or inside) its P2-2 solves and returns its
    # current iterate, feasible, between the start and the unlimited SCA's objective
    u, H, G = instance(12, 16, 4)
    cfg = DownlinkConfig(solver="fast", power_form="normalised", sca_max_iter=40, sca_tol=1e-9)
    gamma = 10 ** ((cap_db(u, G, cfg) - 3.0) / 10)
    sca_only = dl.SolverOptions(p21_dual=False)             # force Algorithm 2 itself
    full = dl.solve_downlink(u, H, G, SIGMA2, gamma, 1.0, cfg, options=sca_only)
    assert full.method == "sca" and full.iterations >= 4
    clock = _TickClock()
    ticking = dl.SolverOptions(p21_dual=False, clock=clock.perf_counter)
    seen = []
    for ticks in (2, 10, 30, 60):
        clock.t = 0.0
        part = dl.solve_downlink(u, H, G, SIGMA2, gamma, 1.0, cfg, deadline=ticks * 1e-3, options=ticking)
        check_feasible(part, u, gamma, "normalised")
        assert part.status == "time-limit", ticks
        assert full.objective * (1 - 1e-9) <= part.objective
        seen.append(part.objective)
    assert seen[-1] < seen[0]          # a later deadline gets further


def test_per_slot_ridge_is_the_dual_point_at_uniform_multipliers():
    # the real-time cheap start: x*(mu) at mu = c (lam = 0) from Nt 3 x 3 solves equals the full
    # (3 Nt) evaluation of the SNR-free dual at that point
    u, H, G = instance(10, 12, 11)
    cfg = DownlinkConfig(power_form="per-slot")
    d = problem.prepare(u, H, G, SIGMA2, 10.0, 1.0, cfg)
    sd = slot.SlotData(d)
    for c in (0.1 * d.nu / sd.P, d.nu / sd.P, 10 * d.nu / sd.P):
        ev = sd.complete(sd.domain(np.concatenate([np.full(sd.P, c), np.zeros(3)])), hess=False)
        assert np.allclose(sd.ridge(c), ev["X"], rtol=1e-9, atol=1e-12 * np.abs(ev["X"]).max())


def test_per_slot_deadline_point_is_near_the_optimum():
    # a deadline that leaves no interior-point iteration still sends a good precoder (the ridge
    # points), not the generic initial point (~1e3 x the optimum's objective at N = 10)

    u, H, G = instance(10, 16, 3)
    cfg = DownlinkConfig(power_form="per-slot")
    gamma = 10 ** ((cap_db(u, G, cfg) - 30.0) / 10)
    full = dl.solve_downlink(u, H, G, SIGMA2, gamma, 1.0, cfg)
    part = dl.solve_downlink(u, H, G, SIGMA2, gamma, 1.0, cfg, deadline=time.perf_counter() - 1.0)
    check_feasible(part, u, gamma, "per-slot", tol=1e-9)
    assert part.status == "time-limit"
    assert full.objective * (1 - 1e-9) <= part.objective <= 3 * full.objective   # measured 1.6 x


def test_per_slot_loops_stop_before_an_iteration_that_would_miss_the_deadline(monkeypatch):
    # the loops predict the next iteration's cost: with one iteration estimated at 5 ms and 3 ms
    # left, none starts (the old check, 'deadline passed', started one and overran by ~5 ms)
    u, H, G = instance(10, 12, 11)
    d = problem.prepare(u, H, G, SIGMA2, 10.0, 1.0, DownlinkConfig(power_form="per-slot"))
    sd = slot.SlotData(d)
    monkeypatch.setitem(slot.ITER_S, sd.P, 5e-3)
    now = time_now = time.perf_counter()
    assert slot_p22.free_ipm(sd, deadline=now + 3e-3) is None
    assert slot_p21.slot_ipm(sd, deadline=time.perf_counter() + 3e-3) is None
    res = slot_p22.free_ipm(sd, deadline=time_now + 100.0)
    assert res is not None and res[2].gap <= slot.ACCEPT


@pytest.mark.parametrize("form", ["per-slot", "normalised", "printed"])
def test_no_uplink_at_all_sends_the_sensing_beam_alone(form):
    """u~ = 0 (no uplink slot arrived and no previous period's: a real-time period 0): W_T = 0, a = 0 (no
    control), the least-power beam that meets the sensing SNR, at once (was: NaN problem data, and the cvxpy
    route took ~16 s at N=50 to raise, stalling a real-time BS for the rest of its run)."""
    u, H, G = instance(8, 12, 5)
    u = np.zeros_like(u)
    cfg = DownlinkConfig(solver="fast", power_form=form)
    gamma = 0.5 * dl.snr_cap(u, G, SIGMA2, 1.0, cfg)[0]
    t = time.perf_counter()
    sol = dl.solve_downlink(u, H, G, SIGMA2, gamma, 1.0, cfg, deadline=time.perf_counter() + 0.015)
    assert time.perf_counter() - t < 0.5
    assert sol.method == dl.Method.NO_CONTROL and sol.a == 0.0 and not np.any(sol.W_T)
    check_feasible(sol, u, gamma, form)
    assert np.all(sol.snr <= gamma * (1 + 1e-6))            # on the target: no more power than it needs
    assert np.allclose(np.abs(sol.v), np.abs(sol.v[0]))      # equal power on every antenna
    assert np.all(np.isfinite(sol.zeta(u, np.ones(3))))


def test_slot_completion_takes_no_newton_step_past_the_deadline():
    # an interrupted relaxation's completion ran its 25 Newton steps (3 ms) twice past the solver's
    # budget (11 ms against 5 on closed-loop periods): with a deadline none starts after it
    u, H, G = instance(6, 10, 0)
    d = problem.prepare(u, H, G, SIGMA2, 1.0, 1.0, DownlinkConfig(power_form="per-slot"))
    sd = slot.SlotData(d)
    rl = slot_relax.SlotRelax(sd, [0, 1, 2], 1)
    mu = np.full(rl.n, d.nu / rl.n)
    XS = rl.evaluate(mu)["XS"]
    X0 = rl.slots(XS, np.zeros(2 * rl.Vn.shape[1], complex))
    a = 0.5 * float(np.max(np.abs(X0[:, 1:]) ** 2))        # the free rows violated at th = 0: Newton work

    def counting():
        calls = []
        return calls, (lambda: calls.append(1) or 0.0)

    calls, clk = counting()
    X1, _, s1 = rl.complete(XS, a, deadline=1.0, clock=clk)      # the clock never reaches it
    assert len(calls) >= 2 and s1 < float(np.max(np.abs(X0[:, 1:]) ** 2))
    assert np.array_equal(X1, rl.complete(XS, a)[0])            # the deadline changes nothing before it
    calls, clk = counting()
    X2, _, _ = rl.complete(XS, a, deadline=-1.0, clock=clk)
    assert len(calls) == 1 and np.array_equal(X2, X0)


def test_per_slot_ridge_points_only_for_an_uncertified_period(monkeypatch):
    # the deadline's fallback points cost ~2 ms of every real-time period when computed up front; a
    # certified period does not need them
    u, H, G = instance(10, 16, 3)
    cfg = DownlinkConfig(power_form="per-slot")
    gamma = 10 ** ((cap_db(u, G, cfg) - 30.0) / 10)
    calls = []
    ridge = slot.SlotData.ridge
    monkeypatch.setattr(slot.SlotData, "ridge", lambda self, c: calls.append(c) or ridge(self, c))
    sol = dl.solve_downlink(u, H, G, SIGMA2, gamma, 1.0, cfg, deadline=time.perf_counter() + 100.0)
    assert sol.status == "optimal" and sol.gap <= 1e-6 and calls == []
    part = dl.solve_downlink(u, H, G, SIGMA2, gamma, 1.0, cfg, deadline=time.perf_counter() - 1.0)
    assert part.status == "time-limit" and len(calls) >= 1
    check_feasible(part, u, gamma, "per-slot", tol=1e-9)


def test_per_slot_loops_leave_room_for_the_wrapup_of_an_uncertified_period(monkeypatch):
    # what follows the loops of a time-limited period (ridge points, best candidate, mapping back) is
    # measured, and the next solve's loops get the deadline minus it: DL_TX went out past its deadline
    # in 391 of 3000 real-time periods when the loops used the whole budget
    from isac_ota.math.downlink import solve as solve_mod

    u, H, G = instance(10, 16, 3)
    cfg = DownlinkConfig(power_form="per-slot")
    gamma = 10 ** ((cap_db(u, G, cfg) - 30.0) / 10)
    key = ("wrapup", 16)
    monkeypatch.delitem(slot.ITER_S, key, raising=False)
    part = dl.solve_downlink(u, H, G, SIGMA2, gamma, 1.0, cfg, deadline=time.perf_counter() - 1.0)
    assert part.status == "time-limit" and slot.ITER_S.get(key, 0.0) > 0.0
    seen = []
    relaxed = solve_mod.slot_relax.free_relaxed
    monkeypatch.setattr(solve_mod.slot_relax, "free_relaxed",
                        lambda sd, deadline=None, clock=None: seen.append(deadline) or relaxed(sd, deadline=deadline,
                                                                                               clock=clock))
    monkeypatch.setitem(slot.ITER_S, key, 0.5)
    t_dl = time.perf_counter() + 100.0
    dl.solve_downlink(u, H, G, SIGMA2, gamma, 1.0, cfg, deadline=t_dl)
    assert seen and seen[0] == pytest.approx(t_dl - slot._SAFETY * 0.5, abs=1e-9)


def test_per_slot_full_dual_not_begun_on_a_zero_estimate(monkeypatch):
    # the full 3 Nt dual never ran in this process: its first iteration is predicted from the relaxation's
    # (x 27), not as free (a first evaluation of ~10 ms overran a 6 ms budget)
    u, H, G = instance(10, 12, 11)
    d = problem.prepare(u, H, G, SIGMA2, 10.0, 1.0, DownlinkConfig(power_form="per-slot"))
    sd = slot.SlotData(d)
    monkeypatch.delitem(slot.ITER_S, sd.P, raising=False)
    monkeypatch.setitem(slot.ITER_S, ("relax", d.Nt), 1e-3)          # -> 27 ms for the full dual
    assert slot_p22.free_ipm(sd, deadline=time.perf_counter() + 5e-3) is None
    monkeypatch.setitem(slot.ITER_S, ("relax", d.Nt), 0.0)
    assert slot_p22.free_ipm(sd, deadline=time.perf_counter() + 5e-3) is not None or sd.P in slot.ITER_S
