"""The scenario options shared by `simulate`, `run` and the role commands, validated once here."""
from __future__ import annotations

import argparse

from isac_ota.config import ConfigError, Scenario


def add_scenario_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("scenario")
    g.add_argument("--config", metavar="FILE", help="scenario TOML (defaults: the paper's Table I)")
    g.add_argument("--controller", choices=("isac-ota", "lqr", "txpower-ota", "mpc"))
    g.add_argument("--uavs", type=int, metavar="N", help="number of UAVs")
    g.add_argument("--antennas", type=int, metavar="M", help="BS antennas, Nt = Nr = M")
    g.add_argument("--periods", type=int, metavar="K", help="control periods")
    g.add_argument("--downlink", choices=("sca", "ideal"), help="downlink mode")
    g.add_argument("--downlink-solver", choices=("cvxpy", "fast"), help="P2-2 solver")
    g.add_argument("--gamma-snr-db", type=float, metavar="X", help="minimum sensing SNR in dB")
    g.add_argument("--reference", choices=("formation", "paths"), help="reference trajectories")
    g.add_argument("--seed", type=int, metavar="S")
    g.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="any scenario field, e.g. --set channel.nlos=static (repeatable)")


def scenario_from_args(args) -> Scenario:
    """Build and validate the one Scenario from --config, the named flags and --set overrides."""
    base = Scenario.from_toml(args.config) if getattr(args, "config", None) else Scenario()
    ov = {
        "controller.kind": getattr(args, "controller", None),
        "swarm.uavs": getattr(args, "uavs", None),
        "bs.antennas_rx": getattr(args, "antennas", None),
        "bs.antennas_tx": getattr(args, "antennas", None),
        "swarm.periods": getattr(args, "periods", None),
        "downlink.mode": getattr(args, "downlink", None),
        "downlink.solver": getattr(args, "downlink_solver", None),
        "downlink.gamma_snr_db": getattr(args, "gamma_snr_db", None),
        "reference.kind": getattr(args, "reference", None),
        "seed": getattr(args, "seed", None),
    }
    for item in getattr(args, "set", []) or []:
        if "=" not in item:
            raise ConfigError(f"--set expects KEY=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        ov[k.strip()] = v.strip()
    return base.with_overrides(ov)


def load_scenario_file(path: str | None) -> dict | None:
    """A scenario file (``.json``, else TOML) as a validated dict; None for no path."""
    if not path:
        return None
    if str(path).endswith(".json"):
        import json

        with open(path) as fh:
            return Scenario.from_dict(json.load(fh)).to_dict()
    return Scenario.from_toml(path).to_dict()
