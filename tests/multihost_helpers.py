"""Run a deployment (topology TOML) with every host a process group, on loopback or in a tests/netns Lab."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    return json.dumps(str(v))


def write_topology(path, run: str, router: list, hosts: list, overrides: dict, tls: dict | None = None,
                   router_listen: list | None = None) -> str:
    """hosts: [(name, address, [roles])]."""
    lines = [f"run = {toml_value(run)}", 'coordinator = "h0"', "[set]"]
    lines += [f"{toml_value(k)} = {toml_value(v)}" for k, v in overrides.items()]
    lines += ["[zenoh]", f"router = {toml_value(router)}"]
    if router_listen:
        lines += [f"router_listen = {toml_value(router_listen)}"]
    if tls:
        lines += ["[tls]"] + [f"{k} = {toml_value(v)}" for k, v in tls.items()]
    for name, addr, roles in hosts:
        lines += ["[[host]]", f"name = {toml_value(name)}", f"address = {toml_value(addr)}",
                  f"roles = {toml_value(roles)}"]
    with open(path, "w") as fh:
        fh.write("\n".join(lines) + "\n")
    return str(path)


def run_deployment(topo: str, tmp, host_names, spawn, timeout: float = 300.0, router_host: str = "h0",
                   start_extra=(), coordinator_ns_host: str = "h0"):
    """Start the router host first, then the others, then `isac-ota start` (all through ``spawn(host,
    argv, log) -> Popen``); return (start rc, summary or None, states or None, logs {name: text})."""
    py = [sys.executable, "-m", "deploy.cli"]
    procs = {}
    logs = {}
    states = os.path.join(str(tmp), "states.npy")
    try:
        procs[router_host] = spawn(router_host, py + ["host", "--topology", topo, "--name", router_host,
                                                      "--out-dir", str(tmp), "--logs", os.path.join(str(tmp), router_host)],
                                   os.path.join(str(tmp), f"{router_host}.log"))
        time.sleep(1.5)
        for h in host_names:
            if h != router_host:
                procs[h] = spawn(h, py + ["host", "--topology", topo, "--name", h, "--out-dir", str(tmp),
                                          "--logs", os.path.join(str(tmp), h)],
                                 os.path.join(str(tmp), f"{h}.log"))
        out = os.path.join(str(tmp), "start.json")
        t0 = time.time()
        start = spawn(coordinator_ns_host, py + ["start", "--topology", topo, "--json", "--states-out", states,
                                                 *start_extra], out)
        timed_out = False
        try:
            start.wait(timeout)
        except subprocess.TimeoutExpired:
            timed_out = True   # SIGTERM first: the coordinator stops the run and says why (deploy/coordinator.py)
            start.terminate()
            try:
                start.wait(15)
            except subprocess.TimeoutExpired:
                start.kill()
                start.wait()
        wall = time.time() - t0
        for h, p in procs.items():
            if h != router_host:
                try:
                    p.wait(30)
                except subprocess.TimeoutExpired:
                    pass
        try:   # the router's host ends on its own too once its roles are done (+1 s for the last DIAGs)
            procs[router_host].wait(15)
        except subprocess.TimeoutExpired:
            pass
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.terminate()
        for p in procs.values():
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
    for name in list(procs) + ["start"]:
        path = os.path.join(str(tmp), f"{name}.log" if name != "start" else "start.json")
        try:
            logs[name] = open(path, errors="replace").read()
        except OSError:
            logs[name] = ""
    logs["harness"] = (f"coordinator exit {start.returncode} after {wall:.1f} s"
                       + (f" (still running at the {timeout:.0f} s timeout: SIGTERM, then SIGKILL after 15 s)"
                          if timed_out else ""))
    summary = None
    for line in reversed(logs["start"].splitlines()):
        if line.startswith("{"):
            summary = json.loads(line)
            break
    if summary is not None:
        summary["_wall"] = wall
    st = np.load(states) if os.path.exists(states) and summary is not None else None
    return start.returncode, summary, st, logs, {h: p.returncode for h, p in procs.items()}


def failure_report(tmp, logs: dict, n: int = 1500) -> str:
    """What a failed deployment test shows: the harness's line (the coordinator's exit code, how long it
    ran, whether it was killed), the coordinator's log, and the tail of every host's and process's log
    under ``tmp`` (a restarted host's earlier start included: DIR/*.log, its restart DIR/part<n>/*.log)."""
    import glob

    out = [f"--- harness: {logs.get('harness', '?')}"]
    frozen = oversleeps(tmp)
    if frozen:   # every role's loop woke up late at the same moment: the machine did not run the test's processes
        out.append("--- processes not scheduled for > 5 s (their loops' 'oversleep' stalls; longer than Zenoh's 10 s lease "
                   "every session resets at once): " + "; ".join(f"{p} {ms / 1000:.1f} s at {t:.1f}" for p, t, ms in frozen))
    out += ["--- coordinator (start.json):", logs.get("start", "")[-3 * n:]]
    for path in sorted(glob.glob(os.path.join(str(tmp), "*.log")) + glob.glob(os.path.join(str(tmp), "*", "*.log"))
                       + glob.glob(os.path.join(str(tmp), "*", "part*", "*.log"))):
        try:
            text = open(path, errors="replace").read()
        except OSError:
            continue
        out += [f"--- {os.path.relpath(path, str(tmp))}:", text[-n:]]
    return "\n".join(out)


def oversleeps(tmp, min_ms: float = 5000.0) -> list:
    """(process, wall time, ms) of every role loop's 'oversleep' stall above ``min_ms`` (its final DIAG
    line's ``loop.stalls``: the loop's timed wait returned that much late, i.e. the OS did not run it)."""
    import glob

    out = []
    for path in glob.glob(os.path.join(str(tmp), "**", "*.log"), recursive=True):
        try:
            lines = open(path, errors="replace").read().splitlines()
        except OSError:
            continue
        for line in lines:
            if not (line.startswith("{") and '"final"' in line and '"stalls"' in line):
                continue
            try:
                d = json.loads(line)
            except ValueError:
                continue
            for t, what, ms in (d.get("loop") or {}).get("stalls") or []:
                if what == "oversleep" and ms > min_ms:
                    out.append((os.path.relpath(path, str(tmp)), float(t), float(ms)))
    return sorted(out, key=lambda x: x[1])


def local_spawn(host, argv, log_path):
    fh = open(log_path, "wb")
    return subprocess.Popen(argv, cwd=ROOT, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                            start_new_session=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))


def lab_spawn(lab):
    def spawn(host, argv, log_path):
        return lab.popen(lab.hosts[int(host[1:])], argv, log_path, cwd=ROOT)
    return spawn
