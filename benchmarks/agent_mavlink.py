"""CPU of the agent's MAVLink path per control period, alone: N MavlinkVehicles in this process against
one built-in vehicle host (`isac-ota vehicle --fleet --loop`, real time), commanded at 1/dt Hz as the
agent does (state() twice and command_accel once per UAV per period) for --seconds.

Prints this process' CPU (user + system, all threads, /proc/self/stat) per 20 ms period over that window,
the number of threads, and the load average beside it.  Run it on two trees to compare (the tree is the
PYTHONPATH / working directory):

    .venv/bin/python benchmarks/agent_mavlink.py [--uavs 50] [--seconds 20] [--tree DIR]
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


def cpu_s(pid: int | str = "self") -> float:
    with open(f"/proc/{pid}/stat") as fh:
        f = fh.read().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def measure(n: int, seconds: float, profile: str, dt: float = 0.02) -> dict:
    from isac_ota.config import Scenario
    from isac_ota.fleet import homes
    from uav_agent.vehicles.mavlink import MavlinkOptions, MavlinkVehicle

    sc = Scenario().with_overrides({"swarm.uavs": n, "emulation.clock": "realtime",
                                    "vehicle.profile": profile})
    tmp = tempfile.mkdtemp(prefix="agentmav-")
    scen, urls = os.path.join(tmp, "s.json"), os.path.join(tmp, "u.json")
    with open(scen, "w") as fh:
        json.dump(sc.to_dict(), fh)
    cmd = [sys.executable, "-m", "deploy.cli", "vehicle", "--fleet", "--scenario-json", scen,
           "--ids", f"0-{n - 1}", "--urls-out", urls, "--loop"]
    proc = subprocess.Popen(cmd, stderr=subprocess.DEVNULL)
    vs = []
    try:
        t_end = time.monotonic() + 60
        while not os.path.exists(urls):
            if time.monotonic() > t_end or proc.poll() is not None:
                raise RuntimeError("vehicle host did not start")
            time.sleep(0.1)
        time.sleep(0.2)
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
                v.start(180)
            except Exception as e:   # noqa: BLE001
                errs.append(e)
        th = [threading.Thread(target=up, args=(v,)) for v in vs]
        for t in th:
            t.start()
        for t in th:
            t.join(190)
        if errs:
            raise RuntimeError(f"{len(errs)} vehicles failed to start: {errs[0]}")
        time.sleep(1.0)
        from uav_agent.vehicles import mavhub
        h0 = (mavhub.hub().wakeups, mavhub.hub().frames)
        c0, f0, w0 = cpu_s(), cpu_s(proc.pid), time.monotonic()
        k, nxt = 0, w0
        while time.monotonic() - w0 < seconds:
            for i, v in enumerate(vs):
                v.state()
                v.state()
                v.command_accel([0.3 * ((k // 50 + i) % 3 - 1), 0.2, 0.0])
            k += 1
            nxt += dt
            time.sleep(max(0.0, nxt - time.monotonic()))
        c1, f1, w1 = cpu_s(), cpu_s(proc.pid), time.monotonic()
        periods = (w1 - w0) / dt
        h1 = (mavhub.hub().wakeups, mavhub.hub().frames)
        return {"agent_cpu_ms_per_period": 1000 * (c1 - c0) / periods,
                "fleet_cpu_ms_per_period": 1000 * (f1 - f0) / periods,
                "periods_commanded": k, "periods_wall": round(periods, 1),
                "threads": threading.active_count(), "window_s": w1 - w0, "load": os.getloadavg(),
                "hub_per_s": [round((b - a) / (w1 - w0)) for a, b in zip(h0, h1)]}
    finally:
        for v in vs:
            v.close()
        proc.terminate()
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--uavs", type=int, default=50)
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--profile", default="arducopter")
    p.add_argument("--tree", default=ROOT, help="source tree to measure (default: this one)")
    a = p.parse_args(argv)
    if os.environ.get("AGENT_MAVLINK_CHILD") != "1":      # once: re-run in the tree's environment
        env = {**os.environ, "PYTHONPATH": os.path.abspath(a.tree), "AGENT_MAVLINK_CHILD": "1"}
        return subprocess.call([sys.executable, os.path.abspath(__file__), "--uavs", str(a.uavs),
                                "--seconds", str(a.seconds), "--profile", a.profile, "--tree", a.tree],
                               cwd=a.tree, env=env)
    sys.path.insert(0, os.path.abspath(a.tree))
    l0 = os.getloadavg()
    r = measure(a.uavs, a.seconds, a.profile)
    print(f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())} tree {a.tree} N={a.uavs}: agent "
          f"{r['agent_cpu_ms_per_period']:.2f} CPU ms per 20 ms period, fleet host "
          f"{r['fleet_cpu_ms_per_period']:.2f}, {r['threads']} threads, {r['periods_commanded']} of "
          f"{r['periods_wall']} periods commanded in {r['window_s']:.1f} s; load average "
          f"{l0[0]:.1f} before, {r['load'][0]:.1f} after; the agent's hub per s: wake-ups, frames "
          f"{r['hub_per_s']}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
