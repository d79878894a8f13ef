"""The one Zenoh configuration every command opens (roles, launcher, recorder, replay, router).

Defaults are what a single lab PC needs and nothing more: peer mode listening on
``tcp/127.0.0.1:0`` (loopback only), multicast scouting OFF, and no other endpoint.  Anything wider
(a router on the lab network, TLS) has to be asked for: explicit endpoints, a Zenoh config file, or
the scenario's ``emulation.tls_*`` fields.

TLS (docs/security.md): ``tls/<host>:<port>`` endpoints plus a CA, and for mutual TLS a certificate
and key per process (``{name}`` in the paths is the process's name, e.g. ``certs/{name}.pem`` ->
``certs/bs.pem``).  The supported secured mode is *client* sessions through a router with mTLS.
Peer-mode TLS (``--listen/--connect tls/...`` between peers) was found to bring up only the links to
the hub and never start the run, with no error; ``build_config`` refuses it with a clear message
instead of hanging.
"""
from __future__ import annotations

import json
import os

from isac_ota.config import ConfigError

LOOPBACK = "127.0.0.1"
DEFAULT_LISTEN = f"tcp/{LOOPBACK}:0"


def endpoints(value) -> list[str]:
    """'a,b' or ['a', 'b,c'] (or None) -> ['a', 'b', 'c']."""
    if not value:
        return []
    items = value if isinstance(value, (list, tuple)) else [value]
    return [e.strip() for v in items for e in str(v).split(",") if e.strip()]


def _expand(path: str, name: str) -> str:
    return os.path.abspath(os.path.expanduser(path.replace("{name}", name))) if path else ""


def tls_settings(ca: str = "", cert: str = "", key: str = "", name: str = "", mtls: bool = True,
                 verify_name: bool = True) -> dict:
    """The ``transport/link/tls`` block: the CA every side verifies against, and this process's
    certificate and key (used both to listen and to connect; with ``mtls`` the listener demands one).
    ``verify_name``: a client checks that the router's certificate names the address it dialled (so
    another certificate of the same CA cannot pose as the router; `isac-ota certs --topology` puts
    the router's addresses in its certificate)."""
    ca, cert, key = _expand(ca, name), _expand(cert, name), _expand(key, name)
    for what, p in (("CA", ca), ("certificate", cert), ("key", key)):
        if p and not os.path.isfile(p):
            raise ConfigError(f"TLS {what} file {p!r} does not exist (make a test set with `isac-ota certs --out DIR`)")
    if not ca:
        raise ConfigError("TLS needs a CA certificate (emulation.tls_ca or --tls-ca)")
    if bool(cert) != bool(key):
        raise ConfigError("TLS: give both a certificate and its key, or neither")
    if mtls and not cert:
        raise ConfigError("mutual TLS needs this process's certificate and key (emulation.tls_cert / tls_key)")
    out = {"root_ca_certificate": ca, "enable_mtls": bool(mtls), "verify_name_on_connect": bool(verify_name)}
    if cert:
        out.update({"listen_certificate": cert, "listen_private_key": key,
                    "connect_certificate": cert, "connect_private_key": key})
    return out


def build_config(mode: str = "peer", listen=None, connect=None, *, multicast: bool = False,
                 config_file: str | None = None, tls: dict | None = None, extra: dict | None = None):
    """A ``zenoh.Config``.  Explicit arguments win; a config file's own settings are kept where no
    argument is given; what neither sets gets the loopback-only defaults above."""
    import zenoh

    if mode not in ("peer", "client", "router"):
        raise ConfigError(f"Zenoh mode {mode!r} not in peer, client, router")
    try:
        c = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    except Exception as exc:  # zenoh.ZError: unreadable or invalid file
        raise ConfigError(f"Zenoh config file {config_file!r}: {exc}") from exc
    from_file = (lambda path: json.loads(c.get_json(path))) if config_file else (lambda path: None)

    listen_eps, connect_eps = endpoints(listen), endpoints(connect)
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast)))   # on only when asked for
    if listen_eps:
        c.insert_json5("listen/endpoints", json.dumps(listen_eps))
    elif not from_file("listen/endpoints"):
        # loopback only; a client listens on nothing
        c.insert_json5("listen/endpoints", json.dumps([] if mode == "client" else
                                                      [f"tcp/{LOOPBACK}:7447" if mode == "router" else DEFAULT_LISTEN]))
    if connect_eps:
        c.insert_json5("connect/endpoints", json.dumps(connect_eps))
    if mode == "client" and not from_file("connect/timeout_ms"):
        # a host's roles may start before the router: keep trying for a minute, then fail loudly
        c.insert_json5("connect/timeout_ms", json.dumps(60000))
    if tls:
        for k, v in tls.items():
            c.insert_json5(f"transport/link/tls/{k}", json.dumps(v))
    for k, v in (extra or {}).items():
        c.insert_json5(k, json.dumps(v))
    _check_tls_mode(c, mode)
    return c


def _check_tls_mode(c, mode: str) -> None:
    eps = []
    for path in ("listen/endpoints", "connect/endpoints"):
        v = json.loads(c.get_json(path) or "null")
        if isinstance(v, dict):   # per-mode form {"router": [...], "peer": [...]}
            v = v.get(mode, [])
        eps += list(v or [])
    tls_eps = [e for e in eps if str(e).startswith(("tls/", "quic/"))]
    if mode == "peer" and tls_eps:
        raise ConfigError(
            f"TLS endpoints {tls_eps} in Zenoh peer mode: peer-to-peer TLS was found to hang silently (only the "
            "links to the hub come up and the run never starts).  Use client mode through a router: "
            "emulation.zenoh_mode = client, emulation.zenoh_connect = tls/<router>:<port> and "
            "`isac-ota router --listen tls/...` (docs/security.md)")
    if tls_eps and not json.loads(c.get_json("transport/link/tls/root_ca_certificate") or "null"):
        raise ConfigError(f"TLS endpoints {tls_eps} without a CA: set emulation.tls_ca (or a Zenoh config file)")


def emulation_config(emulation, listen=None, connect=None, name: str = ""):
    """The Zenoh config of a run's process called ``name`` (its certificate is ``{name}`` in the
    scenario's TLS paths)."""
    mode = emulation.zenoh_mode
    tls = None
    if getattr(emulation, "tls_ca", ""):
        tls = tls_settings(emulation.tls_ca, emulation.tls_cert, emulation.tls_key, name=name or "anonymous",
                           mtls=bool(emulation.tls_cert))
    return build_config(mode, endpoints(listen) or endpoints(emulation.zenoh_listen),
                        endpoints(connect) or endpoints(emulation.zenoh_connect),
                        multicast=False, config_file=getattr(emulation, "zenoh_config_file", "") or None, tls=tls)


def bound_addresses(pid: int | None = None) -> list[tuple[str, str, int]]:
    """(proto, address, port) of the TCP listeners and UDP sockets ``pid`` (default: this process) holds,
    read from /proc (Linux): what the process exposes on the network."""
    import socket
    import struct

    pid = pid or os.getpid()
    inodes = set()
    fd_dir = f"/proc/{pid}/fd"
    for fd in os.listdir(fd_dir):
        try:
            t = os.readlink(os.path.join(fd_dir, fd))
        except OSError:
            continue
        if t.startswith("socket:["):
            inodes.add(t[8:-1])
    out = []
    for proto, fam in (("tcp", socket.AF_INET), ("tcp6", socket.AF_INET6), ("udp", socket.AF_INET),
                       ("udp6", socket.AF_INET6)):
        try:
            lines = open(f"/proc/{pid}/net/{proto}").read().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            f = line.split()
            local, state, inode = f[1], f[3], f[9]
            if inode not in inodes or (proto.startswith("tcp") and state != "0A"):   # 0A: LISTEN
                continue
            hexaddr, hexport = local.split(":")
            raw = bytes.fromhex(hexaddr)
            if fam == socket.AF_INET:
                addr = socket.inet_ntop(fam, struct.pack("<I", int(hexaddr, 16)))
            else:
                addr = socket.inet_ntop(fam, b"".join(raw[i:i + 4][::-1] for i in range(0, 16, 4)))
            out.append((proto, addr, int(hexport, 16)))
    return out


def is_loopback(addr: str) -> bool:
    return addr.startswith("127.") or addr == "::1"


def add_session_arguments(p, multicast_flag: bool = True) -> None:
    """Zenoh options of the commands that take no role options (record, replay, router)."""
    p.add_argument("--mode", choices=("peer", "client"), default=None,
                   help="Zenoh mode (default: the scenario's emulation.zenoh_mode, else peer)")
    p.add_argument("--tls-ca", metavar="PEM", help="TLS: CA certificate (default: the scenario's emulation.tls_ca)")
    p.add_argument("--tls-cert", metavar="PEM", help="mutual TLS: this process's certificate ({name} expands)")
    p.add_argument("--tls-key", metavar="PEM", help="mutual TLS: this process's key")
    if multicast_flag:
        p.add_argument("--multicast", action="store_true",
                       help="turn Zenoh multicast scouting on (off by default: it reaches every host of the LAN)")
        p.add_argument("--no-multicast", action="store_true", help="the default; kept for old command lines")


def config_from_args(args, name: str, emulation: dict | None = None):
    """The Zenoh config of a record / replay process: its flags, else the scenario's emulation fields
    (``emulation``, a dict), else the loopback-only defaults."""
    em = emulation or {}
    mode = getattr(args, "mode", None) or em.get("zenoh_mode") or "peer"
    ca = getattr(args, "tls_ca", None) or em.get("tls_ca", "")
    cert = getattr(args, "tls_cert", None) or em.get("tls_cert", "")
    key = getattr(args, "tls_key", None) or em.get("tls_key", "")
    tls = tls_settings(ca, cert, key, name=name, mtls=bool(cert)) if ca else None
    listen = endpoints(getattr(args, "listen", None)) or (endpoints(em.get("zenoh_listen")) if emulation else [])
    connect = endpoints(getattr(args, "connect", None)) or endpoints(em.get("zenoh_connect"))
    return build_config(mode, listen, connect, multicast=bool(getattr(args, "multicast", False)),
                        config_file=getattr(args, "zenoh_config", None) or em.get("zenoh_config_file") or None,
                        tls=tls)
