"""`isac-ota host --topology T --name H`: start exactly host H's roles of a deployment and wait.

Each role is its own process (``python -m deploy.cli <role> ...``, as `isac-ota run` starts them), in
Zenoh client mode to the topology's router; a ``router`` role starts first.  The host returns when its
roles have exited (after the coordinator's STOP), with the first non-zero exit code; SIGINT / SIGTERM
stop its processes.  A host with only the router runs until it is signalled.
"""
from __future__ import annotations

import argparse

import json
import os
import signal
import sys
import tempfile
import time


def add_arguments(p) -> None:
    p.add_argument("--topology", required=True, metavar="T.toml", help="the deployment: hosts, their roles, the Zenoh router (docs/architecture.md)")
    p.add_argument("--name", required=True, metavar="HOST", help="which [[host]] of the topology this is")
    p.add_argument("--run", dest="run_id", metavar="ID", help="override the topology's run id")
    p.add_argument("--run-id", dest="run_id", help=argparse.SUPPRESS)
    p.add_argument("--out-dir", default=".", metavar="DIR", help="where the recorder writes <run>.mcap")
    p.add_argument("--log-level", default="WARNING", help="log level of the started processes")
    p.add_argument("--logs", metavar="DIR", help="keep the processes' logs here (default: a temporary directory)")


def run(args) -> int:
    from deploy.launch import Child
    from deploy.topology import agent_ident, Deployment

    dep = Deployment.load(args.topology)
    if args.run_id:
        dep.run = args.run_id
    host = dep.host(args.name)
    sc = dep.scenario()
    logdir = instance_logdir(args.logs) if args.logs else tempfile.mkdtemp(prefix=f"isac-{dep.run}-{host.name}-")
    if args.logs and logdir != args.logs:
        print(f"isac-ota host {host.name}: {args.logs} holds the logs of an earlier start of this host (restarted?): "
              f"logging to {logdir}", file=sys.stderr, flush=True)
    scen_path = os.path.join(logdir, "scenario.json")
    with open(scen_path, "w") as fh:
        json.dump(sc.to_dict(), fh)
    common = ["--run", dep.run, "--scenario-json", scen_path, "--log-level", args.log_level]
    children, vehicles, router = [], [], None
    stop = {"sig": None}

    def _sig(signum, _frame):
        stop["sig"] = signum

    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, _sig)
    rc = 0
    try:
        if "router" in host.roles:
            router = Child("router", ["router", "--topology", dep.path], logdir)
            t_end = time.time() + 30.0   # up when it says so (its roles would only time out connecting)
            while router.proc.poll() is None and "isac-ota router:" not in router.tail() and time.time() < t_end:
                time.sleep(0.1)
            if router.proc.poll() is not None:
                print(f"isac-ota host {host.name}: the router exited rc={router.proc.returncode}\n{router.tail()}",
                      file=sys.stderr)
                return 1
        if "recorder" in host.roles:
            out = os.path.abspath(os.path.join(args.out_dir, f"{dep.run}.mcap"))
            part = 1
            while os.path.exists(out):   # this host started again mid-run: never overwrite, record a next part
                part += 1
                out = os.path.abspath(os.path.join(args.out_dir, f"{dep.run}.part{part}.mcap"))
            if part > 1:
                print(f"isac-ota host {host.name}: {dep.run}.mcap exists (this host restarted?): recording to "
                      f"{out}", file=sys.stderr, flush=True)
            children.append(Child("recorder", ["record", "--run", dep.run, "--out", out, "--prefix", sc.emulation.prefix,
                                               "--config", scen_path, "--id", "0", "--log-level", args.log_level],
                                  logdir))
        for r in ("air", "bs"):
            if r in host.roles:
                children.append(Child(r, ["channel-emulator" if r == "air" else "bs", *common], logdir))
        for lo, hi in host.agents():
            ident = agent_ident(lo, hi)
            va = []
            if sc.vehicle.backend == "builtin":   # the agent's vehicles, beside it on loopback
                urls = _start_vehicles(scen_path, lo, hi, logdir, vehicles)
                va = ["--vehicle-urls", ",".join(urls[n] for n in range(lo, hi + 1))]
            children.append(Child(ident, ["agent", *common, "--ids", f"{lo}-{hi}", *va], logdir))
        print(f"isac-ota host {host.name}: run {dep.run}: started {', '.join(c.name for c in children) or 'no roles'}"
              + (" + router" if router else "") + f" (logs {logdir})", file=sys.stderr, flush=True)
        rc = 0
        while stop["sig"] is None:
            if children and all(c.proc.poll() is not None for c in children):
                break
            if router is not None and router.proc.poll() is not None:
                print(f"isac-ota host {host.name}: the router exited rc={router.proc.returncode}", file=sys.stderr)
                rc = 1
                break
            time.sleep(0.2)
        if stop["sig"] is not None:
            print(f"isac-ota host {host.name}: {signal.Signals(stop['sig']).name}: stopping", file=sys.stderr)
            rc = 130
    except RuntimeError as exc:   # a vehicle host that did not come up
        print(f"isac-ota host {host.name}: {exc}", file=sys.stderr)
        rc = 1
    finally:
        from deploy.launch import _stop

        codes = _stop(None, children, dep.run, None, grace=0.0 if stop["sig"] else 5.0)
        if router is not None:
            time.sleep(0.0 if stop["sig"] else 1.0)   # the other hosts' last DIAGs still pass through it
        _stop(None, vehicles + ([router] if router else []), dep.run, None, grace=0.0)
    bad = {n: c for n, c in codes.items() if c not in (0,)}
    for c in children:
        if codes.get(c.name) not in (0,):
            print(f"--- {host.name}/{c.name} (rc={codes.get(c.name)}) ---\n{c.tail()}", file=sys.stderr)
    out = {"host": host.name, "run": dep.run, "exit_codes": codes}
    if sc.vehicle.signing == "on" and vehicles:
        from deploy.launch import vehicle_signing_summary

        out["vehicle_signing"] = vehicle_signing_summary(logdir)   # the built-in vehicles' ignored messages
    print(json.dumps(out), flush=True)
    return rc or (1 if bad else 0)


def instance_logdir(base: str) -> str:
    """The directory this start of a host logs to: ``base``, or ``base/part<n>`` when ``base`` already
    holds an earlier start's logs (its ``scenario.json``; the host was killed and started again with the
    same ``--logs``).  Each process's log is opened for writing: a restart writing into ``base`` again
    erased the killed instance's router / role logs, the only account of what they did before the kill."""
    os.makedirs(base, exist_ok=True)
    if not os.path.exists(os.path.join(base, "scenario.json")):
        return base
    part = 2
    while os.path.exists(os.path.join(base, f"part{part}")):
        part += 1
    out = os.path.join(base, f"part{part}")
    os.makedirs(out)
    return out


def _start_vehicles(scen_path, lo, hi, logdir, hosts: list, timeout: float = 30.0) -> dict:
    from deploy.launch import Child

    path = os.path.join(logdir, f"vehicles-{lo}-{hi}.json")
    c = Child(f"vehicles-{lo}-{hi}", ["vehicle", "--fleet", "--scenario-json", scen_path, "--ids", f"{lo}-{hi}",
                                      "--urls-out", path, "--stats-out",
                                      os.path.join(logdir, f"vehicles-{lo}-{hi}.stats.json")], logdir)
    hosts.append(c)
    t_end = time.time() + timeout
    while not os.path.exists(path):
        if c.proc.poll() is not None:
            raise RuntimeError(f"vehicle host {c.name} exited rc={c.proc.returncode}\n{c.tail()}")
        if time.time() > t_end:
            raise RuntimeError(f"vehicle host {c.name} not serving after {timeout:.0f} s")
        time.sleep(0.05)
    time.sleep(0.05)
    with open(path) as fh:
        return {int(k): v for k, v in json.load(fh).items()}
