"""Constants every layer shares, defined once; imports nothing but ``os`` (so it can run before numpy loads).

- ``UL_SLOTS`` / ``DL_SLOTS``: the paper's frame structure, 6 uplink slots (the 6 state entries) and 3
  downlink slots (the 3 control entries) per period.
- ``NO_ESTIMATE``: the sentinel SENSING carries in alpha_ul / alpha_dl / snr_db when there is no estimate.
- ``BLAS_THREAD_VARS`` / ``pin_blas_threads``: one BLAS thread per process, set before numpy loads, so
  results do not depend on the thread count (the SCA amplifies last-bit differences) and N processes on
  few cores do not contend (on 2 cores threaded BLAS was ~10x slower for these sizes).
"""
from __future__ import annotations

import os
from collections.abc import MutableMapping

UL_SLOTS = 6  # uplink slots per period (the 6 state entries)
DL_SLOTS = 3  # downlink slots per period (the 3 control entries)
NO_ESTIMATE = -1.0  # alpha_ul / alpha_dl / snr_db in SENSING when there is no estimate

BLAS_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS",
                    "VECLIB_MAXIMUM_THREADS")


def pin_blas_threads(env: MutableMapping[str, str] | None = None, n: str = "1", *, force: bool = False) -> None:
    """Set the BLAS thread variables in ``env`` (default ``os.environ``) to ``n``; without ``force`` a value
    already set (a user's choice) is kept.  Effective only before numpy is imported in that process."""
    target = os.environ if env is None else env
    for var in BLAS_THREAD_VARS:
        if force:
            target[var] = n
        else:
            target.setdefault(var, n)
