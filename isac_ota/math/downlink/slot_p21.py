"""Per-slot P2-1 through its own Lagrange dual (3 Nt power multipliers, 3 SNR multipliers):
``slot_ipm``, ``ipm.p21_ipm`` (the loop of ``p21_dual.nc_ipm`` too) on ``SlotData``'s dual.  Derivation:
docs/model.md "The downlink solver: derivations", "Per-slot reduction"."""
from __future__ import annotations

import time

import numpy as np

from isac_ota.math.downlink.ipm import p21_ipm
from isac_ota.math.downlink.result import IPMInfo
from isac_ota.math.downlink.slot import ACCEPT, _BLOW, _M0, _MAX_ITER, _TOL, SlotBudget, SlotData


def slot_ipm(sd: SlotData, z0=None, tau0=None, deadline=None, tol=_TOL, max_iter=_MAX_ITER, clock=time.perf_counter):
    """Maximise the per-slot P2-1 dual by ``ipm.p21_ipm`` (the deadline through ``SlotBudget``; without
    a certificate the last iterate steered onto the SNR is a candidate too).  Returns (X, v, a, info)
    or None."""
    res = p21_ipm(sd, sd.d, z0, tau0, tol, max_iter, SlotBudget(deadline, sd.P, clock), _M0, _BLOW, 1e-3,
                  accept=ACCEPT)
    if res is None:
        return None
    (Xb, vb, ab, fb, zb, taub), phib, it, _, interrupted = res
    gap = (fb - phib) / abs(fb) if np.isfinite(phib) else np.inf
    return Xb, vb, ab, IPMInfo(z=zb, tau=taub, gap=gap, iters=it, f=fb, interrupted=interrupted)
