"""Test-wide settings. One BLAS thread, as the CLI and every process use (deploy/cli.py), so that
in-process simulations are bit-comparable with the distributed runs."""
from isac_ota.constants import pin_blas_threads

pin_blas_threads()

import pytest  # noqa: E402


@pytest.fixture
def cleanup():
    """A list to put what a test opened (servers, vehicles, links); closed last-first after the test."""
    items: list = []
    yield items
    for x in reversed(items):
        x.close()
