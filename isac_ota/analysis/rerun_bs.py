"""`isac-ota rerun-bs LOG.mcap`: the BS algorithm re-run offline on a log's recorded inputs.

The BS's inputs are in the log: per period k the CHANNEL_STATE (k), the BS_RX slots (k, 0..5) that
reached it, the downlink echoes ECHO (k, 0..2), in period order.  They are fed to
``isac_ota.controller.BSController`` exactly as the BS process (``bs_controller.core.BSCore``)
does: missing uplink slots go to the ``received`` mask, a period without CHANNEL_STATE reuses the
previous one (skipped when there is none), a failing downlink solve is a period without DL_TX,
the warm start and the lost-slot memory carry over from period to period.  The outputs are
compared with the recorded ones: the DL_TX samples and receive scaling a of every slot, the
SENSING estimates (alpha_ul, alpha_dl, snr_db).

* Same configuration (the log's ``run_config``): a lockstep log must reproduce bit-identically
  (exit 0; any difference -> exit 1 with the first divergence).
* Changed configuration (``--config FILE`` replaces the scenario, ``--set key=value`` overrides):
  the changed BS runs on the same inputs (open loop: the recorded channels and received slots do
  not react to it); the report gives the first divergence (period, slot, field, max |diff|) and a
  comparison summary (per field max/mean differences, sensing errors, SNR, solve times, the control
  the UAVs would receive).  Antenna counts can only shrink: the BS then uses the first M antennas of
  the recorded array (a sub-array of the same ULA).  The downlink echo of a changed BS is emulated
  from the recorded G with the scenario's echo noise (``--echo``).

Reading is streaming: a period is processed once the log has moved ``LAG`` periods past it, so
memory stays bounded for any log length.  A damaged or truncated log is re-run up to the damage
(stderr names the offset; exit 1).
"""
from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from isac_ota.constants import DL_SLOTS, NO_ESTIMATE, UL_SLOTS
from isac_ota.period import bs_period, sense_echo, sensing_value, uplink_slots
from isac_ota.protocol import DlTx, Kind

from .logmeta import (damage, damage_message, json_default, load_config_file, parse_sets, read_run_config,
                      scenario_from_dict, warn)

LAG = 4  # periods: inputs of period k are complete once frames of period k + LAG are seen
UL, DL = UL_SLOTS, DL_SLOTS
FIELDS = ("dl_samples", "a", "alpha_ul", "alpha_dl", "snr_db", "control")


@dataclass
class _Period:
    k: int
    csi: object = None
    rx: dict = field(default_factory=dict)        # slot -> (samples, log_time)
    echo: dict = field(default_factory=dict)      # slot -> samples
    dl: dict = field(default_factory=dict)        # slot -> DlTx
    sensing: object = None
    diag: object = None                            # the BS's DIAG of the period


def _keep_batch_rx(p: _Period, f, t_ns: int) -> None:   # emulation.batch: the delivered slots in one frame
    for j, t in enumerate(f.slots.tolist()):
        p.rx.setdefault(t, (f.samples[:, j], t_ns))


def _keep_batch_dl(p: _Period, f, t_ns: int) -> None:   # as the 3 DL_TX frames it replaces
    for t in range(f.samples.shape[1]):
        p.dl.setdefault(t, DlTx(f.run, f.period, t, f.sender, f.t_send_ns, f.samples[:, t], complex(f.scale[t]),
                                seq=f.seq))


# what rerun-bs reads from the log and where it keeps it: the BS's inputs and its recorded outputs (the
# reader decodes these kinds only)
_KEEP = {
    Kind.CHANNEL_STATE: lambda p, f, t_ns: setattr(p, "csi", f),
    Kind.BS_RX: lambda p, f, t_ns: p.rx.setdefault(f.slot, (f.samples, t_ns)),
    Kind.BS_RX_BATCH: _keep_batch_rx,
    Kind.ECHO: lambda p, f, t_ns: p.echo.setdefault(f.slot, f.samples),
    Kind.DL_TX: lambda p, f, t_ns: p.dl.setdefault(f.slot, f),
    Kind.DL_TX_BATCH: _keep_batch_dl,
    Kind.SENSING: lambda p, f, t_ns: setattr(p, "sensing", f),
    Kind.DIAG: lambda p, f, t_ns: setattr(p, "diag", f),
}
KINDS = tuple(_KEEP)


def add_arguments(p) -> None:
    p.add_argument("log", metavar="LOG.mcap", help="the log whose BS inputs are re-run")
    p.add_argument("--config", metavar="FILE", help="scenario TOML/JSON replacing the log's run_config")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario field, e.g. --set downlink.gamma_snr_db=30 or a list "
                        "--set radar.object_position=[10,12,1] (repeatable)")
    p.add_argument("--echo", choices=("auto", "recorded", "emulated"), default="auto",
                   help="downlink echo for sensing: the recorded one, or emulated from G for the changed "
                        "BS's transmission (auto: recorded iff the configuration is unchanged)")
    p.add_argument("--tol", type=float, default=0.0, help="a difference above this is a divergence (0: exact)")
    p.add_argument("--bs-sender", default="bs", help="sender id of the BS process")
    p.add_argument("--periods", type=int, default=None, metavar="K", help="stop after K periods")
    p.add_argument("--skip-corrupt", action="store_true", help="skip damaged chunks and go on")
    p.add_argument("--json", action="store_true", help="print the report as one JSON object")


class OfflineBS:
    """BSCore's period logic over BSController, without time: feed a period's inputs, get its outputs."""

    def __init__(self, scenario, n_uavs: int, nr_rec: int | None = None, nt_rec: int | None = None,
                 echo_mode: str = "recorded"):
        from isac_ota import controller as ctl

        self.ctl = ctl
        self.sc = scenario
        self.N = n_uavs
        self.bs = ctl.BSController(scenario, n_uavs)
        self.gamma = ctl.run_gamma(scenario)
        self.beta, self.alpha = ctl.object_geometry(scenario)
        self.nr, self.nt = scenario.bs.antennas_rx, scenario.bs.antennas_tx
        self.nr_rec, self.nt_rec = nr_rec, nt_rec
        self.echo_mode = echo_mode
        self.ideal = scenario.downlink.mode == "ideal"
        self.prev_csi = None
        self.solve_ms: list[float] = []

    def _csi(self, f):
        from isac_ota.math.channels import Channels

        nr, nt = self.nr, self.nt
        return Channels(f.h_ul[:nr], f.h_dl[:, :nt], f.g[:nr, :nt], self.beta, self.alpha)

    def period(self, p: _Period, lost_hint: int | None = None) -> dict:
        """The BS's outputs for period p: {'status', 'dl': [(samples, a)] or None, 'sensing': (ul, dl, snr)}."""
        ctl = self.ctl
        csi = self._csi(p.csi) if p.csi is not None else self.prev_csi
        if csi is None:
            return {"status": "skipped", "dl": None, "sensing": None}
        self.prev_csi = csi
        slots = dict(p.rx)
        missing = UL - len(slots)
        if lost_hint is not None and lost_hint > missing and slots:
            # realtime logs: the recorder heard slots the BS had given up on; drop the latest ones
            for t in sorted(slots, key=lambda t: slots[t][1])[-(lost_hint - missing):]:
                del slots[t]
        R, received = uplink_slots({t: s for t, (s, _) in slots.items()}, self.nr)
        bp = bs_period(self.bs, p.k, csi, R, received, self.gamma)   # the one BS period (isac_ota/period.py)
        up, down = bp.up, bp.down
        if down is None:
            return {"status": "failed", "dl": None, "sensing": None, "reason": str(bp.error)[:200],
                    "lost_slots": up.lost_slots}
        self.solve_ms.append(down.t_solve_ms)
        dl = [(down.zeta[:, t], complex(down.scale[t])) for t in range(DL)]
        snr = sensing_value(bp.snr_db)
        status = bp.solver()[0]
        alpha_ul = sensing_value(up.alpha_ul)  # nan: too few slots
        if self.ideal:
            sensing = (alpha_ul, NO_ESTIMATE, NO_ESTIMATE)
        else:
            if self.echo_mode == "recorded":
                res = sense_echo(self.bs, p.echo, self.nr)
            else:
                en = ctl.echo_noise(self.sc, p.k)
                res = sense_echo(self.bs, np.column_stack([ctl.air_echo_slot(csi.G, down.zeta[:, t], en[:, t])
                                                           for t in range(DL)]))
            alpha_dl = NO_ESTIMATE if res is None else float(res.alpha)
            sensing = (alpha_ul, alpha_dl, snr)
        return {"status": status, "dl": dl, "sensing": sensing, "lost_slots": up.lost_slots,
                "u": np.asarray(up.u, float)}


def effective_control(p_csi, dl, ideal: bool, nt: int | None = None) -> np.ndarray | None:
    """(N, 3) noise-free control the UAVs would apply, Re{a H_dl zeta[t]} (ideal: zeta itself)."""
    if not dl:
        return None
    zeta = np.column_stack([np.asarray(s, np.complex128) for s, _ in dl])
    a = np.array([scale for _, scale in dl], complex)  # per-slot UAV scaling
    if ideal:
        return np.real(zeta)
    if p_csi is None:
        return None
    H = np.asarray(p_csi.h_dl, np.complex128)
    H = H[:, :zeta.shape[0]] if nt is None else H[:, :nt]
    return np.real(a * (H @ zeta))


class Comparison:
    """Running comparison of recorded vs re-run outputs (bounded memory)."""

    def __init__(self, tol: float, alpha_true: float):
        self.tol = tol
        self.alpha_true = alpha_true
        self.first: dict | None = None
        self.periods = 0
        self.compared = {f: 0 for f in FIELDS}
        self.differ = {f: 0 for f in FIELDS}
        self.max_diff = {f: 0.0 for f in FIELDS}
        self.sum_diff = {f: 0.0 for f in FIELDS}
        self.bit_identical = True
        self.unverified = 0            # periods without a recorded output to compare
        self.status_rec: dict = {}
        self.status_new: dict = {}
        self.err = {"recorded": {"ul": [], "dl": []}, "rerun": {"ul": [], "dl": []}}
        self.snr = {"recorded": [], "rerun": []}
        self.solve_rec: list[float] = []
        self.inferred = 0

    def _note(self, k, slot, fld, diff, exact):
        self.compared[fld] += 1
        self.sum_diff[fld] += diff
        if diff > self.max_diff[fld]:
            self.max_diff[fld] = diff
        if not exact:
            self.bit_identical = False
        if diff > self.tol or (self.tol == 0 and not exact):
            self.differ[fld] += 1
            if self.first is None:
                self.first = {"period": k, "slot": slot, "field": fld, "max_abs_diff": diff}

    @staticmethod
    def _add(bucket: list, v: float):
        if len(bucket) < 200_000:
            bucket.append(v)

    def period(self, p: _Period, out: dict, ideal: bool, nt_new: int | None) -> None:
        self.periods += 1
        st_new = out["status"]
        self.status_new[st_new] = self.status_new.get(st_new, 0) + 1
        if p.diag is not None:
            st = p.diag.solver_status or "?"
            self.status_rec[st] = self.status_rec.get(st, 0) + 1
            if p.diag.t_solve_ms:
                self._add(self.solve_rec, p.diag.t_solve_ms)
        rec_dl = [(p.dl[t].samples, p.dl[t].a) for t in sorted(p.dl)]
        new_dl = out["dl"]
        if not rec_dl and new_dl is None:
            if p.diag is None and p.sensing is None:
                self.unverified += 1
            return
        if not rec_dl and p.diag is None:
            self.unverified += 1   # the BS's output of this period is not in the log (cut, or lost)
        elif bool(rec_dl) != (new_dl is not None):
            self._note(p.k, 0, "dl_samples", math.inf, False)
        else:
            for t, dl in sorted(p.dl.items()):
                s_new, a_new = new_dl[t]
                s_new = np.asarray(s_new).astype(np.complex64)
                s_rec = np.asarray(dl.samples)
                if s_rec.shape == s_new.shape:
                    exact = s_rec.astype(np.complex64).tobytes() == s_new.tobytes()
                    d = float(np.max(np.abs(s_rec.astype(np.complex128) - s_new))) if s_rec.size else 0.0
                    self._note(p.k, t, "dl_samples", d, exact)
                a_rec = complex(dl.a)
                self._note(p.k, t, "a", abs(a_rec - a_new), a_rec == a_new)
            u_rec = effective_control(p.csi, rec_dl, ideal)
            u_new = effective_control(p.csi, new_dl, ideal, nt_new)
            if u_rec is not None and u_new is not None and u_rec.shape == u_new.shape:
                d = float(np.max(np.abs(u_rec - u_new)))
                self._note(p.k, None, "control", d, bool(np.array_equal(u_rec, u_new)))
        if p.sensing is not None and out["sensing"] is not None:
            rec = (p.sensing.alpha_ul, p.sensing.alpha_dl, p.sensing.snr_db)
            for fld, r, n in zip(("alpha_ul", "alpha_dl", "snr_db"), rec, out["sensing"]):
                self._note(p.k, None, fld, abs(r - n), r == n)
            for who, (aul, adl, snr) in (("recorded", rec), ("rerun", out["sensing"])):
                if aul >= 0:
                    self._add(self.err[who]["ul"], abs(aul - self.alpha_true))
                if adl >= 0:
                    self._add(self.err[who]["dl"], abs(adl - self.alpha_true))
                if snr != NO_ESTIMATE:
                    self._add(self.snr[who], snr)
        elif (p.sensing is None) != (out["sensing"] is None) and p.sensing is not None:
            self._note(p.k, None, "alpha_ul", math.inf, False)

    def summary(self, solve_new: list[float]) -> dict:
        def stats(v):
            return {"mean": float(np.mean(v)), "max": float(np.max(v))} if v else None

        fields = {}
        for f in FIELDS:
            if self.compared[f]:
                fields[f] = {"compared": self.compared[f], "differ": self.differ[f],
                             "max_abs_diff": _finite(self.max_diff[f]),
                             "mean_abs_diff": _finite(self.sum_diff[f] / self.compared[f])}
        out = {"periods": self.periods, "unverified_periods": self.unverified, "fields": fields,
               "bit_identical": bool(self.bit_identical and any(self.compared.values())),
               "first_divergence": self.first, "solver_status": {"recorded": self.status_rec, "rerun": self.status_new},
               "inferred_input_periods": self.inferred}
        for who in ("recorded", "rerun"):
            out[who] = {"sensing_error_ul_rad": stats(self.err[who]["ul"]),
                        "sensing_error_dl_rad": stats(self.err[who]["dl"]),
                        "snr_db": ({"min": float(np.min(self.snr[who])), "mean": float(np.mean(self.snr[who]))}
                                   if self.snr[who] else None)}
        out["recorded"]["solve_ms_median"] = float(np.median(self.solve_rec)) if self.solve_rec else None
        out["rerun"]["solve_ms_median"] = float(np.median(solve_new)) if solve_new else None
        return out


def _finite(v: float):
    return v if math.isfinite(v) else None


def rerun(path: str, overrides: dict | None = None, config: dict | None = None, *, echo: str = "auto",
          tol: float = 0.0, bs_sender: str = "bs", periods: int | None = None, skip_corrupt: bool = False,
          progress: bool = False) -> dict:
    """Re-run the BS on the log's inputs; returns the report (see the module doc)."""
    from isac_ota.mcaplog.read import LogReader

    rec_dict, _ = read_run_config(path)
    if rec_dict is None and config is None:
        raise ValueError(f"{path}: the log has no run_config metadata; pass --config")
    recorded = scenario_from_dict(rec_dict) if rec_dict is not None else None
    new = scenario_from_dict(config if config is not None else rec_dict, overrides)
    base = recorded or new
    changes = _diff(recorded.to_dict(), new.to_dict()) if recorded is not None else {}
    # transport and vehicle settings do not reach the BS algorithm re-run here
    changes = {k: v for k, v in changes.items() if not k.startswith(("emulation.", "vehicle."))}
    changed = recorded is None or bool(changes)
    if new.swarm.uavs != base.swarm.uavs:
        raise ValueError("swarm.uavs cannot change: the recorded inputs are of "
                         f"{base.swarm.uavs} UAVs")
    for name, nrec in (("antennas_rx", base.bs.antennas_rx), ("antennas_tx", base.bs.antennas_tx)):
        if getattr(new.bs, name) > nrec:
            raise ValueError(f"bs.{name} = {getattr(new.bs, name)} > the recorded {nrec}: offline, the array "
                             "can only shrink (the first M antennas of the recorded ULA)")
    echo_mode = echo if echo != "auto" else ("emulated" if changed else "recorded")
    ideal = new.downlink.mode == "ideal"
    obs = OfflineBS(new, new.swarm.uavs, echo_mode=echo_mode)
    cmp = Comparison(tol, obs.alpha)
    reader = LogReader(path, kinds=KINDS, skip_corrupt=skip_corrupt, prefix=base.emulation.prefix)
    pending: dict[int, _Period] = {}
    next_k = 0
    max_seen = -1
    t0 = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=periods or base.swarm.periods, desc="rerun-bs", unit="period", file=sys.stderr, leave=False)

    def run_period(k):
        p = pending.pop(k, None) or _Period(k)
        hint = None
        if p.diag is not None and p.diag.solver_status not in ("skipped",):
            hint = int(p.diag.lost_slots)
            if hint > UL - len(p.rx):
                cmp.inferred += 1
        out = obs.period(p, hint)
        cmp.period(p, out, ideal, new.bs.antennas_tx)
        if bar is not None:
            bar.update(1)

    stop = False
    for m in reader:
        f = m.frame
        if f is None:
            continue
        k = f.period
        kind = m.kind
        if kind == Kind.DIAG and (f.sender != bs_sender or f.extra.get("final")):
            continue
        if kind == Kind.SENSING and f.sender != bs_sender:
            continue
        if k < next_k:
            continue  # a frame for a period already re-run (very late in a realtime log)
        if periods is not None and k >= periods:
            if k >= periods + LAG:
                stop = True
            if stop:
                break
            continue
        p = pending.get(k)
        if p is None:
            p = pending[k] = _Period(k)
        _KEEP[kind](p, f, m.log_time_ns)
        if k > max_seen:
            max_seen = k
        while next_k <= max_seen - LAG:
            run_period(next_k)
            next_k += 1
    last = max_seen if periods is None else min(max_seen, periods - 1)
    while next_k <= last:
        run_period(next_k)
        next_k += 1
    if bar is not None:
        bar.close()
    report = {"log": path, "config_changed": changed, "changes": changes, "echo": echo_mode,
              "tolerance": tol, "wall_s": time.perf_counter() - t0, "integrity": damage(reader)}
    report.update(cmp.summary(obs.solve_ms))
    report["reproduced"] = (not changed) and report["first_divergence"] is None and report["periods"] > 0
    report["_reader"] = reader
    return report


def _diff(a: dict, b: dict, prefix: str = "") -> dict:
    out = {}
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k), b.get(k)
        name = f"{prefix}{k}"
        if isinstance(va, dict) and isinstance(vb, dict):
            out.update(_diff(va, vb, name + "."))
        elif va != vb:
            out[name] = [va, vb]
    return out


def _print(r: dict) -> None:
    print(f"log {r['log']}: {r['periods']} periods re-run in {r['wall_s']:.2f} s "
          f"({'changed config: ' + ', '.join(f'{k} {v[0]} -> {v[1]}' for k, v in r['changes'].items()) if r['config_changed'] else 'recorded config'})")
    for f, s in r["fields"].items():
        print(f"  {f:<11} compared {s['compared']:>7}  differ {s['differ']:>7}  max|diff| {s['max_abs_diff']}")
    fd = r["first_divergence"]
    if fd is None:
        print("  no divergence" + (" (bit-identical)" if r["bit_identical"] else f" above tol {r['tolerance']}"))
    else:
        slot = "" if fd["slot"] is None else f" slot {fd['slot']}"
        print(f"  first divergence: period {fd['period']}{slot}, {fd['field']}, max |diff| {fd['max_abs_diff']}")
    for who in ("recorded", "rerun"):
        s = r[who]
        parts = []
        if s["sensing_error_ul_rad"]:
            parts.append(f"UL sensing err {s['sensing_error_ul_rad']['mean']:.4g} rad")
        if s["sensing_error_dl_rad"]:
            parts.append(f"DL sensing err {s['sensing_error_dl_rad']['mean']:.4g} rad")
        if s["snr_db"]:
            parts.append(f"SNR min {s['snr_db']['min']:.2f} dB")
        if s["solve_ms_median"] is not None:
            parts.append(f"solve {s['solve_ms_median']:.2f} ms")
        print(f"  {who:<9} " + ("; ".join(parts) or "-"))
    if r["unverified_periods"]:
        print(f"  {r['unverified_periods']} periods had no recorded output to compare")
    if r["inferred_input_periods"]:
        print(f"  {r['inferred_input_periods']} periods: the BS dropped slots the recorder heard (late); "
              "the latest-arriving ones were dropped")
    if not r["config_changed"]:
        print("  REPRODUCED" if r["reproduced"] else "  NOT REPRODUCED")


def run(args) -> int:
    from isac_ota.config import ConfigError
    from isac_ota.mcaplog.read import LogError

    try:
        overrides = parse_sets(args.set)
        config = load_config_file(args.config) if args.config else None
        r = rerun(args.log, overrides, config, echo=args.echo, tol=args.tol, bs_sender=args.bs_sender,
                  periods=args.periods, skip_corrupt=args.skip_corrupt, progress=sys.stderr.isatty())
    except (ConfigError, ValueError) as exc:
        print(f"isac-ota rerun-bs: {exc}", file=sys.stderr)
        return 2
    except (LogError, OSError) as exc:
        print(f"isac-ota rerun-bs: {exc}", file=sys.stderr)
        return 2
    reader = r.pop("_reader")
    warn(damage_message("isac-ota rerun-bs", args.log, reader))
    if args.json:
        json.dump(r, sys.stdout, default=json_default)
        sys.stdout.write("\n")
    else:
        _print(r)
    bad = not reader.complete or bool(reader.corrupt_chunks)
    if not r["config_changed"] and not r["reproduced"]:
        return 1
    return 1 if bad else 0
