"""Counting (and logging the first few) rejected frames."""
from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from typing import Any

from .frames import Dims, Frame, FrameError, decode
from .schema import Kind

_log = logging.getLogger("isac_ota.protocol")


def _kind_name(kind) -> str:
    if kind is None:
        return "unknown"
    try:
        return Kind(kind).name
    except ValueError:
        return str(kind)


class RejectCounter:
    """Thread-safe counts of rejected frames by (kind, reason).

    ``decode(key, data)`` is the usual entry point: it returns the frame, or None after counting
    the reject. The first ``log_first`` rejects are logged at WARNING as they happen (kind, reason,
    key, detail) and kept in ``samples``; later ones only count. ``log_summary()`` logs the totals.
    """

    def __init__(self, name: str = "", *, log_first: int = 5, logger: logging.Logger | None = None):
        self.name = name
        self.log_first = log_first
        self.logger = logger or _log
        self._lock = threading.Lock()
        self._counts: Counter = Counter()
        self.samples: list[dict[str, Any]] = []

    def reject(self, kind, reason: str, key: str | None = None, detail: str = "") -> None:
        """Count one reject (kind may be None when it is unknown)."""
        kname = _kind_name(kind)
        with self._lock:
            self._counts[(kname, reason)] += 1
            first = len(self.samples) < self.log_first
            if first:
                self.samples.append({"kind": kname, "reason": reason, "key": key, "detail": detail,
                                     "time_ns": time.time_ns()})
        if first:
            self.logger.warning("%sreject %s/%s on %s: %s", f"{self.name}: " if self.name else "",
                                kname, reason, key, detail)

    def count_error(self, exc: FrameError, key: str | None = None) -> None:
        self.reject(exc.kind, exc.reason, key, exc.detail)

    def decode(self, kind_or_key, data, *, dims: Dims | None = None, prefix: str | None = None,
               key: str | None = None) -> Frame | None:
        """``frames.decode``, counting a FrameError instead of raising it (returns None)."""
        try:
            return decode(kind_or_key, data, dims=dims, prefix=prefix)
        except FrameError as exc:
            self.count_error(exc, key or (kind_or_key if isinstance(kind_or_key, str) else None))
            return None

    # -- reading the counts ------------------------------------------------------------------------
    @property
    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())

    def count(self, kind=None, reason: str | None = None) -> int:
        """Rejects matching kind (Kind / name / None = any) and reason (None = any)."""
        kname = None if kind is None else _kind_name(kind)
        with self._lock:
            return sum(n for (k, r), n in self._counts.items()
                       if (kname is None or k == kname) and (reason is None or r == reason))

    def as_dict(self) -> dict[str, dict[str, int]]:
        """{kind name: {reason: count}}, a JSON-ready snapshot."""
        out: dict[str, dict[str, int]] = {}
        with self._lock:
            for (k, r), n in sorted(self._counts.items()):
                out.setdefault(k, {})[r] = n
        return out

    def by_reason(self) -> dict[str, int]:
        out: Counter = Counter()
        with self._lock:
            for (_k, r), n in self._counts.items():
                out[r] += n
        return dict(out)

    def log_samples(self, logger: logging.Logger | None = None, level: int = logging.WARNING) -> None:
        """Log the first few rejects kept in ``samples``."""
        lg = logger or self.logger
        for s in list(self.samples):
            lg.log(level, "reject %s/%s on %s: %s", s["kind"], s["reason"], s["key"], s["detail"])

    def log_summary(self, logger: logging.Logger | None = None, level: int = logging.INFO) -> None:
        lg = logger or self.logger
        total = self.total
        if total:
            lg.log(level, "%s%d frame(s) rejected: %s", f"{self.name}: " if self.name else "",
                   total, self.as_dict())

    def __repr__(self) -> str:
        return f"RejectCounter({self.name!r}, total={self.total}, {self.as_dict()})"
