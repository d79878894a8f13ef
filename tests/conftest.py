"""Test-wide settings. One BLAS thread, as the CLI and every process use (deploy/cli.py), so that
in-process simulations are bit-comparable with the distributed runs."""
from isac_ota.constants import pin_blas_threads

pin_blas_threads()
