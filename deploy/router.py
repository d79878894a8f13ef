"""`isac-ota router`: the Zenoh router the hosts of a run meet at.

Two implementations of one configuration (``router_config``): the official ``zenohd`` (``--zenohd``,
or ``[zenoh] zenohd = true`` in the topology; it must be on PATH: ``cargo install zenohd`` builds it
from the crates registry, the build time on this 2-core VM was not measured), and the `zenoh` Python
package's own router mode (the default, no extra install).  Loopback by default
(``tcp/127.0.0.1:7447``); with a topology: its ``[zenoh] router_listen`` endpoints, its ``[tls]``
certificates (the router's own is ``{name}`` = router) and, with ``access_control = true``, the
per-process publish rules of deploy/security.py.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time


ACL_LOG = "zenoh::net::routing::interceptor::access_control=trace,warn"


def add_arguments(p) -> None:
    p.add_argument("--topology", metavar="T.toml", help="take endpoints, TLS and access control from a deployment")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="listen endpoint (repeatable; default tcp/127.0.0.1:7447, or the topology's router_listen)")
    p.add_argument("--tls-ca", metavar="PEM", help="TLS: the CA certificate the clients' certificates are checked against")
    p.add_argument("--tls-cert", metavar="PEM", help="the router's certificate")
    p.add_argument("--tls-key", metavar="PEM", help="the router's private key")
    p.add_argument("--no-mtls", action="store_true", help="TLS without client certificates (not with access control)")
    p.add_argument("--access-control", action="store_true", help="with --topology: per-process publish rules")
    p.add_argument("--log-denials", action="store_true",
                   help="log every access-control decision (zenoh's trace level: 'unauthorized' lines are the "
                        "refused frames; costs one log line per routed message)")
    p.add_argument("--zenohd", action="store_true", help="run the official zenohd (on PATH) instead of the Python router")
    p.add_argument("--config-out", metavar="FILE", help="write the router's JSON5 config here and exit")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")


def router_config(listen, tls: dict | None = None, acl: dict | None = None) -> dict:
    """The router's config as a plain dict (zenohd reads it as a file; the Python router inserts it)."""
    conf = {"mode": "router", "listen": {"endpoints": list(listen)},
            "scouting": {"multicast": {"enabled": False}}}
    if tls:
        conf["transport"] = {"link": {"tls": tls}}
    if acl:
        conf["access_control"] = acl
    return conf


def config_from_args(args) -> dict:
    from isac_ota.runtime.session import endpoints, tls_settings

    listen = endpoints(args.listen)
    ca, cert, key = args.tls_ca, args.tls_cert, args.tls_key
    acl = None
    if args.topology:
        from deploy.security import access_control
        from deploy.topology import Deployment

        dep = Deployment.load(args.topology)
        listen = listen or dep.router_listen
        if dep.tls:
            ca, cert, key = ca or dep.tls["ca"], cert or dep.tls.get("cert", ""), key or dep.tls.get("key", "")
        if args.access_control or dep.tls.get("access_control"):
            acl = access_control(dep.senders(), run=dep.run)
        args.zenohd = args.zenohd or dep.zenohd
        args.log_denials = args.log_denials or bool(dep.tls.get("log_denials"))
    elif args.access_control:
        from isac_ota.config import ConfigError
        raise ConfigError("--access-control needs --topology (the processes and their keys)")
    tls = tls_settings(ca, cert, key, name="router", mtls=not args.no_mtls) if ca else None
    if acl and not (tls and tls.get("enable_mtls")):
        from isac_ota.config import ConfigError
        raise ConfigError("access control tells processes apart by their certificates: it needs mutual TLS")
    return router_config(listen or ["tcp/127.0.0.1:7447"], tls, acl)


def open_python_router(conf: dict):
    import zenoh

    from isac_ota.runtime.session import build_config

    extra = {k: v for k, v in conf.items() if k not in ("mode", "listen", "scouting", "transport")}
    tls = conf.get("transport", {}).get("link", {}).get("tls")
    return zenoh.open(build_config("router", conf["listen"]["endpoints"], tls=tls, extra=extra))


def run(args) -> int:
    conf = config_from_args(args)
    if args.config_out:
        with open(args.config_out, "w") as fh:
            json.dump(conf, fh, indent=2)
        return 0
    stop = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.set())
    eps = ", ".join(conf["listen"]["endpoints"])
    log_spec = ACL_LOG if args.log_denials else "warn"
    if args.zenohd:
        exe = shutil.which("zenohd")
        if exe is None:
            print("isac-ota router: zenohd is not on PATH (build it with `cargo install zenohd`, or drop --zenohd "
                  "to use the Python router)", file=sys.stderr)
            return 2
        fd, path = tempfile.mkstemp(prefix="zenohd-", suffix=".json5")
        with os.fdopen(fd, "w") as fh:
            json.dump(conf, fh)
        proc = subprocess.Popen([exe, "-c", path], stdin=subprocess.DEVNULL,
                                env=dict(os.environ, RUST_LOG=os.environ.get("RUST_LOG", log_spec)))
        print(f"isac-ota router: zenohd pid {proc.pid} on {eps}", file=sys.stderr, flush=True)
        t_end = None if args.duration is None else time.time() + args.duration
        try:
            while not stop.wait(0.2):
                if proc.poll() is not None:
                    print(f"isac-ota router: zenohd exited rc={proc.returncode}", file=sys.stderr)
                    return 1
                if t_end is not None and time.time() > t_end:
                    break
                if _orphaned():
                    break
        finally:
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(5)
                except subprocess.TimeoutExpired:
                    proc.kill()
            os.remove(path)
        return 0
    import zenoh

    zenoh.init_log_from_env_or(log_spec)
    try:
        session = open_python_router(conf)
    except Exception as exc:   # bad endpoint, port in use, unreadable certificate
        print(f"isac-ota router: cannot start: {exc}", file=sys.stderr)
        return 2
    print(f"isac-ota router: {session.info.zid()} on {eps}"
          + (" (TLS" + (", access control)" if "access_control" in conf else ")") if "transport" in conf else ""),
          file=sys.stderr, flush=True)
    t_end = None if args.duration is None else time.time() + args.duration
    while not stop.wait(0.5):
        if (t_end is not None and time.time() > t_end) or _orphaned():
            break
    session.close()
    return 0


def _orphaned() -> bool:
    """Started by `isac-ota host` and that host is gone (killed): stop, as its roles do, so the host
    started again can listen on the same port (an orphaned router held it: 'Address already in use')."""
    from isac_ota.runtime.role import launcher_gone

    if launcher_gone():
        print("isac-ota router: the host that started it is gone: stopping", file=sys.stderr, flush=True)
        return True
    return False
