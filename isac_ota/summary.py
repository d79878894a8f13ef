"""One run summary: the type every source of a run fills, and its one printer.

Three sources summarise a run: the offline simulator (``SimResult.summary``), the launcher's live
collector of POSE / SENSING / DIAG frames (``deploy.launch.Collector.summary``) and the analysis of a
recorded log (``isac_ota.analysis.analyze.RunAnalysis.summary``).  Each builds a ``RunSummary``; its
``to_dict()`` is what ``--json`` prints and ``print_summary`` what a person reads.  The keys a source
alone knows (the launcher's wall time and exit codes, the log's per-UAV table) travel in ``extra``
and are printed when present.

The parts the frame-fed sources compute alike live here once: the sensing error over the periods
that had an estimate (``sensing_error``) and the loss / deadline counts from the BS's last DIAG and
the agents' totals (``link_counts``).
"""
from __future__ import annotations

import math
import os
import sys
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, TextIO

from isac_ota.constants import NO_ESTIMATE


def has_estimate(alpha: float) -> bool:
    """An angle estimate that is one: not the library's nan nor SENSING's NO_ESTIMATE."""
    return math.isfinite(alpha) and alpha != NO_ESTIMATE


def sensing_error(estimates: Iterable[float], alpha_true: float) -> tuple[float | None, int]:
    """(mean |alpha - alpha_true| over the estimates that are one, or None; how many were none)."""
    err, missing = [], 0
    for a in estimates:
        if has_estimate(float(a)):
            err.append(abs(float(a) - alpha_true))
        else:
            missing += 1
    return (float(sum(err) / len(err)) if err else None), missing


def link_counts(last_bs_diag: Any, agent_miss: Mapping[str, int], agent_lost: Mapping[str, int]) -> dict:
    """Loss and deadline totals of a distributed run: the BS's from its last DIAG, the agents' from
    each agent process's latest totals (``deadline_misses_total`` / ``lost_slots_total``)."""
    bs_miss = int(last_bs_diag.deadline_misses_total) if last_bs_diag is not None else 0
    ag_miss = int(sum(agent_miss.values()))
    return {"lost_slots": int(last_bs_diag.lost_slots_total) if last_bs_diag is not None else 0,
            "deadline_misses": bs_miss + ag_miss, "deadline_misses_bs": bs_miss, "deadline_misses_agents": ag_miss,
            "dl_lost_samples": int(sum(agent_lost.values()))}


@dataclass
class RunSummary:
    """What a run gave, whichever process or file it comes from.  None: the source does not know it
    (then the key is left out of ``to_dict``); ``extra``: the source's own keys, after the common ones."""
    controller: str | None
    uavs: int
    antennas: int | None
    periods: int
    state_error: list[float] | None = None          # per period: mean over UAVs and entries of |x - x_ref|
    mean_abs_state_error: float | None = None
    final_state_error: float | None = None
    mean_abs_position_error_m: float | None = None  # the same mean, position entries only (m)
    mean_abs_velocity_error_mps: float | None = None  # and velocity entries only (m/s)
    sensing_error_ul_rad: float | None = None
    sensing_missing_ul: int | None = None           # periods without an uplink estimate (when any)
    sensing_error_dl_rad: float | None = None
    sensing_missing_dl: int | None = None
    min_sensing_snr_db: float | None = None
    dl_power_w_max: float | None = None
    timings_ms: dict[str, float] = field(default_factory=dict)   # BS stage medians
    links: dict[str, int] | None = None             # link_counts() of a distributed run
    period_latency_ms_p50: float | None = None
    period_latency_ms_p99: float | None = None
    label: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict:
        out: dict[str, Any] = {} if self.label is None else {"label": self.label}
        out.update({"controller": self.controller, "uavs": self.uavs, "antennas": self.antennas,
                    "periods": self.periods})
        for name in ("state_error", "mean_abs_state_error", "final_state_error", "mean_abs_position_error_m",
                     "mean_abs_velocity_error_mps", "sensing_error_ul_rad", "sensing_missing_ul",
                     "sensing_error_dl_rad", "sensing_missing_dl", "min_sensing_snr_db", "dl_power_w_max"):
            v = getattr(self, name)
            if v is not None:
                out[name] = v
        out["timings_ms"] = dict(self.timings_ms)
        if self.links is not None:
            out.update(self.links)
            out["period_latency_ms_p50"] = self.period_latency_ms_p50
            out["period_latency_ms_p99"] = self.period_latency_ms_p99
        out.update(self.extra)
        return out


def _num(v: Any, fmt: str) -> str:
    return "?" if v is None else format(v, fmt)


def summary_lines(s: Mapping[str, Any]) -> list[str]:
    """The summary as a person reads it (``RunSummary.to_dict()`` plus what its source added):
    a line per thing the run measured; what the source did not measure is not printed."""
    lines = []
    if s.get("label"):
        lines.append(f"{s['label']}:")
    if s.get("completeness") and not s["completeness"].get("complete", True):
        lines.append(f"INCOMPLETE run ({'; '.join(s['completeness']['issues'])})")
    head = f"controller {s['controller']}"
    if s["controller"] == "txpower-ota":
        head += "  (Tx-power OTA is a reconstruction, see docs/model.md)"
    if "clock" in s:
        head += f"  clock {s['clock']}"
    if s.get("run"):
        head += f"  run {s['run']}"
    lines.append(head)
    lines.append(f"uavs {s['uavs']}  antennas {s['antennas']}  periods {s['periods']}")
    # state_error: mean over UAVs and the 6 state entries of |x - x_ref| (3 positions in m and
    # 3 velocities in m/s averaged together), per period; split by unit on the next line
    lines.append(f"state error          mean {_num(s.get('mean_abs_state_error'), '.6g')}, "
                 f"final {_num(s.get('final_state_error'), '.6g')}  "
                 "(|x - x_ref| averaged over UAVs and the 6 state entries: m and m/s mixed)")
    if "mean_abs_position_error_m" in s:
        lines.append(f"  by unit            position {s['mean_abs_position_error_m']:.4g} m, "
                     f"velocity {s['mean_abs_velocity_error_mps']:.4g} m/s  (mean |x - x_ref| per entry)")
    for name, label in (("ul", "uplink sensing error"), ("dl", "downlink sensing error")):
        if f"sensing_error_{name}_rad" in s:
            missing = s.get(f"sensing_missing_{name}")
            lines.append(f"{label:<20} {s[f'sensing_error_{name}_rad']:.4g} rad"
                         + (f"  ({missing} periods without an estimate)" if missing else ""))
    if "min_sensing_snr_db" in s:
        lines.append(f"min sensing SNR      {s['min_sensing_snr_db']:.2f} dB")
    if s.get("dl_power_w_max") is not None:
        lines.append(f"max antenna power    {s['dl_power_w_max']:.4f} W  (largest expected per-antenna power of any "
                     "transmitted slot; the limit is P_BS)")
    if s.get("timings_ms"):
        lines.append("BS median ms         " + ", ".join(f"{k} {v:.3f}" for k, v in s["timings_ms"].items()))
    if "lost_slots" in s:
        lines.append(f"lost uplink slots    {s['lost_slots']}   lost downlink samples {s['dl_lost_samples']}")
        air_missing = (s.get("air") or {}).get("ul_missing")
        if air_missing:   # lockstep waits its phase timeout for a missing agent, then closes without it
            lines.append(f"missing uplinks      {air_missing} UAV uplink samples the channel emulator closed its slots without "
                         "(an agent it waited out)")
        lines.append(f"deadline misses      {s['deadline_misses']} (bs {s['deadline_misses_bs']}, "
                     f"agents {s['deadline_misses_agents']})")
    if s.get("frames_unhandled"):
        lines.append(f"frames unhandled     {s['frames_unhandled']} (received but never handled: {s.get('frames')})")
    if s.get("downlink_time_limited"):
        lines.append(f"downlink time-limited {s['downlink_time_limited']} periods "
                     "(the solver's deadline: best feasible point sent)")
    if "platform_stalls" in s:
        ps = s["platform_stalls"]
        lines.append(f"platform stalls      {ps['stalls_gt5ms']} > 5 ms, {ps['stalls_gt20ms']} > 20 ms "
                     f"(worst {ps['worst_ms']} ms)")
        own = (f"; {s['deadline_misses_bs_explained_stalls_only'] - s['deadline_misses_bs_explained']} more "
               f"coincide with a stall while the run itself kept >= {100 * s['run_busy_limit']:.0f} % of the cores "
               "busy (its own load, not the platform)") if s.get("run_busy_limit") else ""
        lines.append(f"  BS misses          {s['deadline_misses_bs']}: {len(s['deadline_miss_periods_bs_unexplained'])} "
                     f"not explained, {s['deadline_misses_bs_explained']} explained by platform stalls{own}")
        if s.get("cpu_ms_per_period"):
            lines.append("  CPU ms per period  " + ", ".join(f"{k} {v:.2f}" for k, v in s["cpu_ms_per_period"].items())
                         + f"  (the run used {100 * s['run_cpu_share']:.0f} % of {os.cpu_count()} cores)")
    if s.get("period_latency_ms_p50") is not None:
        if s.get("clock") == "realtime":
            what = "period start to control applied at the agents"
        else:   # lockstep: no schedule, the figure is how fast the processes go round
            what = "lockstep: uplink sent to control applied, as fast as the processes go; not a deadline figure"
        lines.append(f"period latency       p50 {s['period_latency_ms_p50']:.2f} ms  "
                     f"p99 {s['period_latency_ms_p99']:.2f} ms  ({what})")
    if "wall_s" in s:
        lines.append(f"wall time            {s['wall_s']:.2f} s  ({s['periods'] / max(s['wall_s'], 1e-9):.1f} periods/s)")
    if "vehicle" in s:
        lines.append(f"vehicles             {s.get('vehicle')}  events {s.get('vehicle_events') or 'none'}"
                     + (f"  gone at the end: {s['uavs_gone']}" if s.get("uavs_gone") else ""))
    if s.get("clipped_commands_total"):
        worst = max(s["clipped_commands"].items(), key=lambda kv: kv[1])
        lines.append(f"clipped commands     {s['clipped_commands_total']} of {s['uavs'] * s['periods']} (to the "
                     f"vehicles' achievable acceleration / speed; most: UAV {worst[0]} {worst[1]})")
    bad = {k: v for k, v in (s.get("exit_codes") or {}).items() if v != 0}
    if bad:
        lines.append(f"exit codes           {bad} (non-zero; the others exited 0)")
    if s.get("mcap"):
        lines.append(f"mcap                 {s['mcap']}")
        lines.append(f"next                 isac-ota analyze {s['mcap']}   (plots, HTML report)")
        if s.get("foxglove"):
            lines.append(f"                     or open {s['mcap']} in Foxglove (scene on /foxglove/swarm)")
        else:
            lines.append(f"                     or isac-ota analyze {s['mcap']} --no-plots --foxglove FOX.mcap, "
                         "then open FOX.mcap in Foxglove")
    return lines


def print_summary(s: Mapping[str, Any], file: TextIO | None = None) -> None:
    """Print ``summary_lines(s)``: the one printer of simulate, run, start and analyze."""
    out = sys.stdout if file is None else file
    for line in summary_lines(s):
        print(line, file=out)
