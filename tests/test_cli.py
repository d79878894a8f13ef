"""The CLI as a person uses it: one option vocabulary, --version, help for every option with its
default, lists in --set, a closed pipe."""
import argparse
import subprocess
import sys
from pathlib import Path

import pytest

from deploy.cli import COMMANDS, build_parser, main as cli
from isac_ota.config import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def _parser(name):
    parser, module = build_parser([name])
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices[name]


def test_version(capsys):
    with pytest.raises(SystemExit) as e:
        cli(["--version"])
    assert e.value.code == 0 and capsys.readouterr().out.startswith("isac-ota ")


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_every_option_has_help_and_shows_its_default(name):
    p = _parser(name)
    for a in p._actions:
        if isinstance(a, argparse._HelpAction) or a.help == argparse.SUPPRESS:
            continue
        assert a.help and a.help.strip(), (name, a.option_strings or a.dest)
    text = p.format_help()
    assert "--run-id" not in text   # the old spelling is a hidden alias
    for a in p._actions:   # a real default (not None, not an on/off flag) is in the help
        if a.option_strings and a.help != argparse.SUPPRESS and a.default not in (None, False, True, [], argparse.SUPPRESS) \
                and a.nargs != 0:
            assert "default" in p._get_formatter()._get_help_string(a), (name, a.option_strings)


def test_one_vocabulary_run_connect_foxglove():
    run = _parser("run")
    a = run.parse_args(["--run", "r1", "--connect", "tcp/127.0.0.1:1,tcp/127.0.0.1:2", "--connect", "tcp/127.0.0.1:3"])
    assert a.run_id == "r1" and a.connect == ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2", "tcp/127.0.0.1:3"]
    assert run.parse_args(["--run-id", "r2"]).run_id == "r2" and not a.no_foxglove
    rec = _parser("record")
    r = rec.parse_args(["--run", "r1", "--out", "x.mcap", "--connect", "tcp/127.0.0.1:1,tcp/127.0.0.1:2"])
    assert r.connect == ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"] and r.foxglove   # Foxglove channels by default, as run
    assert not rec.parse_args(["--run", "r1", "--out", "x", "--no-foxglove"]).foxglove
    assert rec.parse_args(["--run-id", "r3", "--out", "x"]).run == "r3"
    for name in ("bs", "channel-emulator", "channel", "agent", "replay", "foxglove-live"):
        args = ["--run", "r1", "--connect", "tcp/127.0.0.1:1,tcp/127.0.0.1:2"] + (["x.mcap"] if name == "replay" else [])
        got = _parser(name).parse_args(args)
        assert got.connect == ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"], name
        assert (got.new_run if name == "replay" else got.run) == "r1", name


@pytest.mark.parametrize("value", ["[10,20]", "[10.0, 20.0]", "[ 10, 20 ]"])
def test_set_takes_lists_as_toml_or_json(value):
    from isac_ota.analysis.logmeta import parse_sets
    from isac_ota.runtime.scenario_args import scenario_from_args

    args = _parser("simulate").parse_args(["--set", f"swarm.init_xy_range={value}"])
    assert scenario_from_args(args).swarm.init_xy_range == (10.0, 20.0)
    assert parse_sets([f"radar.object_position={value[:-1]}, 1]"]) == {"radar.object_position": [10, 20, 1]} or \
        parse_sets([f"radar.object_position={value[:-1]}, 1]"])["radar.object_position"] == [10.0, 20.0, 1]


def test_set_rejects_a_broken_list():
    from isac_ota.runtime.scenario_args import scenario_from_args

    with pytest.raises(ConfigError, match="neither a TOML nor a JSON list"):
        scenario_from_args(_parser("simulate").parse_args(["--set", "swarm.init_xy_range=[10,"]))
    # the toml `config --toml` prints for a list field is accepted back
    toml = subprocess.run([sys.executable, "-m", "deploy.cli", "config", "--toml"], cwd=ROOT, capture_output=True,
                          text=True, timeout=60).stdout
    line = next(ln for ln in toml.splitlines() if ln.startswith("init_xy_range"))
    args = _parser("simulate").parse_args(["--set", "swarm." + line.replace(" = ", "=")])
    assert scenario_from_args(args).swarm.init_xy_range == (0.0, 100.0)


def test_closed_pipe_ends_quietly():
    p = subprocess.run(f"{sys.executable} -m deploy.cli config | head -1", shell=True, cwd=ROOT, capture_output=True,
                       text=True, timeout=60)
    assert p.stdout.count("\n") == 1 and p.stderr == "", p.stderr


def test_channel_emulator_has_one_name_and_a_silent_alias(capsys):
    """`isac-ota channel-emulator` is the command; `channel` is the same parser (no warning printed)."""
    from deploy.cli import ALIASES, COMMANDS
    assert "channel-emulator" in COMMANDS and "channel" not in COMMANDS and ALIASES["channel-emulator"] == ("channel",)
    parser, module = build_parser(["channel"])
    assert module is not None and module.__name__ == "channel_emulator.main"
    args = parser.parse_args(["channel", "--run", "r1"])
    assert args._module is module and args.run == "r1"
    new, _ = build_parser(["channel-emulator"])
    assert new.parse_args(["channel-emulator", "--run", "r1"]).run == "r1"
    out = capsys.readouterr()
    assert out.out == "" and out.err == ""


def test_builtin_vehicles_in_one_host_by_default():
    """One vehicle host for the whole swarm unless --vehicles-per-host says otherwise: at N=50 one host's
    event loop used 7.0 CPU ms a period in real time where five hosts (one per agent range) used 13.8."""
    from deploy.launch import vehicle_host_ranges

    assert vehicle_host_ranges(50, 0) == [(0, 49)]
    assert vehicle_host_ranges(50, 10) == [(0, 9), (10, 19), (20, 29), (30, 39), (40, 49)]
    assert vehicle_host_ranges(7, 5) == [(0, 4), (5, 6)]
    with pytest.raises(SystemExit, match="vehicles-per-host"):
        vehicle_host_ranges(50, -1)
    args = build_parser(["run"])[0].parse_args(["run"])
    assert args.vehicles_per_host == 0
