"""The Zenoh key space: ``<prefix>/<run>/...`` (pure string functions).

=================================  ==============  =============================================
key (after ``<prefix>/<run>/``)    kind            published by
=================================  ==============  =============================================
``ul/tx/<uav>``                    UPLINK_TX       the agent hosting UAV <uav>
``ul/rx``                          BS_RX           the air (channel emulator), to the BS
``ul/radar``                       BS_RADAR_TX     the BS
``dl/tx``                          DL_TX           the BS
``dl/rx/<uav>``                    UAV_RX          the air, to the agent of UAV <uav>
``dl/echo``                        ECHO            the air, to the BS
``csi``                            CHANNEL_STATE   the air, to the BS
``pose/<uav>``                     POSE            the agent (ground truth)
``sense``                          SENSING         the BS
``diag/<process>``                 DIAG            process <process> (= the frame's sender)
``ctl/<target>``                   CONTROL         the launcher; target 'all', a role or a process
``log/<process>``                  LOG             process <process> (= the frame's sender)
``alive/<role>/<id>``              (liveliness)    every process: a Zenoh liveliness token
``start``                          (queryable)     the launcher: a get returns the run's START CONTROL
                                                   frame (t0, roster, the period ``k`` the run is at)
``ul/txb/<process>``               UPLINK_BATCH    agent process <process> (= the frame's sender)
``ul/rxb``                         BS_RX_BATCH     the air, to the BS
``dl/txb``                         DL_TX_BATCH     the BS
``dl/rxb/<process>``               UAV_RX_BATCH    the air, to agent process <process>
``poseb/<process>``                POSE_BATCH      agent process <process> (= the frame's sender)
=================================  ==============  =============================================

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


def key_for(frame, prefix: str = DEFAULT_PREFIX, target: str = "all") -> str:
    """The key a frame object is published on (CONTROL: ``ctl/<target>``)."""
    k, run = frame.KIND, frame.run
    if k == Kind.UPLINK_TX:
        return ul_tx(run, frame.uav, prefix)
    if k == Kind.BS_RX:
        return ul_rx(run, prefix)
    if k == Kind.BS_RADAR_TX:
        return ul_radar(run, prefix)
    if k == Kind.DL_TX:
        return dl_tx(run, prefix)
    if k == Kind.UAV_RX:
        return dl_rx(run, frame.uav, prefix)
    if k == Kind.ECHO:
        return dl_echo(run, prefix)
    if k == Kind.CHANNEL_STATE:
        return csi(run, prefix)
    if k == Kind.POSE:
        return pose(run, frame.uav, prefix)
    if k == Kind.SENSING:
        return sense(run, prefix)
    if k == Kind.DIAG:
        return diag(run, frame.sender, prefix)
    if k == Kind.CONTROL:
        return ctl(run, target, prefix)
    if k == Kind.LOG:
        return log(run, frame.sender, prefix)
    if k == Kind.UPLINK_BATCH:
        return ul_txb(run, frame.sender, prefix)
    if k == Kind.BS_RX_BATCH:
        return ul_rxb(run, prefix)
    if k == Kind.DL_TX_BATCH:
        return dl_txb(run, prefix)
    if k == Kind.UAV_RX_BATCH:
        return dl_rxb(run, frame.agent, prefix)
    if k == Kind.POSE_BATCH:
        return pose_batch(run, frame.sender, prefix)
    raise ValueError(f"no key for kind {k}")  # pragma: no cover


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


_FIXED: dict[tuple, Kind] = {("ul", "rx"): Kind.BS_RX, ("ul", "radar"): Kind.BS_RADAR_TX, ("dl", "tx"): Kind.DL_TX,
          ("dl", "echo"): Kind.ECHO, ("csi",): Kind.CHANNEL_STATE, ("sense",): Kind.SENSING,
          ("ul", "rxb"): Kind.BS_RX_BATCH, ("dl", "txb"): Kind.DL_TX_BATCH}
_SENDER_KEYS: dict[tuple, Kind] = {("ul", "txb"): Kind.UPLINK_BATCH, ("poseb",): Kind.POSE_BATCH}  # <process> = sender
_TARGET_KEYS: dict[tuple, Kind] = {("dl", "rxb"): Kind.UAV_RX_BATCH}                               # <process> = recipient
_UAV_KEYS: dict[tuple, Kind] = {("ul", "tx"): Kind.UPLINK_TX, ("dl", "rx"): Kind.UAV_RX, ("pose",): Kind.POSE}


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
    if rest in _FIXED:
        return KeyInfo(prefix, run, _FIXED[rest])
    if len(rest) >= 2 and rest[:-1] in _UAV_KEYS:
        if not _UAV.match(rest[-1]):
            raise ValueError(f"key {key!r}: {rest[-1]!r} is not a UAV index")
        return KeyInfo(prefix, run, _UAV_KEYS[rest[:-1]], uav=int(rest[-1]))
    if len(rest) >= 2 and rest[:-1] in _SENDER_KEYS and _ID.match(rest[-1]):
        return KeyInfo(prefix, run, _SENDER_KEYS[rest[:-1]], process=rest[-1])
    if len(rest) >= 2 and rest[:-1] in _TARGET_KEYS and _ID.match(rest[-1]):
        return KeyInfo(prefix, run, _TARGET_KEYS[rest[:-1]], target=rest[-1])
    if len(rest) == 2 and rest[0] in ("diag", "log") and _ID.match(rest[1]):
        return KeyInfo(prefix, run, Kind.DIAG if rest[0] == "diag" else Kind.LOG, process=rest[1])
    if len(rest) == 2 and rest[0] == "ctl" and _ID.match(rest[1]):
        return KeyInfo(prefix, run, Kind.CONTROL, target=rest[1])
    if len(rest) == 3 and rest[0] == "alive" and _ID.match(rest[1]) and _ID.match(rest[2]):
        return KeyInfo(prefix, run, None, role=rest[1], ident=rest[2])
    raise ValueError(f"key {key!r} is not in the key space")


def kind_of_key(key: str, prefix: str = DEFAULT_PREFIX) -> Kind | None:
    """The kind carried on ``key``, or None (liveliness key, or not in the key space)."""
    try:
        return parse_key(key, prefix).kind
    except ValueError:
        return None
