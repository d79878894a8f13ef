"""Shared package: the math, the wire protocol and the configuration. Depends on no process package.

Importing it sets one BLAS thread (``isac_ota.constants.pin_blas_threads``; a value the user set is kept,
and it takes effect only if numpy has not loaded yet), so ``simulate`` called from Python gives the same
bits as the CLI, and the 60 x 60 algebra does not fight other processes: an in-memory run of the default
loop took 18.0 s CPU for 10 periods with threaded OpenBLAS on the loaded 2-core VM, 0.18 s on one thread.
"""
from isac_ota.constants import pin_blas_threads

pin_blas_threads()
