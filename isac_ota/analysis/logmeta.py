"""Helpers shared by replay, rerun-bs and analyze: a log's run configuration and damage report."""
from __future__ import annotations

import json
import sys

from isac_ota.protocol import Kind
from isac_ota.mcaplog.read import LogError, LogReader


def read_run_config(path) -> tuple[dict | None, dict]:
    """(scenario dict or None, the run_config metadata record) of a log, reading as little as
    possible: the recorder writes run_config at start (or at the first CONTROL carrying a config)."""
    reader = LogReader(path, decode=False, kinds=[Kind.CONTROL])
    try:
        for _ in reader:
            if "run_config" in reader.metadata:
                break
    except LogError:
        raise
    meta = reader.metadata.get("run_config")
    if meta is None:  # written after the first messages: the reader stops early only when found
        pass
    if not meta or "json" not in meta:
        return None, meta or {}
    try:
        return json.loads(meta["json"]), meta
    except ValueError:
        return None, meta


def scenario_from_dict(d: dict | None, overrides: dict | None = None):
    """A Scenario from a log's run_config (unknown/extra keys of other versions are dropped)."""
    from isac_ota.config import Scenario

    base = Scenario.from_dict(_known(d or {}))
    return base.with_overrides(overrides) if overrides else base


def _known(d: dict) -> dict:
    import dataclasses

    from isac_ota.config import Scenario

    out = {}
    for f in dataclasses.fields(Scenario):
        if f.name not in d:
            continue
        v = d[f.name]
        if isinstance(v, dict):
            sub = {g.name for g in dataclasses.fields(type(getattr(Scenario(), f.name)))}
            v = {k: x for k, x in v.items() if k in sub}
        out[f.name] = v
    return out


def parse_sets(items) -> dict:
    """['bs.antennas_rx=16', ...] -> {'bs.antennas_rx': '16'} (values coerced by the Scenario; lists
    as TOML or JSON): the same parsing as every other command's ``--set``."""
    from isac_ota.runtime.scenario_args import parse_sets as parse

    return parse(items)


def load_config_file(path: str) -> dict:
    """A scenario TOML or JSON file as a dict (validated)."""
    from isac_ota.config import Scenario

    if path.endswith(".json"):
        with open(path) as fh:
            return Scenario.from_dict(json.load(fh)).to_dict()
    return Scenario.from_toml(path).to_dict()


def damage(reader: LogReader) -> dict:
    """What a reader found about the file's integrity (for JSON outputs)."""
    return {"complete": reader.complete, "error": reader.error, "error_offset": reader.error_offset,
            "good_offset": reader.good_offset, "corrupt_chunks": list(reader.corrupt_chunks),
            "messages_read": reader.messages, "frames_rejected": reader.rejects.total}


def damage_message(prog: str, path: str, reader: LogReader) -> str | None:
    """A one-line stderr message for a damaged or truncated log, naming the offset; None if intact."""
    if reader.complete and not reader.corrupt_chunks and reader.error is None:
        return None
    where = reader.error_offset if reader.error_offset is not None else reader.good_offset
    what = reader.error or "incomplete"
    return (f"{prog}: {path}: damaged or truncated log at byte offset {where}: {what}; "
            f"analysed the {reader.messages} readable messages")


def warn(msg: str | None) -> None:
    if msg:
        print(msg, file=sys.stderr, flush=True)


def json_default(o):
    """json.dump default for numpy scalars and arrays (anything else as its str)."""
    import numpy as np

    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)
