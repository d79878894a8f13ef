"""`isac-ota run` on built-in MAVLink vehicles (their own OS process, TCP loopback, lockstep).

Acceptance of issue 5: the N=10 run reaches the final state error of the in-process double
integrator run within the tolerance documented in docs/results.md ("Built-in MAVLink vehicles vs
the double integrator"); a vehicle that stops its heartbeats mid-run is reported gone and the run
completes; a vehicle restarted mid-run rejoins and the agent survives."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from isac_ota.config import Scenario
from isac_ota.reference import initial_state, make_reference

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
pytestmark = pytest.mark.timeout(180)

# docs/results.md: measured |final_builtin - final_integrator| = 0.0029 at N=10, K=600, seed 1
FINAL_ABS_TOL = 0.01          # m or m/s, mean |x - x_ref| over the swarm at the last period
MEAN_REL_TOL = 0.05           # mean state error over the run, relative
# vehicle.profile=ideal: these tests compare against the ideal double integrator / check that the
# swarm keeps converging around a faulty vehicle; the default arducopter profile converges slower
# (issue 12, the agent side's convergence work) and is exercised by test_default_profile_run_n4
IDEAL = ["--set", "vehicle.profile=ideal"]
SMALL = ["--uavs", "4", "--antennas", "16", "--set", "radar.music_grid=256", "--periods", "300", *IDEAL]


def run(tmp_path, name, *extra, record=False):
    states = tmp_path / f"{name}.npy"
    out = ["--out", str(tmp_path / f"{name}.mcap")] if record else ["--no-record"]
    cmd = [sys.executable, "-m", "deploy.cli", "run", "--json", "--downlink", "ideal", "--states-out",
           str(states), *out, *extra]
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=170)
    assert p.returncode == 0, p.stderr[-4000:]
    s = json.loads(p.stdout.strip().splitlines()[-1])
    assert set(s["exit_codes"].values()) == {0}, s["exit_codes"]
    return s, np.load(states), p.stderr


def test_builtin_vehicles_match_the_double_integrator_n10(tmp_path):
    k = ["--uavs", "10", "--periods", "600", "--seed", "1", *IDEAL]
    si, xi, _ = run(tmp_path, "integrator", *k, "--vehicle", "integrator")
    sb, xb, _ = run(tmp_path, "builtin", *k, record=True)          # the default backend
    assert sb["vehicle"] == "builtin" and si["vehicle"] == "integrator"
    assert "vehicles-0-9" in sb["exit_codes"] and sb["vehicle_events"] == [] and sb["uavs_gone"] == []
    assert os.path.exists(sb["mcap"])
    # the run starts at the simulator's initial state (vehicles settled within vehicle.start_tolerance)
    x0 = initial_state(Scenario().with_overrides({"swarm.uavs": 10, "seed": 1}))
    np.testing.assert_allclose(xi[0], x0, atol=1e-12)
    assert np.max(np.abs(xb[0] - x0)) <= 0.05
    fi, fb = si["final_state_error"], sb["final_state_error"]
    mi, mb = si["mean_abs_state_error"], sb["mean_abs_state_error"]
    print(f"\nN=10 K=600: final {fb:.4g} (builtin) vs {fi:.4g} (integrator); mean {mb:.4g} vs {mi:.4g}; "
          f"max |x_b - x_i| {np.max(np.abs(xb - xi)):.3g}; wall {sb['wall_s']:.1f} s vs {si['wall_s']:.1f} s")
    assert abs(fb - fi) <= FINAL_ABS_TOL
    assert abs(mb - mi) <= MEAN_REL_TOL * mi
    assert sb["deadline_misses"] == 0 and sb["lost_slots"] == 0


def _tracking(states, periods=300):
    sc = Scenario().with_overrides({"swarm.uavs": 4, "swarm.periods": periods})
    ref = make_reference(sc, periods).x
    return np.mean(np.abs(states[-1] - ref[periods]), axis=1), np.mean(np.abs(states[0] - ref[0]), axis=1)


def test_heartbeat_loss_mid_run_reports_the_uav_gone(tmp_path):
    s, x, err = run(tmp_path, "silence", *SMALL, "--vehicle-fault", "silence:2:7")
    assert [e[1:] for e in s["vehicle_events"]] == [[2, "gone"]], s["vehicle_events"]
    assert 50 < s["vehicle_events"][0][0] < 250
    assert s["uavs_gone"] == [2] and s["uavs_rejoined"] == []
    assert "UAV 2 gone" in err
    assert np.all(np.isfinite(x)) and s["process_errors"]["agent-0-3"] == 0
    final, first = _tracking(x)
    others = [0, 1, 3]
    assert np.all(final[others] < 0.1 * first[others]), final   # the rest of the swarm kept flying
    k_gone = s["vehicle_events"][0][0]
    assert np.allclose(x[k_gone + 5:, 2], x[-1, 2])            # UAV 2 frozen at its last known state


def test_vehicle_restart_mid_run_rejoins(tmp_path):
    # the recovery takes wall time (~1.5 s: reconnect, EKF delay, climb) while the swarm runs on:
    # 600 periods leave a margin on a loaded machine (rejoined at ~245 when idle)
    s, x, err = run(tmp_path, "restart", *SMALL, "--periods", "600", "--vehicle-fault", "restart:1:7")
    ev = [e[1:] for e in s["vehicle_events"]]
    assert ev == [[1, "gone"], [1, "rejoined"]], s["vehicle_events"]
    assert s["vehicle_events"][0][0] < s["vehicle_events"][1][0] < 600
    assert s["uavs_gone"] == [] and s["uavs_rejoined"] == [1]
    assert s["process_errors"]["agent-0-3"] == 0
    k_back = s["vehicle_events"][1][0]
    assert np.linalg.norm(x[-1, 1, 3:] - x[k_back, 1, 3:]) > 0 or np.linalg.norm(x[-1, 1, :3] - x[k_back, 1, :3]) > 0.01
    final, first = _tracking(x, 600)
    assert np.all(np.isfinite(final)) and np.all(final < first), final   # the rejoined UAV is controlled again


@pytest.mark.parametrize("profile", ["arducopter", "px4"])
def test_profile_runs_end_to_end(tmp_path, profile):
    """The default run (arducopter profile) and the px4 profile (PX4 protocol: OFFBOARD bring-up)
    start at the simulator's initial state and finish with every process healthy; the profile's
    dynamics make the tracking worse than the ideal vehicle's, but it stays bounded."""
    extra = [] if profile == "arducopter" else ["--set", f"vehicle.profile={profile}"]
    s, x, _ = run(tmp_path, profile, "--uavs", "4", "--antennas", "16", "--set", "radar.music_grid=256",
                  "--periods", "200", *extra)
    assert s["vehicle"] == "builtin" and s["vehicle_events"] == [] and s["uavs_gone"] == []
    x0 = initial_state(Scenario().with_overrides({"swarm.uavs": 4}))
    assert np.max(np.abs(x[0] - x0)) <= 0.06
    assert np.all(np.isfinite(x)) and s["final_state_error"] < s["state_error"][0]
    # the paper's gains ask more than a quadrotor can do: the agent clips to the profile's limits and
    # counts it per UAV; at the end every vehicle is handed back (vehicle.on_exit = hold)
    assert s["clipped_commands_total"] > 0 and set(s["clipped_commands"]) <= {"0", "1", "2", "3"}
    assert s["vehicles_handed_back"] == {str(n): ("HOLD" if profile == "px4" else "BRAKE") for n in range(4)}
