"""Lockstep is deterministic every time: the same seed run again and again (every role its own OS
process over Zenoh, as `isac-ota run`) gives the same state trajectory, loses no frame and drops no
frame unhandled, also while busy-loop processes load every core beside it.

Before the fixes of issue 14 (the loop dropped the frames of its 17th drain; a run could start
before its peers' subscriptions had reached each other), about 1 run in 6 lost a period here, and
1 in 8 to 1 in 24 with 3-4 burners."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from isac_ota.config import Scenario
from isac_ota.sim import simulate

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
N, K, SEED = 3, 8, 11
ARGS = ("--uavs", str(N), "--periods", str(K), "--antennas", "12", "--downlink", "ideal", "--seed", str(SEED),
        "--vehicle", "integrator", "--no-record")


def one_run(tmp_path, i: int):
    states = tmp_path / f"states-{i}.npy"
    cmd = [sys.executable, "-m", "deploy.cli", "run", "--json", "--states-out", str(states), *ARGS]
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, f"run {i}: {p.stderr[-3000:]}"
    return json.loads(p.stdout.strip().splitlines()[-1]), np.load(states)


def clean(s: dict) -> list[str]:
    """What a lockstep run without configured loss must not show: every problem found."""
    bad = []
    for key in ("lost_slots", "dl_lost_samples", "deadline_misses", "bs_skipped", "frames_unhandled"):
        if s[key]:
            bad.append(f"{key}={s[key]}")
    for key in ("ul_missing", "ul_lost_slots", "ul_uav_lost", "dl_lost", "late", "dl_without_channel"):
        if s["air"].get(key):
            bad.append(f"air.{key}={s['air'][key]}")
    if s["air"].get("periods_ul") != K or s["air"].get("periods_dl") != K:
        bad.append(f"air periods {s['air'].get('periods_ul')}/{s['air'].get('periods_dl')} (want {K})")
    for proc, f in s["frames"].items():
        if f["received"] != f["handled"]:
            bad.append(f"{proc} received {f['received']} handled {f['handled']}")
    if set(s["exit_codes"].values()) != {0}:
        bad.append(f"exit codes {s['exit_codes']}")
    if sum(s["process_errors"].values()):
        bad.append(f"errors {s['process_errors']}")
    return bad


def burners(n: int):
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"], stdin=subprocess.DEVNULL)
            for _ in range(n)]


def repeated(tmp_path, runs: int, n_burners: int):
    ref = simulate(Scenario().with_overrides({"swarm.uavs": N, "swarm.periods": K, "bs.antennas_rx": 12,
                                              "bs.antennas_tx": 12, "downlink.mode": "ideal", "seed": SEED}),
                   progress=False).states
    procs = burners(n_burners)
    problems, first = [], None
    try:
        for i in range(runs):
            s, states = one_run(tmp_path, i)
            assert s["frames"] and set(s["frames"]) >= {"air", "bs"}   # the counters are there
            if first is None:
                first = states
            bad = clean(s)
            if not np.array_equal(states, first):
                bad.append(f"trajectory differs from run 0 by {np.nanmax(np.abs(states - first)):.3g}")
            if bad:
                problems.append(f"run {i} (launch {s['launch_s']:.1f} s): " + "; ".join(bad))
    finally:
        for p in procs:
            p.kill()
            p.wait()
    assert not problems, f"{len(problems)} of {runs} runs:\n" + "\n".join(problems)
    assert float(np.max(np.abs(first - ref))) <= 1e-9   # and it is the simulator's trajectory


@pytest.mark.timeout(1800)   # ~2 min on this machine; a machine loaded by other work takes longer
def test_lockstep_30_runs_identical_idle_and_under_load(tmp_path):
    """30 consecutive runs: 15 as they are, 15 with 3 busy-loop burners beside them (the 2-core
    machine fully loaded); ~2 min on a loaded machine."""
    repeated(tmp_path, 15, 0)
    repeated(tmp_path, 15, 3)


@pytest.mark.slow
@pytest.mark.timeout(3600)
def test_lockstep_runs_identical_idle_and_with_4_burners(tmp_path):
    repeated(tmp_path, 30, 0)
    repeated(tmp_path, 60, 4)
