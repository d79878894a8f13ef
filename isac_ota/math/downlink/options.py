"""The solver's switches (``SolverOptions``, frozen; ``solve_downlink(..., options=)``) and the clock
its deadline checks read.  The numeric tolerances are constants of the module that uses them."""
from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class SolverOptions:
    # fast solver, taylor='corrected': solve P2-1 through its own Lagrange dual (``p21_dual.nc_ipm``,
    # certified global optimum when the gap closes); the SCA (Algorithm 2) is the fallback.  False: the SCA only.
    p21_dual: bool = True
    # fast SCA, row forms: Anderson-accelerated linearisation points (``p22_dual.fast_sca``)
    anderson: bool = True
    # per-slot: the SNR-free step through the slot relaxations first (``slot_relax.free_relaxed``)
    slot_relax: bool = True
    # per-slot, SNR-active periods: the SCA starts from ``SlotData.beam_start`` (the sensing beam on)
    slot_beam: bool = True
    # ... and P2-1's per-slot dual (``slot_p21.slot_ipm``) is skipped when that start exists
    slot_beam_only: bool = False
    # what every deadline check reads (``time.perf_counter`` values); a test passes a ticking stand-in
    clock: Callable[[], float] = time.perf_counter


DEFAULT = SolverOptions()
