"""The Zenoh key space: ``<prefix>/<run>/...`` (pure string functions).

``KEY_SPACE`` below is the one table of frame keys (kind, path, parameter, publisher); ``key_for``
and ``parse_key`` read it and docs/protocol.md's key table is generated from it
(``python -m isac_ota.protocol.docgen``).  Keys carrying no frames: ``alive/<role>/<id>`` (Zenoh
liveliness tokens) and the ``start`` queryable (the launcher answers a get with the run's START).

``<uav>`` is the decimal UAV index (0-based, no leading zeros); ``<run>``, ``<process>``,
``<role>``, ``<id>`` and ``<target>`` are ids of 1..64 characters from ``A-Z a-z 0-9 _ . -``.
``<prefix>`` (default ``isac``) may have several chunks (``lab/isac``).
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from functools import lru_cache

from .schema import Kind

DEFAULT_PREFIX = "isac"
_ID = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")
_UAV = re.compile(r"^(0|[1-9][0-9]{0,8})$")
ROLES = ("bs", "air", "agent", "recorder", "launcher", "replay")  # conventional role names


def _id(what: str, value) -> str:
    value = str(value)
    if not _ID.match(value):
        raise ValueError(f"{what} {value!r} must be 1..64 characters of A-Z a-z 0-9 _ . -")
    return value


def _uav(value) -> str:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ValueError(f"uav must be a non-negative int, got {value!r}")
    return str(value)


def _check_prefix(prefix: str) -> str:
    if not prefix or any(not _ID.match(c) for c in prefix.split("/")):
        raise ValueError(f"prefix {prefix!r} must be '/'-separated ids")
    return prefix


def root(run: str, prefix: str = DEFAULT_PREFIX) -> str:
    """``<prefix>/<run>``."""
    return f"{_check_prefix(prefix)}/{_id('run', run)}"


def everything(run: str, prefix: str = DEFAULT_PREFIX) -> str:
    """The key expression matching every frame of the run: ``<prefix>/<run>/**``."""
    return root(run, prefix) + "/**"


def ul_tx(run, uav, prefix=DEFAULT_PREFIX) -> str:
    return f"{root(run, prefix)}/ul/tx/{_uav(uav)}"


def ul_tx_all(run, prefix=DEFAULT_PREFIX) -> str:
    return f"{root(run, prefix)}/ul/tx/*"


def ul_rx(run, prefix=DEFAULT_PREFIX) -> str:
    return f"{root(run, prefix)}/ul/rx"


def ul_radar(run, prefix=DEFAULT_PREFIX) -> str:
    return f"{root(run, prefix)}/ul/radar"


def ul_radarb(run, prefix=DEFAULT_PREFIX) -> str:
    return f"{root(run, prefix)}/ul/radarb"


def dl_tx(run, prefix=DEFAULT_PREFIX) -> str:
    return f"{root(run, prefix)}/dl/tx"


def dl_rx(run, uav, prefix=DEFAULT_PREFIX) -> str:
    return f"{root(run, prefix)}/dl/rx/{_uav(uav)}"


def dl_rx_all(run, prefix=DEFAULT_PREFIX) -> str:
    return f"{root(run, prefix)}/dl/rx/*"


def dl_echo(run, prefix=DEFAULT_PREFIX) -> str:
    return f"{root(run, prefix)}/dl/echo"


def csi(run, prefix=DEFAULT_PREFIX) -> str:
    return f"{root(run, prefix)}/csi"


def pose(run, uav, prefix=DEFAULT_PREFIX) -> str:
    return f"{root(run, prefix)}/pose/{_uav(uav)}"


def pose_all(run, prefix=DEFAULT_PREFIX) -> str:
    return f"{root(run, prefix)}/pose/*"


def ul_txb(run, process, prefix=DEFAULT_PREFIX) -> str:
    return f"{root(run, prefix)}/ul/txb/{_id('process', process)}"


def ul_txb_all(run, prefix=DEFAULT_PREFIX) -> str:
    return f"{root(run, prefix)}/ul/txb/*"


def ul_rxb(run, prefix=DEFAULT_PREFIX) -> str:
    return f"{root(run, prefix)}/ul/rxb"


def dl_txb(run, prefix=DEFAULT_PREFIX) -> str:
    return f"{root(run, prefix)}/dl/txb"


def dl_rxb(run, process, prefix=DEFAULT_PREFIX) -> str:
    return f"{root(run, prefix)}/dl/rxb/{_id('process', process)}"


def pose_batch(run, process, prefix=DEFAULT_PREFIX) -> str:
    return f"{root(run, prefix)}/poseb/{_id('process', process)}"


def pose_batch_all(run, prefix=DEFAULT_PREFIX) -> str:
    return f"{root(run, prefix)}/poseb/*"


def sense(run, prefix=DEFAULT_PREFIX) -> str:
    return f"{root(run, prefix)}/sense"


def diag(run, process, prefix=DEFAULT_PREFIX) -> str:
    return f"{root(run, prefix)}/diag/{_id('process', process)}"


def ctl(run, target="all", prefix=DEFAULT_PREFIX) -> str:
    return f"{root(run, prefix)}/ctl/{_id('target', target)}"


def ctl_all(run, prefix=DEFAULT_PREFIX) -> str:
    return f"{root(run, prefix)}/ctl/*"


def log(run, process, prefix=DEFAULT_PREFIX) -> str:
    return f"{root(run, prefix)}/log/{_id('process', process)}"


def alive(run, role, ident, prefix=DEFAULT_PREFIX) -> str:
    """Liveliness token key ``<prefix>/<run>/alive/<role>/<id>``."""
    return f"{root(run, prefix)}/alive/{_id('role', role)}/{_id('id', ident)}"


def start_request(run, prefix=DEFAULT_PREFIX) -> str:
    """The launcher's queryable: a late joiner gets the run's START here (no frame is published on it)."""
    return f"{root(run, prefix)}/start"


def alive_all(run, role: str | None = None, prefix=DEFAULT_PREFIX) -> str:
    """Key expression for liveliness queries/subscribers: every process, or every one of ``role``."""
    return f"{root(run, prefix)}/alive/" + (f"{_id('role', role)}/*" if role else "**")


OWN = "own"   # ``Sub.only``: the receiver's own keys (the UAVs it hosts, or its process id)


@dataclass(frozen=True)
class Sub:
    """A role's subscription to a kind: every key of the kind (``only`` None: ``.../*`` when the key has
    a parameter), the receiver's own (``OWN``: ``dl/rx/<n>`` of the UAVs it hosts, ``dl/rxb/<its id>``),
    or one process's (``only="air"``: ``diag/air``)."""
    role: str
    only: str | None = None


@dataclass(frozen=True)
class KeySpec:
    """One row of the key space: the key ``<prefix>/<run>/<path>[/<param>]`` of a frame kind.
    ``param``: None (a fixed key), ``uav`` (the frame's UAV index), ``process`` (the sending process:
    must equal the frame's sender), ``target`` (a recipient: ``attr`` of the frame, or the caller's
    ``target`` when ``attr`` is None).  ``sent_by``: the role that publishes it (``*``: every process);
    ``received_by``: the roles that subscribe to it (``subscriptions``; the recorder takes everything)."""
    kind: Kind
    path: tuple[str, ...]
    param: str | None
    attr: str | None          # the frame attribute that fills <param>
    published_by: str         # who publishes it, for the docs
    function: str             # the helper of this module that builds the key (docs)
    sent_by: str = "*"
    received_by: tuple[Sub, ...] = ()


# The key space of frames, one row per kind: ``key_for`` and ``parse_key`` read it, and the key table
# of docs/protocol.md is generated from it (``key_table()``; ``python -m isac_ota.protocol.docgen``).
KEY_SPACE: tuple[KeySpec, ...] = (
    KeySpec(Kind.UPLINK_TX, ("ul", "tx"), "uav", "uav", "the agent hosting UAV `<uav>`", "`ul_tx(run, uav)`, `ul_tx_all(run)` = `.../ul/tx/*`",
            "agent", (Sub("air"),)),
    KeySpec(Kind.BS_RX, ("ul", "rx"), None, None, "channel emulator → BS", "`ul_rx(run)`",
            "air", (Sub("bs"),)),
    KeySpec(Kind.BS_RADAR_TX, ("ul", "radar"), None, None, "BS", "`ul_radar(run)`",
            "bs", (Sub("air"),)),
    KeySpec(Kind.DL_TX, ("dl", "tx"), None, None, "BS", "`dl_tx(run)`",
            "bs", (Sub("air"),)),
    KeySpec(Kind.UAV_RX, ("dl", "rx"), "uav", "uav", "channel emulator → agent", "`dl_rx(run, uav)`, `dl_rx_all(run)`",
            "air", (Sub("agent", OWN),)),
    KeySpec(Kind.ECHO, ("dl", "echo"), None, None, "channel emulator → BS", "`dl_echo(run)`",
            "air", (Sub("bs"),)),
    KeySpec(Kind.CHANNEL_STATE, ("csi",), None, None, "channel emulator → BS", "`csi(run)`",
            "air", (Sub("bs"),)),
    KeySpec(Kind.POSE, ("pose",), "uav", "uav", "agent (ground truth)", "`pose(run, uav)`, `pose_all(run)`",
            "agent", (Sub("air"), Sub("launcher"))),
    KeySpec(Kind.SENSING, ("sense",), None, None, "BS", "`sense(run)`",
            "bs", (Sub("launcher"),)),
    KeySpec(Kind.DIAG, ("diag",), "process", "sender", "process `<process>` (= sender)", "`diag(run, process)`",
            "*", (Sub("bs", "air"), Sub("agent", "air"), Sub("launcher"))),
    KeySpec(Kind.CONTROL, ("ctl",), "target", None, "launcher; target `all`, a role or a process id", "`ctl(run, target=\"all\")`, `ctl_all(run)`",
            "launcher", (Sub("bs"), Sub("air"), Sub("agent"))),
    KeySpec(Kind.LOG, ("log",), "process", "sender", "process `<process>` (= sender)", "`log(run, process)`",
            "*", (Sub("launcher"),)),
    KeySpec(Kind.UPLINK_BATCH, ("ul", "txb"), "process", "sender", "agent process `<process>` (= sender)", "`ul_txb(run, process)`, `ul_txb_all(run)`",
            "agent", (Sub("air"),)),
    KeySpec(Kind.BS_RX_BATCH, ("ul", "rxb"), None, None, "channel emulator → BS", "`ul_rxb(run)`",
            "air", (Sub("bs"),)),
    KeySpec(Kind.DL_TX_BATCH, ("dl", "txb"), None, None, "BS", "`dl_txb(run)`",
            "bs", (Sub("air"),)),
    KeySpec(Kind.BS_RADAR_TX_BATCH, ("ul", "radarb"), None, None, "BS", "`ul_radarb(run)`",
            "bs", (Sub("air"),)),
    KeySpec(Kind.UAV_RX_BATCH, ("dl", "rxb"), "target", "agent", "channel emulator → agent process `<process>` (= the frame's `agent`)", "`dl_rxb(run, process)`",
            "air", (Sub("agent", OWN),)),
    KeySpec(Kind.POSE_BATCH, ("poseb",), "process", "sender", "agent process `<process>` (= sender)", "`pose_batch(run, process)`, `pose_batch_all(run)`",
            "agent", (Sub("air"), Sub("launcher"))),
)
KEY_OF_KIND: dict[Kind, KeySpec] = {s.kind: s for s in KEY_SPACE}
_BY_PATH: dict[tuple[str, ...], KeySpec] = {s.path: s for s in KEY_SPACE}
assert set(KEY_OF_KIND) == set(Kind) and len(_BY_PATH) == len(KEY_SPACE), "one key per kind"
assert all(s.sent_by in ROLES + ("*",) and all(sub.role in ROLES for sub in s.received_by) for s in KEY_SPACE), \
    "publishers and subscribers are roles"

# keys that carry no frames (liveliness, queryables, the start-up route check): docs rows only
OTHER_KEYS: tuple[tuple[str, str, str, str], ...] = (
    ("`alive/<role>/<id>`", "liveliness token", "every process", "`alive(run, role, id)`, `alive_all(run, role=None)`"),
    ("`alive/mesh-round/launcher`, `alive/mesh-hello/<process>`, `alive/mesh-heard/<process>`",
     "start-up route check (plain text nonce / JSON, not frames)", "launcher / every Bus process",
     "`Bus.mesh_key`, docs/architecture.md"),
    ("`start`", "queryable (no frames published)", "the launcher answers a get with the run's START",
     "`start_request(run)`"),
    ("`clock`", "queryable (JSON, not a frame)",
     "the coordinator (`run` / `start`) answers `{t2, t3, sha}`; a role's last query carries its report "
     "`{sender, offset_ms, delay_ms, sha}`", "`isac_ota.runtime.clocksync.clock_key(run, prefix)`"),
)


def _pattern(spec: KeySpec) -> str:
    """The key after ``<prefix>/<run>/`` with its placeholder: ``ul/tx/<uav>``, ``diag/<process>``, ``ctl/<target>``."""
    if spec.param is None:
        return "/".join(spec.path)
    name = "target" if spec.param == "target" and spec.attr is None else "uav" if spec.param == "uav" else "process"
    return "/".join(spec.path) + f"/<{name}>"


def _subscribers(spec: KeySpec) -> str:
    """The docs cell of who subscribes to a kind: ``bs``, ``agent (its own)``, ``bs (diag/air only)``."""
    def one(sub: Sub) -> str:
        if sub.only is None or spec.param is None:
            return f"`{sub.role}`"
        return f"`{sub.role}` (its own)" if sub.only == OWN else f"`{sub.role}` ({'/'.join(spec.path)}/{sub.only} only)"
    return ", ".join([one(sub) for sub in spec.received_by] + ["`recorder`"])


def key_table() -> str:
    """The key-space table of docs/protocol.md (Markdown), from ``KEY_SPACE`` and ``OTHER_KEYS``."""
    rows = ["| key (after `<prefix>/<run>/`) | kind | published by | subscribed by | function |",
            "|---|---|---|---|---|"]
    rows += [f"| `{_pattern(s)}` | {s.kind.name} | {s.published_by} | {_subscribers(s)} | {s.function} |"
             for s in KEY_SPACE]
    rows += [f"| {k} | {what} | {who} | | {fn} |" for k, what, who, fn in OTHER_KEYS]
    return "\n".join(rows)


def _sub_pattern(spec: KeySpec, sub: Sub) -> str:
    path = "/".join(spec.path)
    if spec.param is None:
        return f"`{path}`"
    if sub.only is None:
        return f"`{path}/*`"
    return f"`{_pattern(spec)}` (its own)" if sub.only == OWN else f"`{path}/{sub.only}`"


# the processes of a run in the role table: (role, its process id, what else it publishes, subscribes to)
_PROCESSES = (
    ("air", "air", "", ""),
    ("bs", "bs", "", ""),
    ("agent", "agent-a-b", "", ""),
    ("launcher", "launcher", "queryable `start`", "liveliness `alive/**`"),
    ("recorder", "recorder", "", "`**`"),
)


def role_table() -> str:
    """The per-process table of docs/architecture.md (Markdown): what each process publishes and
    subscribes to, from ``KEY_SPACE``'s ``sent_by`` and ``received_by``."""
    rows = ["| process | publishes | subscribes |", "|---|---|---|"]
    for role, ident, pub_extra, sub_extra in _PROCESSES:
        pub = [f"`{_pattern(s)}`" for s in KEY_SPACE if s.sent_by == role]
        sub = [_sub_pattern(s, b) for s in KEY_SPACE for b in s.received_by if b.role == role]
        pub += [pub_extra] if pub_extra else []
        sub += [sub_extra] if sub_extra else []
        rows.append(f"| {ident} | {', '.join(pub)} | {', '.join(sub)} |")
    anyone = ", ".join(f"{s.kind.name} on `{'/'.join(s.path)}/<its id>`" for s in KEY_SPACE if s.sent_by == "*")
    return "\n".join(rows) + f"\n\nAny process may publish {anyone}."


def put_table() -> str:
    """The router's put rule per process, docs/security.md (Markdown): the keys each process may put,
    from ``KEY_SPACE``'s ``sent_by`` (the same rule ``published_paths`` gives the router's ACL)."""
    rows = ["| process | may put |", "| --- | --- |"]
    for role, ident, _, _ in _PROCESSES:
        pub = [f"`{_pattern(s)}`" for s in KEY_SPACE if s.sent_by == role]
        rows.append(f"| `{ident}` | {', '.join(pub) or 'nothing'} |")
    anyone = ", ".join(f"`{'/'.join(s.path)}/<itself>`" for s in KEY_SPACE if s.sent_by == "*")
    return "\n".join(rows) + f"\n\nplus, for each, {anyone}"


def subscriptions(role: str, run: str, prefix: str = DEFAULT_PREFIX, *, uavs=(), process: str | None = None
                  ) -> list[str]:
    """The key expressions a process of ``role`` subscribes to, from ``KEY_SPACE``'s ``received_by``:
    every key of a kind (``.../*``), one process's (``diag/air``) or its own (``uavs``: the UAVs it
    hosts, for per-UAV keys; ``process``: its id, for per-process keys)."""
    if role not in ROLES:
        raise ValueError(f"role {role!r}: one of {', '.join(ROLES)}")
    out = []
    for spec in KEY_SPACE:
        for sub in spec.received_by:
            if sub.role != role:
                continue
            base = f"{root(run, prefix)}/{'/'.join(spec.path)}"
            if spec.param is None:
                out.append(base)
            elif sub.only is None:
                out.append(base + "/*")
            elif sub.only != OWN:
                out.append(f"{base}/{_id(spec.param, sub.only)}")
            elif spec.param == "uav":
                out += [f"{base}/{_uav(n)}" for n in uavs]
            else:
                if process is None:
                    raise ValueError(f"{role} subscribes to its own {spec.kind.name} key: give its process id")
                out.append(f"{base}/{_id('process', process)}")
    return out


def published_paths(role: str, *, uavs=None, process: str) -> list[str]:
    """The keys (after ``<prefix>/<run>/``) a process of ``role`` publishes frames on, from ``KEY_SPACE``'s
    ``sent_by`` (the router lets it put on these only: deploy/security.py): a per-UAV key for the UAVs it
    hosts (``uavs``; without, every UAV's: ``dl/rx/*``), a key naming the sender with its id ``process``,
    a key naming a recipient for every one (``ctl/*``, ``dl/rxb/*``); DIAG and LOG (any process) on its id."""
    if role not in ROLES:
        raise ValueError(f"role {role!r}: one of {', '.join(ROLES)}")
    out = []
    for spec in KEY_SPACE:
        if spec.sent_by not in (role, "*"):
            continue
        path = "/".join(spec.path)
        if spec.param is None:
            out.append(path)
        elif spec.param == "uav":
            out += [f"{path}/*"] if uavs is None else [f"{path}/{_uav(n)}" for n in uavs]
        elif spec.attr == "sender":
            out.append(f"{path}/{_id('process', process)}")
        else:
            out.append(f"{path}/*")
    return out


def matcher(key_exprs):
    """A test ``key -> bool``: does a key match one of ``key_exprs`` (keys, or keys ending in ``/*``: one
    chunk, as ``subscriptions`` makes them), as Zenoh would deliver it (the in-memory deployments route so)."""
    exact, wild = set(), set()
    for e in key_exprs:
        if "*" in e.rsplit("/", 1)[0] or (e.endswith("*") and not e.endswith("/*")):
            raise ValueError(f"{e!r}: only a last chunk '*' is supported")
        if e.endswith("/*"):
            wild.add(e[:-2])
        else:
            exact.add(e)

    def match(key: str) -> bool:
        return key in exact or key.rsplit("/", 1)[0] in wild
    return match


def key_for(frame, prefix: str = DEFAULT_PREFIX, target: str = "all") -> str:
    """The key a frame object is published on (CONTROL: ``ctl/<target>``), from its ``KEY_SPACE`` row."""
    spec = KEY_OF_KIND[frame.KIND]
    base = f"{root(frame.run, prefix)}/{'/'.join(spec.path)}"
    if spec.param is None:
        return base
    value = target if spec.attr is None else getattr(frame, spec.attr)
    return f"{base}/{_uav(value) if spec.param == 'uav' else _id(spec.param, value)}"


@dataclass(frozen=True)
class KeyInfo:
    """A parsed key. ``kind`` is None for liveliness keys (``alive``)."""
    prefix: str
    run: str
    kind: Kind | None
    uav: int | None = None        # ul/tx, dl/rx, pose
    process: str | None = None    # diag, log: must equal the frame's sender
    target: str | None = None     # ctl
    role: str | None = None       # alive
    ident: str | None = None      # alive


def parse_key(key: str, prefix: str = DEFAULT_PREFIX) -> KeyInfo:
    """Map a received key back to its kind and parameters; ValueError if it is not in the key space."""
    return _parse_key(str(key), prefix)


@lru_cache(maxsize=8192)   # a run has few keys; a ValueError is not cached
def _parse_key(key: str, prefix: str) -> KeyInfo:
    pre = _check_prefix(prefix) + "/"
    if not key.startswith(pre):
        raise ValueError(f"key {key!r} is not under prefix {prefix!r}")
    parts = key[len(pre):].split("/")
    if len(parts) < 2 or not _ID.match(parts[0]):
        raise ValueError(f"key {key!r} has no valid run")
    run, rest = parts[0], tuple(parts[1:])
    spec = _BY_PATH.get(rest)
    if spec is not None and spec.param is None:
        return KeyInfo(prefix, run, spec.kind)
    spec = _BY_PATH.get(rest[:-1]) if len(rest) >= 2 else None
    if spec is not None and spec.param is not None:
        last = rest[-1]
        if spec.param == "uav":
            if not _UAV.match(last):
                raise ValueError(f"key {key!r}: {last!r} is not a UAV index")
            return KeyInfo(prefix, run, spec.kind, uav=int(last))
        if _ID.match(last):
            if spec.param == "process":
                return KeyInfo(prefix, run, spec.kind, process=last)
            return KeyInfo(prefix, run, spec.kind, target=last)
    if len(rest) == 3 and rest[0] == "alive" and _ID.match(rest[1]) and _ID.match(rest[2]):
        return KeyInfo(prefix, run, None, role=rest[1], ident=rest[2])
    raise ValueError(f"key {key!r} is not in the key space")


def kind_of_key(key: str, prefix: str = DEFAULT_PREFIX) -> Kind | None:
    """The kind carried on ``key``, or None (liveliness key, or not in the key space)."""
    try:
        return parse_key(key, prefix).kind
    except ValueError:
        return None
