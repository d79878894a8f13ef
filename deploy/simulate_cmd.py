"""`isac-ota simulate`: the offline simulator."""
from __future__ import annotations

import json
import sys

from isac_ota.runtime.scenario_args import add_scenario_arguments, scenario_from_args


def add_arguments(p):
    add_scenario_arguments(p)
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")


def run(args) -> int:
    from isac_ota.sim import simulate

    scenario = scenario_from_args(args)
    try:
        res = simulate(scenario, progress=False if args.no_progress else None)
    except ValueError as exc:  # DownlinkInfeasible and other clear input errors
        if type(exc).__name__ != "DownlinkInfeasible":
            raise
        print(f"isac-ota simulate: {exc}", file=sys.stderr)
        return 3
    summary = res.summary()
    if args.json:
        json.dump(summary, sys.stdout)
        sys.stdout.write("\n")
        return 0
    print(f"controller {summary['controller']}  (Tx-power OTA is a reconstruction, see docs/model.md)"
          if summary["controller"] == "txpower-ota" else f"controller {summary['controller']}")
    print(f"uavs {summary['uavs']}  antennas {summary['antennas']}  periods {summary['periods']}")
    print(f"mean |x - x_ref|        {summary['mean_abs_state_error']:.6g}")
    print(f"final |x - x_ref|       {summary['final_state_error']:.6g}")
    for key, label in (("sensing_error_ul_rad", "uplink sensing error"), ("sensing_error_dl_rad", "downlink sensing error")):
        if key in summary:
            print(f"{label:<24}{summary[key]:.4g} rad")
    if "min_sensing_snr_db" in summary:
        print(f"min sensing SNR         {summary['min_sensing_snr_db']:.2f} dB")
    for k, v in summary["timings_ms"].items():
        print(f"median {k:<17}{v:.3f} ms")
    return 0
