"""`isac-ota analyze LOG.mcap [B.mcap ...]`: what happened in a run, from its MCAP log.

One streaming pass per log (``isac_ota.mcaplog.read.LogReader`` with a kind filter: POSE, SENSING, DIAG,
LOG; the bulky sample frames are never decoded) feeds ``RunAnalysis``, which aggregates per period
on the fly and keeps only bounded state:

* exact running statistics (means, totals, minima, the last totals of every process);
* the per-period mean state error in full up to ``FULL_CAP`` periods (beyond: decimated);
* every other time series as a ``Series``: at most ``cap`` buckets of (mean, min, max), the bucket
  width doubling whenever the cap is reached; paths as ``Trace`` (every stride-th point, stride
  doubling); MUSIC spectra as a decimated waterfall; medians / percentiles from a bounded sample
  (exact below ``SAMPLE_CAP`` values).

Outputs (``--out DIR``): ``summary.json``, PNG plots and ``report.html`` (self-contained: images
embedded as base64).  ``--json`` prints the summary on stdout: for one log the run's summary (the
keys of ``isac-ota run --json`` / ``simulate --json``: state_error, mean_abs_state_error,
final_state_error, sensing_error_ul_rad, sensing_error_dl_rad, min_sensing_snr_db, timings_ms,
lost_slots, deadline_misses, ...) plus analysis sections; for several, ``{"runs": [...]}``.
A damaged or truncated log is analysed up to the damage; stderr names the byte offset and the
summary's ``integrity`` section records it (exit 1).  Exit 2: a file that is not a readable MCAP.
"""
from __future__ import annotations

import json
import math
import os
import random
import sys
from collections import Counter

import numpy as np

from isac_ota.constants import NO_ESTIMATE
from isac_ota.summary import RunSummary, link_counts, print_summary
from isac_ota.protocol import FRAME_CLASSES, Kind, Phase

from .logmeta import damage, damage_message, json_default, read_run_config, scenario_from_dict, warn

FULL_CAP = 100_000        # periods of mean state error kept exactly
SAMPLE_CAP = 200_000      # values per percentile sample (exact below)
SERIES_CAP = 2_000        # buckets per time series
TRACE_CAP = 2_000         # points per UAV path
WATERFALL_ROWS = 400
WATERFALL_BINS = 512
LOG_LINES = 200           # warning/error lines kept
LAG = 3                   # a period's POSE frames are complete once period k + LAG is seen
KINDS = tuple(k for k, c in FRAME_CLASSES.items() if not c.SIGNAL_PATH)   # the run's record without its samples


def add_arguments(p) -> None:
    p.add_argument("logs", nargs="+", metavar="LOG.mcap", help="one log, or several to overlay")
    p.add_argument("--out", metavar="DIR", help="output directory (default: <first log>-analysis)")
    p.add_argument("--json", action="store_true", help="print the JSON summary on stdout")
    p.add_argument("--no-plots", action="store_true",
                   help="summary.json only, no PNG / HTML (with --json and no --out: nothing written, stdout only)")
    p.add_argument("--label", action="append", default=[],
                   help="short legend label per log, in order (repeatable; default: the file name)")
    p.add_argument("--skip-corrupt", action="store_true", help="skip damaged chunks and go on")
    p.add_argument("--foxglove", metavar="OUT.mcap",
                   help="also write a copy of the (first) log with Foxglove channels added (isac_ota.analysis.foxglove)")


# ------------------------------------------------------------------------------------------------
# bounded aggregates
# ------------------------------------------------------------------------------------------------

class Series:
    """Per-period values in at most ``cap`` buckets of (sum, count, min, max); width doubles when full."""

    def __init__(self, cap: int = SERIES_CAP):
        self.cap = cap
        self.width = 1
        self.b: dict[int, list] = {}

    def add(self, period: int, value: float) -> None:
        if not math.isfinite(value):
            return
        i = period // self.width
        e = self.b.get(i)
        if e is None:
            self.b[i] = [value, 1, value, value]
            if len(self.b) > self.cap:
                self._halve()
        else:
            e[0] += value
            e[1] += 1
            e[2] = min(e[2], value)
            e[3] = max(e[3], value)

    def _halve(self) -> None:
        self.width *= 2
        nb: dict[int, list] = {}
        for i, (s, c, lo, hi) in self.b.items():
            j = i // 2
            e = nb.get(j)
            if e is None:
                nb[j] = [s, c, lo, hi]
            else:
                e[0] += s
                e[1] += c
                e[2] = min(e[2], lo)
                e[3] = max(e[3], hi)
        self.b = nb

    def __len__(self) -> int:
        return len(self.b)

    def gapped(self):
        """``arrays()`` with a NaN row wherever buckets are missing (periods with no value, e.g. the
        BS's skipped real-time periods), so a line plot shows a gap instead of bridging it."""
        k, mean, lo, hi = self.arrays()
        if len(k) < 2:
            return k, mean, lo, hi
        idx = np.array(sorted(self.b))
        cut = np.nonzero(np.diff(idx) > 1)[0] + 1
        if not len(cut):
            return k, mean, lo, hi
        gap_k = (idx[cut] - 1) * self.width + (self.width - 1) / 2.0
        ins = lambda a, v: np.insert(a, cut, v)  # noqa: E731
        return ins(k, gap_k), ins(mean, np.nan), ins(lo, np.nan), ins(hi, np.nan)

    def arrays(self):
        """(period of bucket start + half width, mean, min, max) as numpy arrays."""
        idx = sorted(self.b)
        if not idx:
            z = np.zeros(0)
            return z, z, z, z
        v = np.array([self.b[i] for i in idx], float)
        k = np.array(idx, float) * self.width + (self.width - 1) / 2.0
        return k, v[:, 0] / v[:, 1], v[:, 2], v[:, 3]


class Trace:
    """Every ``stride``-th point of a path (x, y), keyed by period; the stride doubles when full."""

    def __init__(self, cap: int = TRACE_CAP):
        self.cap = cap
        self.stride = 1
        self.pts: dict[int, tuple] = {}

    def add(self, period: int, *xy) -> None:
        if period % self.stride:
            return
        self.pts[period] = xy
        if len(self.pts) > self.cap:
            self.stride *= 2
            self.pts = {k: v for k, v in self.pts.items() if k % self.stride == 0}

    def array(self) -> np.ndarray:
        return np.array([self.pts[k] for k in sorted(self.pts)], float) if self.pts else np.zeros((0, 4))


class Sample:
    """A bounded uniform sample for percentiles (exact while fewer than ``cap`` values)."""

    def __init__(self, cap: int = SAMPLE_CAP, seed: int = 0):
        self.cap, self.n, self.v = cap, 0, []
        self.rng = random.Random(seed)
        self.total = 0.0
        self.max = -math.inf
        self.min = math.inf

    def add(self, x: float) -> None:
        if not math.isfinite(x):
            return
        self.n += 1
        self.total += x
        self.max, self.min = max(self.max, x), min(self.min, x)
        if len(self.v) < self.cap:
            self.v.append(x)
        else:
            j = self.rng.randrange(self.n)
            if j < self.cap:
                self.v[j] = x

    def stats(self) -> dict | None:
        if not self.n:
            return None
        a = np.asarray(self.v)
        return {"n": self.n, "mean": self.total / self.n, "median": float(np.median(a)),
                "p99": float(np.percentile(a, 99)), "min": self.min, "max": self.max,
                "exact": self.n <= self.cap}


class Waterfall:
    """MUSIC spectra over time: rows kept every stride-th period, bins max-pooled to ``bins``."""

    def __init__(self, rows: int = WATERFALL_ROWS, bins: int = WATERFALL_BINS):
        self.rows_cap, self.bins = rows, bins
        self.stride = 1
        self.rows: dict[int, np.ndarray] = {}
        self.grid = (0.0, math.pi)

    def add(self, period: int, spectrum: np.ndarray, start: float, stop: float) -> None:
        if period % self.stride or spectrum is None or not len(spectrum):
            return
        s = np.asarray(spectrum, np.float32)
        if len(s) > self.bins:
            edges = np.linspace(0, len(s), self.bins + 1).astype(int)
            s = np.maximum.reduceat(s, edges[:-1])
        self.rows[period] = s
        self.grid = (start, stop)
        if len(self.rows) > self.rows_cap:
            self.stride *= 2
            self.rows = {k: v for k, v in self.rows.items() if k % self.stride == 0}

    def array(self):
        if not self.rows:
            return None, None
        ks = sorted(self.rows)
        width = min(len(self.rows[k]) for k in ks)
        return np.array(ks), np.stack([self.rows[k][:width] for k in ks])


# ------------------------------------------------------------------------------------------------
# one run
# ------------------------------------------------------------------------------------------------

class RunAnalysis:
    """Feed a log's messages in file order (``add``), then ``finish()`` and ``summary()``."""

    def __init__(self, scenario_dict: dict | None, label: str = ""):
        self.label = label
        self.scenario_dict = scenario_dict
        self.sc = None
        if scenario_dict is not None:
            try:
                self.sc = scenario_from_dict(scenario_dict)
            except Exception:  # a config of another version: analyse without it
                self.sc = None
        sc = self.sc
        self.K = sc.swarm.periods if sc else None
        self.N = sc.swarm.uavs if sc else None
        self.dt = sc.swarm.dt if sc else 1.0
        self.alpha_true = None
        if sc is not None:
            from isac_ota.math.channels import azimuth
            self.alpha_true = float(azimuth(np.asarray(sc.radar.object_position, float), sc.channel.bs_position)[0])
        self.gamma_snr_db = sc.downlink.gamma_snr_db if sc and sc.downlink.mode == "sca" else None
        # POSE
        self.open: dict[int, dict] = {}    # period -> {uav: (err, pos_err)}
        self.max_pose_k = -1
        self.err_full: dict[int, float] = {}
        self.err_full_ok = True
        self.err_series = Series()
        self.pos_err_series = Series()
        self.err_sum = 0.0
        self.err_n = 0
        self.err_last: tuple | None = None       # (period, value) of the last period < K
        self.uav_err: dict[int, Series] = {}
        self.uav_sum: dict[int, list] = {}       # uav -> [sum err, count, last err]
        self.paths: dict[int, Trace] = {}
        self.accel = Series()                    # |u| (m/s^2) over the UAVs, per period
        self.pose_periods = 0
        # commanded acceleration |u| (POSE k+1 carries the u applied over k -> k+1) vs achieved |dv/dt|
        self.acc_cmd = Series()
        self.acc_ach = Series()
        self._last_v: dict[int, tuple] = {}
        self.periods_full = 0     # periods < K with every UAV's POSE
        self.closed_partial: dict[int, set] = {}   # closed periods < K still missing a UAV's POSE: its UAVs
        self.diag_senders: set = set()
        self.final_error_after = None
        self.uavs_seen: set = set()
        # SENSING
        self.alpha_ul = Series()
        self.alpha_dl = Series()
        self.sense_snr = Series()
        self.err_ul = Sample()
        self.err_dl = Sample()
        self.snr_min = math.inf
        self.snr_all = Sample()
        self.wf_ul = Waterfall()
        self.wf_dl = Waterfall()
        self.sensing_periods = 0
        # DIAG
        self.bs_t = {n: Sample() for n in ("uplink", "sensing", "downlink", "bs_period")}
        self.bs_series = {n: Series() for n in ("uplink", "sensing", "downlink", "bs_period")}
        self.bs_snr = Series()
        self.bs_lost = Series()
        self.bs_miss = Series()
        self.bs_last = None
        self.bs_periods = 0
        self.bs_skipped = 0
        self.solver_status: Counter = Counter()
        self.air_ul_lost = Series()
        self.air_dl_lost = Series()
        self.agent_lat: dict[int, float] = {}     # period -> max latency (flushed into agent_lat_s)
        self.agent_lat_s = Sample()
        self.agent_lat_series = Series()
        self.agent_miss: dict[str, int] = {}
        self.agent_lost: dict[str, int] = {}
        self.agent_lost_series = Series()
        self.finals: dict[str, dict] = {}
        self.proc_timing: dict[str, dict[str, Sample]] = {}
        # transport and messages
        self.latency: dict[str, Sample] = {}
        self.kind_counts: Counter = Counter()
        self.log_counts: Counter = Counter()
        self.log_lines: list = []
        self.t_first = None
        self.t_last = None

    # -- input ------------------------------------------------------------------------------
    def add(self, m) -> None:
        f = m.frame
        if f is None:
            return
        kind = m.kind
        self.kind_counts[kind.name] += 1
        if self.t_first is None:
            self.t_first = m.log_time_ns
        self.t_last = m.log_time_ns
        lat = self.latency.get(kind.name)
        if lat is None:
            lat = self.latency[kind.name] = Sample(20_000)
        if f.t_send_ns:
            lat.add((m.log_time_ns - f.t_send_ns) / 1e6)
        if kind == Kind.POSE:
            self._pose(f)
        elif kind == Kind.POSE_BATCH:   # emulation.batch: the per-UAV POSEs in one frame
            for pf in f.poses():
                self._pose(pf)
        elif kind == Kind.SENSING:
            self._sensing(f)
        elif kind == Kind.DIAG:
            self._diag(f)
        elif kind == Kind.LOG:
            self.log_counts[(f.sender, f.level)] += 1
            if f.level >= 30 and len(self.log_lines) < LOG_LINES:
                self.log_lines.append({"period": f.period, "sender": f.sender, "level": f.level,
                                       "message": f.message[:500]})

    def _pose(self, f) -> None:
        k, n = f.period, f.uav
        if k <= self.max_pose_k - LAG - 1 and k not in self.open:
            part = self.closed_partial.get(k)
            if part is not None and 0 <= n and n not in part:
                # a POSE that came after its period was closed (a restarted agent's, in the log after
                # later periods of the others): the period is in the log with every POSE after all
                part.add(n)
                if self.N is not None and len(part) >= self.N:
                    del self.closed_partial[k]
                    self.periods_full += 1
            return  # very late (or a duplicate) of a closed period
        e = np.abs(np.asarray(f.state) - np.asarray(f.reference))
        per = self.open.setdefault(k, {})
        if n in per:
            return
        per[n] = (float(np.mean(e)), float(np.linalg.norm((np.asarray(f.state) - np.asarray(f.reference))[:3])), e)
        self.uavs_seen.add(n)
        v = np.asarray(f.state[3:6], float)
        prev = self._last_v.get(n)
        if prev is not None and prev[0] == k - 1 and f.control is not None:
            self.acc_cmd.add(k, float(np.linalg.norm(f.control)))
            self.acc_ach.add(k, float(np.linalg.norm(v - prev[1])) / self.dt)
        self._last_v[n] = (k, v)
        tr = self.paths.get(n)
        if tr is None:
            tr = self.paths[n] = Trace()
        tr.add(k, float(f.state[0]), float(f.state[1]), float(f.reference[0]), float(f.reference[1]))
        if f.control is not None and np.size(f.control) == 3:
            self.accel.add(k, float(np.linalg.norm(f.control)))
        if k > self.max_pose_k:
            self.max_pose_k = k
            for j in [j for j in self.open if j < k - LAG]:
                self._close_period(j)

    def _close_period(self, k: int) -> None:
        per = self.open.pop(k)
        if not per:
            return
        self.pose_periods += 1
        if self.N is not None and (self.K is None or k < self.K):
            if len(per) >= self.N:
                self.periods_full += 1
            else:
                self.closed_partial[k] = set(per)
        for n, (err, _, _) in per.items():
            s = self.uav_err.get(n)
            if s is None:
                s = self.uav_err[n] = Series()
            s.add(k, err)
            acc = self.uav_sum.setdefault(n, [0.0, 0, 0.0, -1])
            if self.K is None or k < self.K:
                acc[0] += err
                acc[1] += 1
                if k >= acc[3]:
                    acc[2], acc[3] = err, k
        mean = float(np.mean(np.stack([per[n][2] for n in sorted(per)])))  # as np.mean(|x - x_ref|) over (N, 6)
        pos = float(np.mean([v[1] for v in per.values()]))
        self.err_series.add(k, mean)
        self.pos_err_series.add(k, pos)
        if self.K is not None and k >= self.K:
            self.final_error_after = mean   # the final POSE (K): after the last control
            return
        self.err_sum += mean
        self.err_n += 1
        if self.err_last is None or k >= self.err_last[0]:
            self.err_last = (k, mean)
        if self.err_full_ok:
            self.err_full[k] = mean
            if len(self.err_full) > FULL_CAP:
                self.err_full_ok = False
                self.err_full = {}

    def _sensing(self, f) -> None:
        k = f.period
        self.sensing_periods += 1
        if f.alpha_ul >= 0:   # NO_ESTIMATE (-1): too few uplink slots received that period
            self.alpha_ul.add(k, f.alpha_ul)
            if self.alpha_true is not None:
                self.err_ul.add(abs(f.alpha_ul - self.alpha_true))
        if f.alpha_dl >= 0:
            self.alpha_dl.add(k, f.alpha_dl)
            if self.alpha_true is not None:
                self.err_dl.add(abs(f.alpha_dl - self.alpha_true))
        if f.snr_db != NO_ESTIMATE:
            self.sense_snr.add(k, f.snr_db)
            self.snr_min = min(self.snr_min, f.snr_db)
            self.snr_all.add(f.snr_db)
        if f.spectrum_ul is not None:
            self.wf_ul.add(k, f.spectrum_ul, f.grid_start, f.grid_stop)
        if f.spectrum_dl is not None:
            self.wf_dl.add(k, f.spectrum_dl, f.grid_start, f.grid_stop)

    def _diag(self, f) -> None:
        k, s = f.period, f.sender
        self.diag_senders.add(s)
        if f.extra.get("final"):
            self.finals[s] = f.extra
            return
        pt = self.proc_timing.setdefault(s, {})
        for name in ("t_uplink_ms", "t_sensing_ms", "t_solve_ms", "t_downlink_ms", "t_period_ms"):
            v = getattr(f, name)
            if v:
                smp = pt.get(name)
                if smp is None:
                    smp = pt[name] = Sample(50_000)
                smp.add(v)
        if s == "bs":
            self.bs_periods += 1
            self.bs_last = f
            self.bs_lost.add(k, f.lost_slots)
            self.bs_miss.add(k, float(f.deadline_miss))
            self.solver_status[f.solver_status or "?"] += 1
            if f.solver_status == "skipped":   # not run (real time, behind schedule): no SNR, no timings
                self.bs_skipped += 1
                return
            for name, v in (("uplink", f.t_uplink_ms), ("sensing", f.t_sensing_ms), ("downlink", f.t_solve_ms),
                            ("bs_period", f.t_period_ms)):
                self.bs_t[name].add(v)
                self.bs_series[name].add(k, v)
            if f.snr_db != NO_ESTIMATE:
                self.bs_snr.add(k, f.snr_db)
        elif s.startswith("agent"):
            if k in self.agent_lat:
                self.agent_lat[k] = max(self.agent_lat[k], f.t_period_ms)
            else:
                self.agent_lat[k] = f.t_period_ms
                for j in [j for j in self.agent_lat if j < k - LAG]:
                    self._close_agent(j)
            self.agent_miss[s] = f.deadline_misses_total
            self.agent_lost[s] = f.lost_slots_total
            self.agent_lost_series.add(k, f.lost_slots)
        elif s == "air" and f.phase_end is not None:   # logs from before the typed field: decode maps extra.phase
            if f.phase_end.phase == Phase.UL:
                self.air_ul_lost.add(k, f.lost_slots)
            elif f.phase_end.phase == Phase.DL:
                self.air_dl_lost.add(k, float(f.phase_end.dl_lost))

    def _close_agent(self, k: int) -> None:
        v = self.agent_lat.pop(k)
        self.agent_lat_s.add(v)
        self.agent_lat_series.add(k, v)

    def finish(self) -> None:
        for j in sorted(self.open):
            self._close_period(j)
        for j in sorted(self.agent_lat):
            self._close_agent(j)

    # -- output -----------------------------------------------------------------------------
    def t(self, k):
        return np.asarray(k, float) * self.dt

    def scenario_rows(self) -> list[tuple[str, str]]:
        """What a reader of a figure needs to know about the run (for the report)."""
        sc = self.sc
        if sc is None:
            return [("scenario", "not in the log")]
        em, dl = sc.emulation, sc.downlink
        loss = [f"{n} {v:g}" for n, v in (("UL slot", em.ul_loss), ("UL per UAV", em.ul_uav_loss),
                                          ("DL", em.dl_loss)) if v]
        lat = f"{em.latency_ms:g} ± {em.jitter_ms:g} ms" if em.latency_ms or em.jitter_ms else "none added"
        return [("clock", f"{em.clock}, dt = {1e3 * sc.swarm.dt:g} ms"),
                ("UAVs N", str(sc.swarm.uavs)),
                ("BS antennas", f"Nr = {sc.bs.antennas_rx}, Nt = {sc.bs.antennas_tx}"),
                ("controller", sc.controller.kind),
                ("vehicle", sc.vehicle.backend),
                ("downlink", f"{dl.mode}" + (f" ({dl.solver} solver)" if dl.mode == "sca" else "")),
                ("gamma_SNR", f"{dl.gamma_snr_db:g} dB" if dl.mode == "sca" else "- (ideal downlink)"),
                ("loss", (", ".join(loss) + f" ({em.loss_model})") if loss else "none"),
                ("channel emulator latency", lat),
                ("reference", sc.reference.kind),
                ("periods K", str(sc.swarm.periods)),
                ("seed", str(sc.seed))]

    def scenario_short(self) -> str:
        """One line for a figure caption: clock, N, antennas, downlink, gamma_SNR, loss."""
        sc = self.sc
        if sc is None:
            return ""
        em, dl = sc.emulation, sc.downlink
        loss = max(em.ul_loss, em.dl_loss, em.ul_uav_loss)
        return (f"{em.clock}, N = {sc.swarm.uavs}, Nr = Nt = {sc.bs.antennas_rx}, {sc.vehicle.backend} vehicle, "
                f"{dl.mode} downlink" + (f", γ_SNR = {dl.gamma_snr_db:g} dB" if dl.mode == "sca" else "")
                + (f", loss ≤ {loss:g}" if loss else ", no loss"))

    def summary(self) -> dict:
        return self.run_summary().to_dict()

    def run_summary(self) -> RunSummary:
        sc = self.sc
        lat = self.agent_lat_s.stats()
        rs = RunSummary(sc.controller.kind if sc else None, self.N if self.N is not None else len(self.uavs_seen),
                        sc.bs.antennas_rx if sc else None, self.err_n, label=self.label,
                        timings_ms={n: s.stats()["median"] for n, s in self.bs_t.items() if s.n},
                        links=link_counts(self.bs_last, self.agent_miss, self.agent_lost),
                        period_latency_ms_p50=lat["median"] if lat else None,
                        period_latency_ms_p99=lat["p99"] if lat else None)
        out = rs.extra
        if sc is not None:
            out["clock"] = sc.emulation.clock   # the printer words the latency by it
        if self.err_full_ok:
            rs.state_error = [self.err_full[k] for k in sorted(self.err_full)]
        else:
            k, mean, _, _ = self.err_series.arrays()
            out["state_error_decimated"] = {"period": k.tolist(), "mean": mean.tolist(),
                                            "bucket_periods": self.err_series.width}
        if self.err_n:
            rs.mean_abs_state_error = self.err_sum / self.err_n
            rs.final_state_error = self.err_last[1]
        if self.final_error_after is not None:
            out["state_error_after_last_period"] = self.final_error_after
        if self.err_ul.n:
            rs.sensing_error_ul_rad = self.err_ul.total / self.err_ul.n
        if self.err_dl.n:
            rs.sensing_error_dl_rad = self.err_dl.total / self.err_dl.n
        if self.snr_all.n:
            rs.min_sensing_snr_db = self.snr_min
        out["per_uav"] = {str(n): {"mean_abs_state_error": a[0] / a[1] if a[1] else None,
                                   "final_state_error": a[2] if a[3] >= 0 else None}
                          for n, a in sorted(self.uav_sum.items())}
        out["sensing"] = {"periods": self.sensing_periods, "alpha_true_rad": self.alpha_true,
                          "error_ul": self.err_ul.stats(), "error_dl": self.err_dl.stats(),
                          "snr_db": self.snr_all.stats(), "gamma_snr_db": self.gamma_snr_db,
                          "spectra": bool(self.wf_ul.rows or self.wf_dl.rows)}
        out["bs"] = {"periods": self.bs_periods, "skipped_periods": self.bs_skipped,
                     "solver_status": dict(self.solver_status),
                     "timings_ms": {n: s.stats() for n, s in self.bs_t.items() if s.n}}
        out["processes"] = {s: {n: v.stats() for n, v in d.items()} for s, d in sorted(self.proc_timing.items())}
        out["finals"] = {s: {k: v for k, v in e.items() if k in ("stats", "rejects_total", "errors", "stopped_by")}
                         for s, e in sorted(self.finals.items())}
        out["transport_latency_ms"] = {k: v.stats() for k, v in sorted(self.latency.items())}
        out["messages"] = dict(sorted(self.kind_counts.items()))
        out["logs"] = {"counts": {f"{s}/{lvl}": c for (s, lvl), c in sorted(self.log_counts.items())},
                       "warnings": self.log_lines}
        if self.t_first is not None:
            out["log_span_s"] = (self.t_last - self.t_first) / 1e9
        return rs


def completeness(ra: RunAnalysis, reader) -> dict:
    """Is the log a whole run?  Its footer, every period (against K) with every UAV's POSE and a BS
    DIAG, the final POSE (K), and the final DIAG of every process that reported.  ``complete`` is
    True only when nothing is missing: 'N periods, 0 lost' is then what the run was."""
    issues = []
    if not reader.complete:
        issues.append("no footer (the recorder did not close the file: killed, or its disk full)")
    K = ra.K
    if K is None:
        issues.append("no run_config: periods cannot be checked against K")
    else:
        if ra.periods_full < K:
            issues.append(f"{K - ra.periods_full} of {K} periods without every UAV's POSE")
        if ra.bs_periods < K:
            issues.append(f"{K - ra.bs_periods} of {K} periods without a BS DIAG")
        if ra.final_error_after is None:
            issues.append(f"no final POSE (period {K})")
    expect = {s for s in ra.diag_senders if s in ("air", "bs") or s.startswith("agent")}
    missing = sorted(expect - set(ra.finals))
    if missing:
        issues.append(f"no final DIAG from {', '.join(missing)} (stopped without closing)")
    return {"complete": not issues, "issues": issues, "periods_expected": K, "periods_full": ra.periods_full,
            "bs_periods": ra.bs_periods, "finals_missing": missing, "footer": bool(reader.complete)}


def analyze_log(path: str, label: str = "", skip_corrupt: bool = False):
    """(RunAnalysis, LogReader) of one log, in one streaming pass."""
    from isac_ota.mcaplog.read import LogReader

    cfg, _meta = read_run_config(path)
    ra = RunAnalysis(cfg, label or os.path.basename(path))
    prefix = ra.sc.emulation.prefix if ra.sc else None
    reader = LogReader(path, kinds=KINDS, skip_corrupt=skip_corrupt, prefix=prefix)
    for m in reader:
        ra.add(m)
    ra.finish()
    return ra, reader


def run(args) -> int:
    from isac_ota.mcaplog.read import LogError

    runs, summaries, damaged = [], [], False
    for i, path in enumerate(args.logs):
        label = args.label[i] if i < len(args.label) else os.path.splitext(os.path.basename(path))[0]
        try:
            ra, reader = analyze_log(path, label, args.skip_corrupt)
        except (LogError, OSError) as exc:
            print(f"isac-ota analyze: {path}: {exc}", file=sys.stderr)
            return 2
        msg = damage_message("isac-ota analyze", path, reader)
        warn(msg)
        damaged |= msg is not None
        s = ra.summary()
        s["log"] = path
        s["integrity"] = damage(reader)
        s["completeness"] = completeness(ra, reader)
        if not s["completeness"]["complete"]:
            warn(f"isac-ota analyze: {path}: incomplete run: " + "; ".join(s["completeness"]["issues"]))
            damaged = True
        runs.append(ra)
        summaries.append(s)
    doc = summaries[0] if len(summaries) == 1 else {"runs": summaries}
    # --json --no-plots (without --out) is a query: it writes nothing but stdout
    files = not (args.json and args.no_plots and not args.out)
    out_dir = args.out or (os.path.splitext(os.path.basename(args.logs[0]))[0] + "-analysis")
    if files:
        os.makedirs(out_dir, exist_ok=True)
        with open(os.path.join(out_dir, "summary.json"), "w") as fh:
            json.dump(doc, fh, indent=1, default=json_default)
    if not args.no_plots:
        from .report import write_report
        write_report(runs, summaries, out_dir)
    if args.foxglove:
        from .foxglove import convert
        n = convert(args.logs[0], args.foxglove)
        print(f"isac-ota analyze: wrote {args.foxglove} ({n} Foxglove messages added)", file=sys.stderr)
    if args.json:
        json.dump(doc, sys.stdout, default=json_default)
        sys.stdout.write("\n")
    else:
        for s in summaries:
            print_summary(s)
        if files:
            print(f"wrote {out_dir}/summary.json" + ("" if args.no_plots else f", {out_dir}/report.html"))
    return 1 if damaged else 0
