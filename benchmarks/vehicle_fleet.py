"""CPU of the built-in vehicle host per control period: one thread per vehicle vs one event loop.

Starts `isac-ota vehicle --fleet` (real time, N vehicles of --profile) once with --threads (one thread
per vehicle, the default) and once with --loop (one event loop, isac_ota/vehicle_sim/fleetloop.py),
brings every vehicle up with MavlinkVehicle (as the agent does), streams acceleration setpoints to all
of them at 1/dt Hz for --seconds, and reads the host process' CPU (user + system, /proc) over that
window.  Prints CPU ms per control period (dt = 20 ms) for both and the ratio; the machine's load
average is printed beside the figures (timings are noisy on a shared machine).

    .venv/bin/python benchmarks/vehicle_fleet.py [--uavs 50] [--seconds 20] [--profile arducopter]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


def cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as fh:
        f = fh.read().rsplit(")", 1)[1].split()
    tck = os.sysconf("SC_CLK_TCK")
    return (int(f[11]) + int(f[12])) / tck


def measure(n: int, seconds: float, profile: str, threads: bool, dt: float = 0.02) -> dict:
    from isac_ota.config import Scenario
    from isac_ota.fleet import homes
    from uav_agent.vehicles.mavlink import MavlinkOptions, MavlinkVehicle

    sc = Scenario().with_overrides({"swarm.uavs": n, "emulation.clock": "realtime",
                                    "vehicle.profile": profile})
    tmp = tempfile.mkdtemp(prefix="vfleet-")
    scen, urls = os.path.join(tmp, "s.json"), os.path.join(tmp, "u.json")
    with open(scen, "w") as fh:
        json.dump(sc.to_dict(), fh)
    cmd = [sys.executable, "-m", "deploy.cli", "vehicle", "--fleet", "--scenario-json", scen,
           "--ids", f"0-{n - 1}", "--urls-out", urls] + (["--threads"] if threads else ["--loop"])
    proc = subprocess.Popen(cmd, cwd=ROOT, stderr=subprocess.DEVNULL)
    vs = []
    try:
        t_end = time.monotonic() + 30
        while not os.path.exists(urls):
            if time.monotonic() > t_end or proc.poll() is not None:
                raise RuntimeError("vehicle host did not start")
            time.sleep(0.1)
        with open(urls) as fh:
            u = json.load(fh)
        h = homes(sc)
        vs = [MavlinkVehicle(u[str(i)], offset=h[i], sysid=i + 1,
                             options=MavlinkOptions(takeoff_alt=2.0, settle_time=0.2, command_timeout=1.0,
                                                    stream_hz=1.0 / dt, position_tolerance=0.5,
                                                    speed_tolerance=0.3, progress=lambda s: None))
              for i in range(n)]
        errs = []

        def up(v):
            try:
                v.start(120)
            except Exception as e:   # noqa: BLE001
                errs.append(e)
        th = [threading.Thread(target=up, args=(v,)) for v in vs]
        for t in th:
            t.start()
        for t in th:
            t.join(130)
        if errs:
            raise RuntimeError(f"{len(errs)} vehicles failed to start: {errs[0]}")
        c0, w0 = cpu_s(proc.pid), time.monotonic()
        k = 0
        nxt = w0
        while time.monotonic() - w0 < seconds:
            for i, v in enumerate(vs):
                v.command_accel([0.3 * ((k // 50 + i) % 3 - 1), 0.2, 0.0])
            k += 1
            nxt += dt
            time.sleep(max(0.0, nxt - time.monotonic()))
        c1, w1 = cpu_s(proc.pid), time.monotonic()
        periods = (w1 - w0) / dt
        return {"cpu_ms_per_period": 1000 * (c1 - c0) / periods, "cpu_share_of_a_core": (c1 - c0) / (w1 - w0),
                "window_s": w1 - w0, "load": os.getloadavg()}
    finally:
        for v in vs:
            v.close()
        proc.terminate()
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            print("vehicle host did not stop within 30 s of SIGTERM: killed", file=sys.stderr)
            proc.kill()
            proc.wait()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--uavs", type=int, default=50)
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--profile", default="arducopter")
    a = p.parse_args(argv)
    res = {}
    for name, threads in (("threads (before)", True), ("one loop (after)", False)):
        r = measure(a.uavs, a.seconds, a.profile, threads)
        res[name] = r
        print(f"{name:18s} N={a.uavs}: {r['cpu_ms_per_period']:.2f} CPU ms per 20 ms period "
              f"({100 * r['cpu_share_of_a_core']:.0f} % of a core) over {r['window_s']:.1f} s; "
              f"load average {r['load'][0]:.1f}", flush=True)
    b, f = res["threads (before)"], res["one loop (after)"]
    print(f"ratio after/before: {f['cpu_ms_per_period'] / b['cpu_ms_per_period']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
