"""`isac-ota simulate`: the offline simulator."""
from __future__ import annotations

import json
import sys

from isac_ota.runtime.scenario_args import add_scenario_arguments, scenario_from_args
from isac_ota.summary import print_summary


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
    print_summary(summary)
    return 0
