"""Named random streams: every draw of a run derives from (seed, stream, period).

The simulator and the distributed processes draw from the same streams, so a lockstep run and
``isac-ota simulate`` see the same channels and noise whatever process makes the draw.
"""
from __future__ import annotations

import numpy as np

STREAMS = {
    "init": 1,          # initial positions
    "channel_ul": 2,    # uplink NLoS gains and angles
    "channel_dl": 3,    # downlink NLoS gains and angles
    "noise_ul": 4,      # BS receiver noise in the uplink slots
    "radar": 5,         # radar waveform s[t]
    "noise_dl": 6,      # UAV receiver noise in the downlink slots
    "noise_echo": 7,    # BS receiver noise on the downlink echo
    "obs": 8,           # UAV state observation noise
    "csi": 9,           # channel-estimation error
    "reference": 10,    # reference paths
    "loss": 11,         # frame loss draws (emulation)
    "latency": 12,      # latency jitter (emulation)
}


def stream(seed: int, name: str, period: int = 0, sub: int = 0) -> np.random.Generator:
    """Generator for stream ``name`` of period ``period`` (``sub`` separates e.g. links)."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), STREAMS[name], int(period), int(sub)]))


def crandn(rng: np.random.Generator, shape, var: float = 1.0) -> np.ndarray:
    """Circular complex Gaussian CN(0, var) samples."""
    s = np.sqrt(var / 2.0)
    return s * (rng.standard_normal(shape) + 1j * rng.standard_normal(shape))
