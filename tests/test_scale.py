"""Paper-scale checks (N = 50, Nt = Nr = 60). Slow: run with `python -m pytest -m slow`."""
import json
import subprocess
import sys

import numpy as np
import pytest

from isac_ota.config import Scenario
from isac_ota.sim import simulate

pytestmark = pytest.mark.slow


def _paper(**ov):
    base = {"swarm.periods": 300}
    base.update(ov)
    return Scenario().with_overrides(base)


def test_paper_scale_isac_ota_with_sca_tracks_lqr_and_senses():
    lqr = simulate(_paper(**{"controller.kind": "lqr"}), progress=False).summary()
    isac = simulate(_paper(**{"downlink.mode": "sca", "downlink.solver": "fast"}), progress=False).summary()
    assert abs(isac["mean_abs_state_error"] - lqr["mean_abs_state_error"]) <= 0.01 * lqr["mean_abs_state_error"]
    assert isac["sensing_error_ul_rad"] < 0.05 and isac["sensing_error_dl_rad"] < 0.05
    assert isac["min_sensing_snr_db"] >= 20.0 - 1e-6


def test_paper_scale_distributed_lockstep_equals_simulate(tmp_path):
    states = tmp_path / "x.npy"
    cmd = [sys.executable, "-m", "deploy.cli", "run", "--json", "--no-record", "--vehicle", "integrator",
           "--periods", "100", "--downlink", "sca", "--states-out", str(states)]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert p.returncode == 0, p.stderr[-3000:]
    summary = json.loads(p.stdout.strip().splitlines()[-1])
    ref = simulate(_paper(**{"swarm.periods": 100}), progress=False)
    assert float(np.max(np.abs(np.load(states) - ref.states))) == 0.0
    assert summary["uavs"] == 50 and summary["lost_slots"] == 0
