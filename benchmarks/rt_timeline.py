"""Per-period timeline of a real-time run from its MCAP log: where a 20 ms period's time goes.

    python benchmarks/rt_timeline.py RUN.mcap [--dt 0.02] [--skip 20]

For every recorded frame of period k: its send time (the frame's own ``t_send_ns``) and the recorder's
receive time (the MCAP log time), each minus the period's start ``t0 + k dt`` (t0 from the launcher's
CONTROL START), in ms; printed as p10 / p50 / p90 / max per (kind, sending role), in the order of the
period.  A frame of period k sent at +14 ms went out 14 ms after period k began (the schedule's
fractions are in isac_ota/config.py: rt_ul_close 0.45, rt_bs_deadline 0.55, rt_dl_deadline 0.85,
rt_apply 0.97 of dt).
"""
from __future__ import annotations

import argparse
from collections import defaultdict

import numpy as np

from isac_ota.config import EmulationConfig
from isac_ota.mcaplog.read import LogReader
from isac_ota.protocol.schema import Command, Kind


def role_of(sender: str) -> str:
    return sender.split("-")[0] if sender else "?"


def frame_times(path: str, dt: float = 0.02) -> list:
    """[(kind, role, period, send ms, recorder ms)] of every frame after the run's START, the times
    relative to its period's start t0 + k dt (read once; both tables below come from it)."""
    t0 = None
    out = []
    for m in LogReader(path):
        f = m.frame
        if f is None:
            continue
        if f.KIND == Kind.CONTROL and f.command == Command.START and f.config and "t0_ns" in f.config:
            t0 = int(f.config["t0_ns"])
            continue
        if t0 is None or f.KIND in (Kind.CONTROL, Kind.LOG):
            continue
        k = int(f.period)
        start = t0 + k * int(round(dt * 1e9))
        out.append((f.KIND.name, role_of(f.sender), k, (f.t_send_ns - start) / 1e6, (m.log_time_ns - start) / 1e6))
    return out


def timeline(rows: list, skip: int = 20) -> dict:
    """Per (kind, role): p10 / p50 / p90 / max of the send and recorder times of periods >= skip."""
    by: dict[tuple, list] = defaultdict(list)
    for kind, role, k, send, recv in rows:
        if k >= skip:
            by[(kind, role)].append((send, recv))
    out = {}
    for key, v in by.items():
        a = np.array(v)
        out[key] = {"n": len(a), "send": np.percentile(a[:, 0], [10, 50, 90, 100]),
                    "recv": np.percentile(a[:, 1], [10, 50, 90, 100])}
    return out


def chains(rows: list, skip: int = 20) -> dict:
    """Per period k >= skip, the first send time (ms after the period start) of each (kind, role) of period k."""
    per: dict[int, dict] = defaultdict(dict)
    for kind, role, k, send, _ in rows:
        d = per[k]
        if (kind, role) not in d or send < d[(kind, role)]:
            d[(kind, role)] = send
    return {k: v for k, v in per.items() if k >= skip}


HOPS = [  # (name, to, from...): the hop's time is t(to) - max(t(from)); POSE(k) comes from period k-1
    ("agent -> UPLINK (after period start)", ("UPLINK_BATCH", "agent"), ()),
    ("air: POSE(k) -> CHANNEL_STATE", ("CHANNEL_STATE", "air"), (("POSE_BATCH", "agent"),)),
    ("air: UL in -> BS_RX", ("BS_RX_BATCH", "air"), (("UPLINK_BATCH", "agent"), ("CHANNEL_STATE", "air"),
                                                     ("BS_RADAR_TX_BATCH", "bs"))),
    ("bs: BS_RX + CSI -> DL_TX", ("DL_TX_BATCH", "bs"), (("BS_RX_BATCH", "air"), ("CHANNEL_STATE", "air"))),
    ("air: DL_TX -> UAV_RX", ("UAV_RX_BATCH", "air"), (("DL_TX_BATCH", "bs"),)),
    ("agent: UAV_RX -> DIAG", ("DIAG", "agent"), (("UAV_RX_BATCH", "air"),)),
]


def hop_table(per: dict) -> list:
    out = []
    for name, to, frm in HOPS:
        vals = []
        for k, d in per.items():
            if to not in d or any(f not in d for f in frm):
                continue
            vals.append(d[to] - max([d[f] for f in frm], default=0.0))
        if vals:
            out.append((name, len(vals), np.percentile(vals, [10, 50, 90, 99])))
    return out


def print_hops(per: dict, dl_deadline_ms: float) -> None:
    print(f"\n{'hop':<40}{'n':>6}   p10 / p50 / p90 / p99 ms")
    for name, n, q in hop_table(per):
        print(f"{name:<40}{n:>6}   {q[0]:6.2f} {q[1]:6.2f} {q[2]:6.2f} {q[3]:6.2f}")
    late = [k for k, d in per.items() if d.get(("DL_TX_BATCH", "bs"), np.inf) > dl_deadline_ms]
    print(f"periods with DL_TX after {dl_deadline_ms:g} ms or none: {len(late)} of {len(per)}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("mcap")
    p.add_argument("--dt", type=float, default=0.02)
    p.add_argument("--skip", type=int, default=20, help="periods skipped at the start")
    a = p.parse_args(argv)
    rows = frame_times(a.mcap, a.dt)
    tl = timeline(rows, a.skip)
    print(f"{'kind':<20}{'role':<10}{'n':>7}   send p10/p50/p90/max ms     recorder p10/p50/p90/max ms")
    for (kind, role), r in sorted(tl.items(), key=lambda kv: kv[1]["send"][1]):
        s, v = r["send"], r["recv"]
        print(f"{kind:<20}{role:<10}{r['n']:>7}   {s[0]:6.2f} {s[1]:6.2f} {s[2]:6.2f} {s[3]:7.2f}"
              f"   {v[0]:6.2f} {v[1]:6.2f} {v[2]:6.2f} {v[3]:7.2f}")
    print_hops(chains(rows, a.skip), EmulationConfig().rt_dl_deadline * a.dt * 1e3)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
