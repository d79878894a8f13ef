"""Test-wide settings. One BLAS thread, as the CLI and every process use (deploy/cli.py), so that
in-process simulations are bit-comparable with the distributed runs."""
import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
