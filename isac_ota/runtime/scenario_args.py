"""The scenario options shared by `simulate`, `run` and the role commands, validated once here."""
from __future__ import annotations

import argparse

from isac_ota.config import ConfigError, Scenario


def add_scenario_arguments(p: argparse.ArgumentParser) -> None:
    d = Scenario()
    g = p.add_argument_group("scenario")
    g.add_argument("--config", metavar="FILE", help="scenario TOML (defaults: the paper's Table I)")
    g.add_argument("--controller", choices=("isac-ota", "lqr", "txpower-ota", "mpc"),
                   help="controller (default: the scenario's, isac-ota; `run` and the roles take isac-ota only)")
    g.add_argument("--uavs", type=int, metavar="N", help=f"number of UAVs (default: the scenario's, {d.swarm.uavs})")
    g.add_argument("--antennas", type=int, metavar="M", help=f"BS antennas, Nt = Nr = M (default: the scenario's, {d.bs.antennas_rx})")
    g.add_argument("--periods", type=int, metavar="K", help=f"control periods (default: the scenario's, {d.swarm.periods} = {d.swarm.periods * d.swarm.dt:g} s)")
    g.add_argument("--downlink", choices=("sca", "ideal"), help=f"downlink mode (default: the scenario's, {d.downlink.mode})")
    g.add_argument("--downlink-solver", choices=("cvxpy", "fast"), help=f"P2-2 solver (default: the scenario's, {d.downlink.solver})")
    g.add_argument("--gamma-snr-db", type=float, metavar="X", help=f"minimum sensing SNR gamma_SNR in dB (default: the scenario's, {d.downlink.gamma_snr_db:g})")
    g.add_argument("--reference", choices=("formation", "paths"), help=f"reference trajectories (default: the scenario's, {d.reference.kind})")
    g.add_argument("--seed", type=int, metavar="S", help="master seed of every random draw (default: the scenario's, 1)")
    g.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="any scenario field, e.g. --set channel.nlos=static or --set swarm.init_xy_range=[10,20] "
                        "(a list as TOML or JSON; repeatable; `isac-ota config` lists the fields)")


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
    ov.update(parse_sets(getattr(args, "set", []) or []))
    return base.with_overrides(ov)


def parse_set_value(text: str):
    """A ``--set`` value: a list written as TOML or JSON (``[10, 20]``, the syntax ``config --toml``
    prints) becomes a list; anything else stays a string, coerced by the Scenario field."""
    t = text.strip()
    if t[:1] in "[{":
        import json
        import tomllib

        try:
            return json.loads(t)
        except ValueError:
            pass
        try:
            return tomllib.loads(f"v = {t}")["v"]
        except tomllib.TOMLDecodeError:
            raise ConfigError(f"--set value {text!r} is neither a TOML nor a JSON list") from None
    return t


def parse_sets(items) -> dict:
    """['bs.antennas_rx=16', 'swarm.init_xy_range=[10,20]'] -> {'bs.antennas_rx': '16', ...: [10, 20]}."""
    out = {}
    for item in items or []:
        if "=" not in item:
            raise ConfigError(f"--set expects KEY=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        out[k.strip()] = parse_set_value(v)
    return out


def load_scenario_file(path: str | None, validate: bool = True) -> dict | None:
    """A scenario file (``.json``, else TOML) as a validated dict; None for no path.  ``validate=False``:
    a JSON file as given (the recorder stores the launcher's scenario.json verbatim as run_config)."""
    if not path:
        return None
    if str(path).endswith(".json"):
        import json

        with open(path) as fh:
            d = json.load(fh)
        return Scenario.from_dict(d).to_dict() if validate else d
    return Scenario.from_toml(path).to_dict()
