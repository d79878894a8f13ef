"""Downlink OTA control dispatch with a sensing-SNR floor: problems P2, P2-1, P2-2 and Algorithm 2.

The BS sends zeta[t] = W_T u~[t] + v s[t] (t = 1..3) and UAV n recovers u^(n) = a z^(n); P2-1 minimises
the dispatch error under a sensing-SNR floor per slot and a per-antenna power limit (``cfg.power_form``:
'per-slot' (default), 'normalised', 'printed').  The model, the scaling, the feasibility cap and every
derivation the code relies on are in docs/model.md, "The downlink solver: derivations" (the headings
the modules' docstrings cite).

One method per module (cvxpy's solver interface is the model):

| module | what |
|---|---|
| ``result`` | ``DownlinkSolution``, ``Status``, ``Method`` (enums), ``SolveInfo``, ``WarmStart``, ``IPMInfo``, ``DownlinkInfeasible`` |
| ``options`` | ``SolverOptions`` (frozen: the P2-1 dual, Anderson, slot relaxations, the clock) |
| ``problem`` | the scaled problem (``_Data``, ``prepare``: the public entry tests use; ``ChannelPrep``: its channels-only part, built ahead by a real-time BS), rank-one G, the cap (``snr_cap``), objective / power / SNR rows, ``Run`` (one solve's state) |
| ``linalg`` | LAPACK handles, Hermitian PD inverse, 3 x 3 closed forms, the interior-point step |
| ``ipm`` | the Mehrotra loops: on the simplex (``simplex_ipm``: ``free_ipm``, ``relax_ipm``), of the P2-1 duals (``p21_ipm``: ``nc_ipm``, ``slot_ipm``), of the P2-2 duals (``p22_ipm_loop``: ``_dual_ipm``, ``p22_ipm``) |
| ``starts`` | feasible starts: generic initial point, steered SNR-free optimum, last period's point |
| ``reference_cvxpy`` | P2-2 for cvxpy / CLARABEL, in W (row forms) and in X = W us^T (per-slot) |
| ``p22_dual`` | row forms: P2-2's dual and its IPM, the SNR-free problem, the Anderson SCA |
| ``p21_dual`` | row forms: P2-1's own dual (``NCDual``), ``nc_ipm``, ``p21_attempt`` (certified optimum or the SCA fallback) |
| ``slot`` | per-slot: the reduction to X (``SlotData``), the real-time iteration budget |
| ``slot_p21`` | per-slot: P2-1's dual IPM (``slot_ipm``) |
| ``slot_p22`` | per-slot: SNR-free dual (``free_ipm``), P2-2's dual (``p22_ipm``), the SCA (``fast_sca``) |
| ``slot_relax`` | per-slot: slot relaxations of the SNR-free problem (``free_relaxed``) |
| ``solve`` | ``solve_downlink``: the order of the methods, the deadline's best point, scaled -> physical |

Real time (``solve_downlink(..., deadline=...)``, fast solver): every interior-point loop checks the
clock; at the deadline the best FEASIBLE point seen is returned with ``status = 'time-limit'``.
Offline and lockstep solves never pass a deadline.
"""
from isac_ota.math.downlink.options import SolverOptions
from isac_ota.math.downlink.problem import ChannelPrep, p21_objective, snr_cap
from isac_ota.math.downlink.result import (DownlinkInfeasible, DownlinkSolution, IPMInfo, Method, SolveInfo, Status,
                                           WarmStart)
from isac_ota.math.downlink.solve import solve_downlink

__all__ = ["ChannelPrep", "DownlinkSolution", "DownlinkInfeasible", "Status", "Method", "solve_downlink", "snr_cap",
           "p21_objective", "SolverOptions", "SolveInfo", "WarmStart", "IPMInfo"]
