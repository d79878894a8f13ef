"""Clock offset of a role to the run's coordinator, NTP style, on the run's own keys.

The coordinator (``isac-ota run`` / ``isac-ota start``) answers queries on ``<prefix>/<run>/clock``
with its wall clock on receipt (t2) and on reply (t3).  A role sends a query at t1 and takes the reply
at t4; per round (RFC 5905's on-wire formulas)

    offset = ((t2 - t1) + (t3 - t4)) / 2      coordinator clock minus role clock
    delay  = (t4 - t1) - (t3 - t2)            round trip spent on the network

and keeps the round of least delay (its offset error is at most delay / 2 whatever the path's
asymmetry).  The role then reports its result to the coordinator (the payload of one last query),
keeps it for its final DIAG (``extra.clock``), and the coordinator refuses a real-time run when an
offset exceeds ``emulation.clock_offset_max_ms`` (``check``) or a role's scenario differs from its
own (its hash, ``scenario_sha``).
"""
from __future__ import annotations

import hashlib
import json
import logging
import threading
import time

log = logging.getLogger("isac_ota.clock")


def clock_key(run: str, prefix: str) -> str:
    from isac_ota.protocol import keys

    return f"{keys.root(run, prefix)}/clock"


def scenario_sha(scenario) -> str:
    """A short hash of the scenario every process of a run must share."""
    d = scenario.to_dict() if hasattr(scenario, "to_dict") else scenario
    d = json.loads(json.dumps(d, sort_keys=True))
    em = d.get("emulation", {})
    for k in list(em):   # where a host finds the router and its certificates may differ per host
        if k == "clock" or k.startswith(("zenoh_", "tls_")):
            em.pop(k)
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


class ClockService:
    """The coordinator's side: answers the time, collects the roles' reports {sender: report}."""

    def __init__(self, session, run: str, prefix: str, sha: str, clock=time.time_ns):
        self.reports: dict[str, dict] = {}
        self.rejected = 0
        self._clock = clock
        self._sha = sha
        self._lock = threading.Lock()
        self._q = session.declare_queryable(clock_key(run, prefix), self._on_query)

    def _on_query(self, query) -> None:
        t2 = self._clock()
        try:
            payload = query.payload
            if payload is not None:
                rep = json.loads(payload.to_bytes())
                if not isinstance(rep, dict) or not isinstance(rep.get("sender"), str):
                    raise ValueError("no sender")
                with self._lock:
                    self.reports[rep["sender"]] = rep
            query.reply(query.key_expr, json.dumps({"t2": t2, "t3": self._clock(), "sha": self._sha}).encode())
        except Exception as exc:   # a malformed report is counted, never raised into zenoh
            self.rejected += 1
            log.warning("clock query rejected: %s", exc)

    def close(self) -> None:
        try:
            self._q.undeclare()
        except Exception:
            pass


def measure(session, run: str, prefix: str, rounds: int = 8, timeout: float = 1.0, clock=time.time_ns):
    """The least-delay round of ``rounds`` (dict with offset_ms, delay_ms, rounds, sha) or None when the
    coordinator does not answer."""
    best = None
    n = 0
    key = clock_key(run, prefix)
    for _ in range(rounds):
        t1 = clock()
        for reply in session.get(key, timeout=timeout):
            t4 = clock()
            try:
                d = json.loads(reply.ok.payload.to_bytes())
                t2, t3 = int(d["t2"]), int(d["t3"])
            except Exception:
                continue
            n += 1
            delay = (t4 - t1) - (t3 - t2)
            offset = ((t2 - t1) + (t3 - t4)) / 2
            if best is None or delay < best[0]:
                best = (delay, offset, d.get("sha"))
            break
    if best is None:
        return None
    return {"offset_ms": best[1] / 1e6, "delay_ms": best[0] / 1e6, "rounds": n, "coordinator_sha": best[2]}


def report(session, run: str, prefix: str, sender: str, result: dict, sha: str, timeout: float = 1.0) -> None:
    payload = json.dumps({"sender": sender, "sha": sha, **result}).encode()
    for _ in session.get(clock_key(run, prefix), payload=payload, timeout=timeout):
        break


def sync_in_background(bus, sender: str, patience_s: float = 900.0) -> threading.Thread:
    """A role's measurement, off its loop: wait for the coordinator (the role may be up first), measure,
    report, keep the result in ``bus.clock``."""
    sha = scenario_sha(bus.scenario)

    def work():
        t_end = time.time() + patience_s
        while not bus.closed and time.time() < t_end:
            try:
                if measure(bus.session, bus.run, bus.prefix, rounds=1, timeout=0.5) is None:
                    time.sleep(0.5)
                    continue
                res = measure(bus.session, bus.run, bus.prefix)
                if res is None:
                    continue
                res["sha"] = sha
                bus.clock = res
                report(bus.session, bus.run, bus.prefix, sender, res, sha)
                log.info("%s: clock offset to the coordinator %.3f ms (delay %.3f ms)", sender,
                         res["offset_ms"], res["delay_ms"])
                return
            except Exception as exc:   # session closed under us, or a transient error
                if bus.closed:
                    return
                log.debug("clock sync: %s", exc)
                time.sleep(0.5)

    t = threading.Thread(target=work, name="clock-sync", daemon=True)
    t.start()
    return t


def check(reports: dict, expected, bound_ms: float, sha: str, realtime: bool) -> list[str]:
    """Why the run must not start (empty: it may).  A role on another scenario never may; in real
    time every role must have reported an offset within ``bound_ms``."""
    problems = []
    for s in sorted(expected):
        r = reports.get(s)
        if r is None:
            if realtime:
                problems.append(f"{s}: no clock offset measured (it cannot reach the coordinator's clock key)")
            continue
        if r.get("sha") != sha:
            problems.append(f"{s}: runs another scenario (hash {r.get('sha')} vs the coordinator's {sha}): "
                            "give every host the same scenario file and overrides")
        if realtime and abs(float(r.get("offset_ms", float("inf")))) > bound_ms:
            problems.append(f"{s}: clock offset {float(r['offset_ms']):+.3f} ms to the coordinator exceeds "
                            f"emulation.clock_offset_max_ms = {bound_ms:g} ms (round trip {float(r['delay_ms']):.3f} "
                            "ms): synchronise the hosts' clocks (chrony / PTP) or raise the bound")
    return problems
