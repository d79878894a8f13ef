"""Baseline controllers: LQR, MPC on OSQP, and the Tx-power OTA controller (a reconstruction).

All three act on the swarm's state ERROR e = x - x_ref, an (N, 6) array [p_xyz, v_xyz] per UAV,
and return the feedback accelerations u, an (N, 3) array; the caller adds the reference
feed-forward.  Plain numpy in, numpy out; no I/O.

* ``lqr_control``: u = -Kbar e^(n) for every UAV (one ideal, orthogonal channel per UAV).
* ``MPC``: finite-horizon QP with DARE terminal cost and |u| <= accel_max, solved by OSQP.
* ``TxPowerOTA``: the "UAV Tx-power allocated OTA controller" of the paper's ref. [9641840]
  (Park, Di Marco, Fischione, IEEE Commun. Lett. 26(2), 2022).  Its equations are not available
  to the project, so this is a RECONSTRUCTION (docs/model.md, "Baselines"), not the authors' code;
  see the class docstring for the model and the choices made.
"""
from __future__ import annotations

import numpy as np
import osqp
import scipy.linalg
import scipy.optimize
import scipy.sparse as sp

from isac_ota.constants import UL_SLOTS
from isac_ota.math.dynamics import double_integrator, uav_lqr
from isac_ota.math.rng import crandn, stream


# ---------------------------------------------------------------------------------------- LQR

def lqr_control(e: np.ndarray, Kbar: np.ndarray) -> np.ndarray:
    """u^(n) = -Kbar e^(n) for all UAVs: e (N, 6), Kbar (3, 6) -> (N, 3).

    The LQR of the whole swarm with Q = I kron Qbar, R = I kron Rbar is K = I kron Kbar
    (NOTES 5), i.e. this is the paper's LQR benchmark with one ideal channel per UAV."""
    return -np.asarray(e, float) @ np.asarray(Kbar, float).T


# ---------------------------------------------------------------------------------------- MPC

# OSQP status values accepted as a usable solution (max-iter keeps the best iterate)
_OSQP_OK = tuple(int(v) for k, v in ((s.name, s.value) for s in osqp.SolverStatus)
                 if k in ("OSQP_SOLVED", "OSQP_SOLVED_INACCURATE", "OSQP_MAX_ITER_REACHED"))


def _axis_chain(dt: float):
    """(A2, B2) of one axis of one UAV: state [p, v], input the acceleration."""
    return np.array([[1.0, dt], [0.0, 1.0]]), np.array([[0.5 * dt * dt], [dt]])


class MPC:
    """Finite-horizon MPC of the swarm double integrator, solved with OSQP.

    At each call, for the current error e_0 = e it solves

        min  sum_{t<H} (e_t' Q e_t + u_t' R u_t) + e_H' P e_H
        s.t. e_{t+1} = A e_t + B u_t,  |u_{t,i}| <= accel_max,

    and applies u_0.  P is the DARE solution (``terminal='dare'``: then, with no active
    bound, u_0 is exactly the LQR input for any horizon), Q (``terminal='q'``), or 0
    (``terminal='none'``).

    Structure used: Q = I kron Qbar, R = I kron Rbar with Qbar, Rbar diagonal, and the box
    bounds are per axis, so the problem splits into 3N independent two-state chains
    (p, v) of one axis of one UAV.  Chains with the same (q_p, q_v, r) share one QP pattern;
    each such group is ONE OSQP problem over the batch of its chains (block diagonal, built
    once per swarm size; Table I: one group of 3N chains).

    ``form='condensed'`` (default): the states are eliminated, e = Phi e_0 + Gamma U, leaving
    per chain H inputs, a dense H x H Hessian (condition ~5 for Table I) and only the box;
    e_0 enters the linear term, updated by ``prob.update(q=...)``.  ``form='sparse'``: the
    textbook sparse form with the dynamics as equality constraints, e_0 in their bounds,
    updated by ``prob.update(l=..., u=...)``.  Both are warm-started from the previous solution
    shifted by one period (tail: the LQR input); both give the same solution.  Condensed is
    ~5x faster at H = 60 (ADMM needs fewer iterations without the equality rows).
    Tolerances eps_abs = eps_rel = 1e-9 make the unconstrained solution agree with LQR to
    ~1e-11 (condensed; sparse ~1e-7 without polish, hence polish on by default there).
    ``polish`` is off by default for the condensed form: with no active bound OSQP 1.1.3 prints
    a "Polishing not needed" line on stdout, which would corrupt JSON output.

    Diagnostics after each call: ``last_active_first`` (inputs u_0 at a bound),
    ``last_active_horizon`` (predicted inputs at a bound, whole horizon), ``last_iterations``,
    ``last_status``; cumulative totals in ``stats``.
    """

    def __init__(self, dt: float, q_diag, r_diag, horizon: int, accel_max: float,
                 terminal: str = "dare", eps: float = 1e-9, polish: bool | None = None,
                 max_iter: int = 20000, warm_start: bool = True, form: str = "condensed"):
        if int(horizon) < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        if not accel_max > 0:
            raise ValueError(f"accel_max must be > 0, got {accel_max}")
        if terminal not in ("dare", "q", "none"):
            raise ValueError(f"terminal must be one of dare, q, none; got {terminal!r}")
        if form not in ("condensed", "sparse"):
            raise ValueError(f"form must be 'condensed' or 'sparse', got {form!r}")
        q = np.asarray(q_diag, float)
        r = np.asarray(r_diag, float)
        if q.shape != (6,) or r.shape != (3,):
            raise ValueError("q_diag needs 6 entries and r_diag 3")
        self.dt, self.H, self.umax, self.terminal = float(dt), int(horizon), float(accel_max), terminal
        self.form = form
        self.q, self.r = q, r
        if polish is None:
            polish = form == "sparse"
        self.settings = dict(eps_abs=eps, eps_rel=eps, polishing=bool(polish), max_iter=max_iter,
                             verbose=False, warm_starting=warm_start, polish_refine_iter=5)
        self.warm = warm_start
        self.Kbar, self.Pbar = uav_lqr(dt, q, r)
        groups: dict[tuple, list[int]] = {}
        for ax in range(3):
            groups.setdefault((q[ax], q[3 + ax], r[ax]), []).append(ax)
        self.groups = [(w, axes) for w, axes in groups.items()]
        self._n: int | None = None
        self._probs: list = []
        self.stats = {"calls": 0, "active_first": 0, "active_horizon": 0, "iterations": 0}

    # -- one chain ------------------------------------------------------------------------
    def _chain(self, qp: float, qv: float, r: float) -> dict:
        """Matrices of one axis chain: A2, B2, Q2, R1, terminal P2 and the LQR gain k2."""
        A2, B2 = _axis_chain(self.dt)
        Q2, R1 = np.diag([qp, qv]), np.array([[r]])
        Pd = scipy.linalg.solve_discrete_are(A2, B2, Q2 + 1e-12 * np.eye(2), R1)
        Pd = 0.5 * (Pd + Pd.T)
        k2 = np.linalg.solve(R1 + B2.T @ Pd @ B2, B2.T @ Pd @ A2)
        P2 = {"dare": Pd, "q": Q2, "none": np.zeros((2, 2))}[self.terminal]
        return dict(A2=A2, B2=B2, Q2=Q2, R1=R1, P2=P2, k2=k2)

    def _sparse_qp(self, ch: dict):
        """z = [x_0..x_H, u_0..u_{H-1}]; equality rows carry the dynamics and x_0 = e_0."""
        H = self.H
        A2, B2 = ch["A2"], ch["B2"]
        nx, nu = 2 * (H + 1), H
        Pc = sp.block_diag([sp.kron(sp.eye(H), ch["Q2"]), ch["P2"], sp.kron(sp.eye(H), ch["R1"])],
                           format="csc") * 2.0
        Ax = sp.kron(sp.eye(H + 1), -sp.eye(2)) + sp.kron(sp.eye(H + 1, k=-1), A2)
        Bu = sp.kron(sp.vstack([sp.csc_matrix((1, H)), sp.eye(H)]), B2)
        Ac = sp.vstack([sp.hstack([Ax, Bu]), sp.hstack([sp.csc_matrix((nu, nx)), sp.eye(nu)])],
                       format="csc")
        l = np.concatenate([np.zeros(nx), -self.umax * np.ones(nu)])
        u = np.concatenate([np.zeros(nx), self.umax * np.ones(nu)])
        return Pc, Ac, l, u

    def _condensed_qp(self, ch: dict):
        """U = [u_0..u_{H-1}]; X = [x_1..x_H] = Phi x_0 + Gamma U.  Returns (Hc, F, Phi, Gamma):
        cost 1/2 U' Hc U + (F x_0)' U."""
        H = self.H
        A2, B2 = ch["A2"], ch["B2"]
        powers = [np.eye(2)]
        for _ in range(H):
            powers.append(A2 @ powers[-1])
        Phi = np.vstack(powers[1:])
        Gam = np.zeros((2 * H, H))
        for t in range(H):
            for s in range(t + 1):
                Gam[2 * t:2 * t + 2, s] = (powers[t - s] @ B2)[:, 0]
        QH = scipy.linalg.block_diag(*([ch["Q2"]] * (H - 1) + [ch["P2"]]))
        Hc = 2.0 * (ch["R1"][0, 0] * np.eye(H) + Gam.T @ QH @ Gam)
        Hc = 0.5 * (Hc + Hc.T)
        F = 2.0 * Gam.T @ QH @ Phi
        return Hc, F, Phi, Gam

    def _build(self, n: int):
        self._n = n
        self._probs = []
        H = self.H
        for (qp, qv, r), axes in self.groups:
            ch = self._chain(qp, qv, r)
            C = n * len(axes)
            g = dict(axes=axes, C=C, z=None, y=None, **ch)
            prob = osqp.OSQP()
            if self.form == "sparse":
                Pc, Ac, lc, uc = self._sparse_qp(ch)
                g.update(nz=Pc.shape[0], l=np.tile(lc, (C, 1)), u=np.tile(uc, (C, 1)))
                prob.setup(sp.kron(sp.eye(C), Pc, format="csc"), np.zeros(C * Pc.shape[0]),
                           sp.kron(sp.eye(C), Ac, format="csc"), g["l"].ravel(), g["u"].ravel(),
                           **self.settings)
            else:
                Hc, F, Phi, Gam = self._condensed_qp(ch)
                g.update(nz=H, F=F, Phi=Phi, Gam=Gam)
                P = sp.kron(sp.eye(C), sp.csc_matrix(np.triu(Hc)), format="csc")
                prob.setup(P, np.zeros(C * H), sp.eye(C * H, format="csc"),
                           -self.umax * np.ones(C * H), self.umax * np.ones(C * H), **self.settings)
            g["prob"] = prob
            self._probs.append(g)

    def reset(self):
        """Forget the warm start (e.g. at the start of a new run)."""
        for g in self._probs:
            g["z"] = g["y"] = None

    def control(self, e: np.ndarray) -> np.ndarray:
        """u_0 of the MPC for the error e (N, 6) -> (N, 3)."""
        e = np.asarray(e, float)
        if e.ndim != 2 or e.shape[1] != 6:
            raise ValueError(f"e must have shape (N, 6), got {e.shape}")
        n = e.shape[0]
        if n != self._n:
            self._build(n)
        out = np.empty((n, 3))
        act_first = act_hor = iters = 0
        status = []
        tol = 1e-7 * max(self.umax, 1.0)
        for g in self._probs:
            axes, C = g["axes"], g["C"]
            # chain c = (uav i, axis j), c = i * len(axes) + j
            x0 = np.stack([e[:, axes], e[:, [3 + a for a in axes]]], axis=-1).reshape(C, 2)
            prob = g["prob"]
            if self.form == "sparse":
                g["l"][:, :2] = -x0
                g["u"][:, :2] = -x0
                prob.update(l=g["l"].ravel(), u=g["u"].ravel())
            else:
                prob.update(q=(x0 @ g["F"].T).ravel())
            if self.warm and g["z"] is not None:
                xw, yw = self._shift(g, x0)
                prob.warm_start(x=xw, y=yw)
            res = prob.solve(raise_error=False)
            status.append(res.info.status)
            if res.x is None or not np.all(np.isfinite(res.x)) or res.info.status_val not in _OSQP_OK:
                raise RuntimeError(f"MPC: OSQP did not solve the QP ({res.info.status})")
            g["z"], g["y"], g["x0"] = res.x.copy(), res.y.copy(), x0
            uu = self._inputs(g, res.x)
            out[:, axes] = uu[:, 0].reshape(n, len(axes))
            act_first += int(np.sum(np.abs(uu[:, 0]) >= self.umax - tol))
            act_hor += int(np.sum(np.abs(uu) >= self.umax - tol))
            iters += int(res.info.iter)
        self.last_active_first, self.last_active_horizon = act_first, act_hor
        self.last_iterations, self.last_status = iters, status
        s = self.stats
        s["calls"] += 1
        s["active_first"] += act_first
        s["active_horizon"] += act_hor
        s["iterations"] += iters
        # OSQP may leave u within eps outside the box; the actuator saturates anyway
        return np.clip(out, -self.umax, self.umax)

    def _inputs(self, g, x) -> np.ndarray:
        """(C, H) predicted inputs from an OSQP primal vector."""
        z = x.reshape(g["C"], g["nz"])
        return z[:, 2 * (self.H + 1):] if self.form == "sparse" else z

    def _shift(self, g, x0: np.ndarray):
        """Primal and dual warm start: the previous solution shifted by one period."""
        H, C = self.H, g["C"]
        us = self._inputs(g, g["z"])
        if self.form == "sparse":
            xs = g["z"].reshape(C, g["nz"])[:, :2 * (H + 1)].reshape(C, H + 1, 2)
            x_prev0 = xs[:, 0]
        else:
            x_prev0 = g["x0"]
            xs = np.concatenate([x_prev0[:, None, :],
                                 (x_prev0 @ g["Phi"].T + us @ g["Gam"].T).reshape(C, H, 2)], axis=1)
        xH = xs[:, -1, :]
        uH = np.clip(-(xH @ g["k2"].T)[:, 0], -self.umax, self.umax)
        un = np.concatenate([us[:, 1:], uH[:, None]], axis=1)
        if self.form == "sparse":
            xn = np.concatenate([x0[:, None, :], xs[:, 2:],
                                 (xH @ g["A2"].T + uH[:, None] * g["B2"][:, 0])[:, None, :]], axis=1)
            z = np.concatenate([xn.reshape(C, -1), un], axis=1).ravel()
            y = g["y"]   # equality duals (costates) change little from period to period
        else:
            z = un.ravel()
            yp = g["y"].reshape(C, H)
            y = np.concatenate([yp[:, 1:], np.zeros((C, 1))], axis=1).ravel()
        return z, y


def mpc_from_scenario(scenario) -> MPC:
    sw, c = scenario.swarm, scenario.controller
    return MPC(sw.dt, sw.q_diag, sw.r_diag, c.mpc_horizon, c.mpc_accel_max)


# ---------------------------------------------------------------------------------- Tx-power OTA

class TxPowerOTA:
    """The Tx-power OTA controller of the paper's ref. [9641840] -- a RECONSTRUCTION.

    The paper compares against "a terminal Tx-power-allocation based OTA controller" whose
    equations are not available to the project (docs/model.md, "Baselines: Tx-power OTA").
    What the paper does say: each UAV has 6^2 = 36 precoding variables (P_n in C^{6x6}, 1800
    for N = 50), the BS (coordinator) does no channel compensation, and the scheme is stable
    but converges slowly because 1800 variables cannot shape the 150 x 300 control operator.
    This class is the project's concrete, self-consistent model of that; it is NOT the authors'
    code and its numbers must be reported as a reconstruction.

    Uplink (6 slots, UAV-side precoding).  UAV n observes its error e_n and sends, over the 6
    slots, the samples gamma * P_n e_n with the precoder restricted to

        P_n = p_n [-Kbar; 0_{3x6}],   0 < p_n <= 1,

    i.e. slots 1..3 carry its intended (LQR) accelerations v_n = -Kbar e_n scaled by the
    amplitude p_n (its Tx power relative to the gamma_ul level is p_n^2), slots 4..6 are silent.
    The restriction is this reconstruction's choice: the other entries of P_n (repetition in
    slots 4..6 for noise averaging, per-UAV phase rotations that change Re{h_n^H h_m e^{j phi}})
    are left unused; a UAV-side P_n acts on that UAV's own states only, so no choice of it can
    cancel the other UAVs' interference at a matched filter.
    The BS receives r[t] = sum_m h_m gamma [P_m e_m]_t + eps[t],  eps ~ CN(0, sigma^2 I_Nr).
    (The radar echo of the uplink is not modelled here: a fixed combiner cannot null it, and
    leaving it out only favours this baseline.)

    Combiner (fixed, not optimised): a matched filter per UAV,

        u^(n)_t = Re{h_n^H r[t]} / (gamma c_n ||h_n||^2),   t = 1, 2, 3,

    with c_n = p_n (``combiner='normalised'``, the team's reading: the BS knows the powers it
    assigned) or c_n = 1 (``combiner='fixed'``).  Hence, with T = D^{-1} Re{H^H H},
    D = diag ||h_n||^2 (T_nn = 1, T_nm = Re{h_n^H h_m}/||h_n||^2 the interference),

        u = -(M kron Kbar) e + w,    M = diag(c)^{-1} T diag(p),
        w_n,t = Re{h_n^H eps[t]} / (gamma c_n ||h_n||^2),  var = sigma^2 / (2 gamma^2 c_n^2 ||h_n||^2).

    LQR is M = I; OTA with this structure only reaches M = I when the channels are orthogonal.

    Power allocation (the optimised part), once per period from the current channel.  The
    criterion is the one-step LQ cost-to-go of the closed loop,
        J(p) = E[ (A e + B u)' (I kron Pbar) (A e + B u) + u' (I kron Rbar) u ],
    under a prior in which the UAVs' errors are independent with covariance Sigma (the BS does
    not know e: it only ever sees the superposition).  Using the Riccati identity
    (Rbar + Bbar' Pbar Bbar) Kbar = Bbar' Pbar Abar this reduces EXACTLY to
        J(p) = const + b ||M - I||_F^2 + kappa sum_n 1/(c_n^2 ||h_n||^2),
        b = tr(Kbar' (Rbar + Bbar' Pbar Bbar) Kbar Sigma),
        kappa = tr(Rbar + Bbar' Pbar Bbar) sigma^2 / (2 gamma^2),
    so the powers trade interference against noise, whatever Sigma is (Sigma only weights
    the two; default Sigma = I).  Why this criterion: it is the LQ cost the paper's own
    controller minimises (eq. (ineq)), restricted to what the UAV powers can change, and it
    needs no state (the BS never sees e).  The spectral radius of the frozen interference loop
    was rejected: with c = p the eigenvalues of M do not depend on p at all (see below), so it
    cannot rank power allocations, and it ignores the transient and the noise.
      - ``normalised`` (default): ||M - I||^2 = sum_{n != m} T_nm^2 p_m^2 / p_n^2.  With
        z = log p the cost is a sum of exponentials of affine functions (a geometric program,
        convex); solved by L-BFGS-B on z <= 0, warm-started from the previous period, then
        rescaled so that max p = 1 (interference is scale-free; noise only falls).  It lowers
        the power of UAVs that drown far UAVs (near ones) -- interference balancing.
      - ``fixed``: noise does not depend on p and the cost splits per column of M:
        p_m = 1 / ||T[:, m]||^2 = 1 / (1 + sum_{n != m} T_nm^2)  (in (0, 1], closed form).

    Behaviour: eig(M) = eig(Re{H^H H} diag(p / (c d))), the eigenvalues of a positive
    semidefinite matrix congruent-scaled by positive weights, so they are real and >= 0.  With
    a frozen channel every mode of the loop is Abar - lambda Bbar Kbar, which for Table I at
    dt = 0.02 is stable for 0 < lambda < ~69 (LQR: lambda = 1).  Nearly collinear channels
    (all UAVs lie within a quarter of the ULA's field of view) give eigenvalues near 0, whose
    modes decay very slowly (N=50, Nr=60: lambda_min ~0.018, pole radius 0.99975, time
    constant ~80 s).  Hence stable, far slower than LQR -- the paper's claim -- emerging from the
    model, not imposed.  (The channel is re-drawn every period, so this is an explanation, not
    a proof; the closed-loop tests check it.)

    Uplink gain gamma (``uplink.gamma_mode``, NOTES 7): ``paper`` uses gamma_ul (100) as the
    ISAC-OTA uplink does; ``power`` keeps every transmitted sample within the UAV's power,
    gamma = sqrt(P_UAV) / max|Kbar e_n| over the run's initial errors (``initial_error``): what a UAV
    of this scheme sends is its LQR acceleration p_n v_n (p_n <= 1), not its state, so the peak is
    taken over v = -Kbar e. Lower gamma raises the matched filter's noise by 1/gamma and shifts
    the power allocation towards noise (kappa ~ 1/gamma^2).

    Ideal downlink: ``control`` returns the accelerations the UAVs apply.
    """

    def __init__(self, scenario, combiner: str = "normalised", prior_cov=None, gamma=None,
                 initial_error=None):
        if combiner not in ("normalised", "fixed"):
            raise ValueError(f"combiner must be 'normalised' or 'fixed', got {combiner!r}")
        sw = scenario.swarm
        self.scenario = scenario
        self.combiner = combiner
        self.Kbar, self.Pbar = uav_lqr(sw.dt, sw.q_diag, sw.r_diag)
        Abar, Bbar = double_integrator(sw.dt)
        Rbar = np.diag(sw.r_diag)
        Sigma = np.eye(6) if prior_cov is None else np.asarray(prior_cov, float)
        Ru = Rbar + Bbar.T @ self.Pbar @ Bbar
        self.b = float(np.trace(self.Kbar.T @ Ru @ self.Kbar @ Sigma))
        self.gamma = float(self.uplink_gain(scenario, self.Kbar, initial_error) if gamma is None else gamma)
        self.sigma2 = float(scenario.sigma2)
        self.kappa = float(np.trace(Ru)) * self.sigma2 / (2.0 * self.gamma ** 2)
        self._z = None
        self.last_powers: np.ndarray | None = None
        self.last_cost: float | None = None

    @staticmethod
    def uplink_gain(scenario, Kbar: np.ndarray, initial_error=None) -> float:
        """gamma of this baseline's uplink under ``uplink.gamma_mode`` (see the class docstring)."""
        upl = scenario.uplink
        if upl.gamma_mode == "paper":
            return float(upl.gamma_ul)
        if initial_error is None:
            raise ValueError("TxPowerOTA: uplink.gamma_mode = 'power' needs the run's initial error "
                             "(initial_error, (N, 6)) to bound the transmitted accelerations")
        e0 = np.asarray(initial_error, float)
        if e0.ndim != 2 or e0.shape[1] != 6 or not np.all(np.isfinite(e0)):
            raise ValueError(f"TxPowerOTA: initial_error must be a finite (N, 6) array, got shape {e0.shape}")
        peak = float(np.max(np.abs(e0 @ np.asarray(Kbar, float).T))) if e0.size else 1.0
        return float(np.sqrt(upl.uav_tx_power) / max(peak, 1e-12))

    # -- the optimised part -------------------------------------------------------------------
    def interference(self, H: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(T, d): T = D^{-1} Re{H^H H} (unit diagonal), d = ||h_n||^2."""
        S = np.real(H.conj().T @ H)
        d = np.diag(S).copy()
        return S / d[:, None], d

    def powers(self, H: np.ndarray) -> np.ndarray:
        """Amplitudes p (N,) in (0, 1] minimising the one-step LQ cost for the channel H."""
        T, d = self.interference(H)
        n = T.shape[0]
        T2 = T * T
        np.fill_diagonal(T2, 0.0)
        if self.combiner == "fixed":
            p = 1.0 / (1.0 + T2.sum(axis=0))
            self.last_cost = self.b * float(np.sum((T * p[None, :] - np.eye(n)) ** 2))
            return p
        rho = self.kappa / (self.b * d)     # noise weight per UAV, relative to b

        def f(z):
            E = T2 * np.exp(2.0 * (z[None, :] - z[:, None]))
            q = rho * np.exp(-2.0 * z)
            grad = 2.0 * (E.sum(axis=0) - E.sum(axis=1)) - 2.0 * q
            return float(E.sum() + q.sum()), grad

        z0 = np.zeros(n) if self._z is None or self._z.shape != (n,) else self._z
        if n > 1:
            res = scipy.optimize.minimize(f, z0, jac=True, method="L-BFGS-B",
                                          bounds=[(-30.0, 0.0)] * n,
                                          options=dict(maxiter=500, ftol=1e-12, gtol=1e-9))
            z = res.x - res.x.max()
        else:
            z = np.zeros(1)
        self._z = z
        self.last_cost = self.b * f(z)[0]
        return np.exp(z)

    def operator(self, H: np.ndarray, p: np.ndarray | None = None) -> np.ndarray:
        """The N x N control operator M (u = -(M kron Kbar) e + noise) for channel H."""
        T, _ = self.interference(H)
        p = self.powers(H) if p is None else np.asarray(p, float)
        c = p if self.combiner == "normalised" else np.ones_like(p)
        return T * p[None, :] / c[:, None]

    # -- one period -----------------------------------------------------------------------------
    def control(self, e: np.ndarray, channels, k: int) -> np.ndarray:
        """Accelerations (N, 3) the UAVs receive in period k for the error e (N, 6).

        Simulates the 6 uplink slots with receiver noise from stream(seed, 'noise_ul', k)
        (the same draw as the ISAC-OTA uplink) and applies the matched filter."""
        e = np.asarray(e, float)
        H = np.asarray(channels.H_ul)
        nr, n = H.shape
        if e.shape != (n, 6):
            raise ValueError(f"e must have shape ({n}, 6), got {e.shape}")
        p = self.powers(H)
        self.last_powers = p
        # UAV-side precoding: slot samples gamma * P_n e_n, P_n = p_n [-Kbar; 0]
        tx = np.zeros((n, UL_SLOTS))
        tx[:, :3] = self.gamma * p[:, None] * (-e @ self.Kbar.T)
        noise = crandn(stream(self.scenario.seed, "noise_ul", k), (nr, UL_SLOTS), self.sigma2)
        r = H @ tx + noise                                   # (Nr, 6)
        d = np.real(np.einsum("mn,mn->n", H.conj(), H))      # ||h_n||^2
        c = p if self.combiner == "normalised" else np.ones(n)
        mf = np.real(H.conj().T @ r[:, :3])                  # (N, 3): Re{h_n^H r[t]}
        return mf / (self.gamma * (c * d)[:, None])
