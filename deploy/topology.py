"""A topology is data (mininet style): the roles as nodes, the air's links with their impairments.

``Topology.local(scenario)`` is what ``isac-ota run`` starts on one host; ``to_emulation`` turns
the links into the EmulationConfig fields the channel emulator reads (``ul_loss``, ``dl_loss``,
``ul_uav_loss``, ``latency_ms``, ``jitter_ms`` and the per-link ``link_overrides`` JSON), so a
topology file and ``--set emulation.*`` describe the same thing in one place.

Example (JSON or a dict)::

    {"nodes": [{"name": "bs", "role": "bs", "host": "10.0.0.1"},
               {"name": "air", "role": "channel", "host": "10.0.0.1"},
               {"name": "agents-a", "role": "agent", "ids": "0-24", "host": "10.0.0.2"},
               {"name": "agents-b", "role": "agent", "ids": "25-49", "host": "10.0.0.3"}],
     "links": [{"link": "ul", "loss": 0.05},
               {"link": "dl/*", "loss": 0.01, "latency_ms": 2, "jitter_ms": 1},
               {"link": "dl/7", "loss": 0.5}]}
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field

ROLES = ("bs", "channel", "agent", "record")


@dataclass(frozen=True)
class Node:
    name: str
    role: str
    host: str = "127.0.0.1"
    ids: str = ""            # agents: the UAVs hosted ('0-9')

    def __post_init__(self):
        if self.role not in ROLES:
            raise ValueError(f"node {self.name}: role {self.role!r} not in {ROLES}")


@dataclass(frozen=True)
class Link:
    """An air link: 'ul' (the BS's reception of a slot), 'ul/<n>', 'dl/<n>', 'echo', or the
    group defaults 'ul/*' and 'dl/*'."""
    link: str
    loss: float | None = None
    latency_ms: float | None = None
    jitter_ms: float | None = None


@dataclass
class Topology:
    nodes: list = field(default_factory=list)
    links: list = field(default_factory=list)

    @classmethod
    def from_dict(cls, d: dict) -> "Topology":
        return cls([Node(**n) for n in d.get("nodes", [])], [Link(**l) for l in d.get("links", [])])

    @classmethod
    def from_json(cls, path: str) -> "Topology":
        with open(path) as fh:
            return cls.from_dict(json.load(fh))

    @classmethod
    def local(cls, n_uavs: int, agents_per_process: int = 10, record: bool = True) -> "Topology":
        nodes = [Node("air", "channel"), Node("bs", "bs")]
        if record:
            nodes.append(Node("recorder", "record"))
        for lo in range(0, n_uavs, max(1, agents_per_process)):
            hi = min(n_uavs, lo + agents_per_process) - 1
            nodes.append(Node(f"agent-{lo}-{hi}" if hi > lo else f"agent-{lo}", "agent", ids=f"{lo}-{hi}"))
        return cls(nodes, [])

    def to_dict(self) -> dict:
        return {"nodes": [asdict(n) for n in self.nodes], "links": [asdict(l) for l in self.links]}

    def to_emulation(self) -> dict:
        """Dotted scenario overrides (``{'emulation.ul_loss': 0.05, ...}``) for these links."""
        ov: dict = {}
        per: dict = {}
        for l in self.links:
            vals = {k: v for k, v in (("loss", l.loss), ("latency_ms", l.latency_ms), ("jitter_ms", l.jitter_ms))
                    if v is not None}
            if l.link == "ul" and "loss" in vals:
                ov["emulation.ul_loss"] = vals.pop("loss")
            elif l.link in ("ul/*", "dl/*"):
                if "loss" in vals:
                    ov["emulation.ul_uav_loss" if l.link == "ul/*" else "emulation.dl_loss"] = vals.pop("loss")
                for k in ("latency_ms", "jitter_ms"):  # the air's global latency
                    if k in vals:
                        ov[f"emulation.{k}"] = vals.pop(k)
            if vals and l.link not in ("ul/*", "dl/*"):
                per[l.link] = vals
        if per:
            ov["emulation.link_overrides"] = json.dumps(per, sort_keys=True)
        return ov

    def commands(self, run: str, connect: str, scenario_json: str) -> list[tuple[str, list[str]]]:
        """(host, argv) of every node: what to start on each host for a multi-host run."""
        out = []
        for n in self.nodes:
            base = ["isac-ota", n.role, "--run", run, "--connect", connect]
            if n.role == "record":
                argv = base + ["--out", f"{run}.mcap", "--no-multicast", "--config", scenario_json]
            else:
                argv = base + ["--scenario-json", scenario_json]
                if n.role == "agent":
                    argv += ["--ids", n.ids or "all"]
            out.append((n.host, argv))
        return out
