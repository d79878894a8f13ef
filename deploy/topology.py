"""A deployment: which host runs which role, and the Zenoh router between them (a TOML file).

``isac-ota host --topology T --name H`` starts exactly host H's roles; ``isac-ota start --topology T``
is the coordinator (START, the summary); ``isac-ota router --topology T`` the rendezvous.  Every host
reads the same file, so every process derives the same scenario, run id and endpoints from it::

    run = "lab1"                      # the run id, shared by every host
    scenario = "scenario.toml"        # optional (relative to this file); default: the paper's Table I
    coordinator = "h0"                # informative: where `isac-ota start` runs

    [set]                             # optional scenario overrides, as `--set`
    "swarm.uavs" = 10
    "vehicle.backend" = "integrator"

    [zenoh]
    router = ["tcp/10.77.0.1:7447"]   # what every role connects to (client mode)
    router_listen = ["tcp/10.77.0.1:7447"]   # the router's own listen endpoints (default: = router)
    zenohd = false                    # true: run the official zenohd (PATH), else the Python router

    [tls]                             # optional: mutual TLS and access control (docs/security.md)
    ca = "certs/ca.pem"
    cert = "certs/{name}.pem"         # {name}: bs, air, agent-0-4, launcher, recorder, router
    key = "certs/{name}.key"
    access_control = true             # the router lets each process publish only its own keys

    [[host]]
    name = "h1"
    address = "10.77.0.2"
    roles = ["air", "bs"]             # air (the channel emulator), bs, recorder, router, agent:<lo>-<hi> (one process each)

    [[link]]                          # optional: the channel emulator's impairments (as before, deploy/topology Link)
    link = "dl/*"
    loss = 0.01

Agents host their vehicles: with ``vehicle.backend = builtin`` a host starts one built-in vehicle
fleet per agent process, beside it on loopback (MAVLink never crosses hosts).
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field

from isac_ota.config import ConfigError

ROLE_NAMES = ("air", "bs", "recorder", "router")


@dataclass(frozen=True)
class Link:
    """A link of the channel emulator: 'ul' (the BS's reception of a slot), 'ul/<n>', 'dl/<n>', 'echo', or the
    group defaults 'ul/*' and 'dl/*'."""
    link: str
    loss: float | None = None
    latency_ms: float | None = None
    jitter_ms: float | None = None


def links_to_emulation(links) -> dict:
    """Dotted scenario overrides (``{'emulation.ul_loss': 0.05, ...}``) for these links."""
    ov: dict = {}
    per: dict = {}
    for l in links:
        vals = {k: v for k, v in (("loss", l.loss), ("latency_ms", l.latency_ms), ("jitter_ms", l.jitter_ms))
                if v is not None}
        if l.link == "ul" and "loss" in vals:
            ov["emulation.ul_loss"] = vals.pop("loss")
        elif l.link in ("ul/*", "dl/*"):
            if "loss" in vals:
                ov["emulation.ul_uav_loss" if l.link == "ul/*" else "emulation.dl_loss"] = vals.pop("loss")
            for k in ("latency_ms", "jitter_ms"):  # the channel emulator's global latency
                if k in vals:
                    ov[f"emulation.{k}"] = vals.pop(k)
        if vals and l.link not in ("ul/*", "dl/*"):
            per[l.link] = vals
    if per:
        ov["emulation.link_overrides"] = json.dumps(per, sort_keys=True)
    return ov


def agent_ident(lo: int, hi: int) -> str:
    """The agent process's name (its Zenoh sender, certificate CN): as uav_agent/main.py names it."""
    return f"agent-{lo}" if lo == hi else f"agent-{lo}-{hi}"


@dataclass(frozen=True)
class Host:
    name: str
    address: str
    roles: tuple

    def agents(self) -> list[tuple[int, int]]:
        out = []
        for r in self.roles:
            if r.startswith("agent:"):
                lo, _, hi = r[6:].partition("-")
                out.append((int(lo), int(hi or lo)))
        return out


@dataclass
class Deployment:
    path: str
    run: str
    hosts: list
    router: list
    router_listen: list
    zenohd: bool = False
    scenario_file: str = ""
    overrides: dict = field(default_factory=dict)
    tls: dict = field(default_factory=dict)
    links: list = field(default_factory=list)
    coordinator: str = ""

    @classmethod
    def load(cls, path: str) -> "Deployment":
        import tomllib

        try:
            with open(path, "rb") as fh:
                d = tomllib.load(fh)
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise ConfigError(f"topology {path}: {exc}") from exc
        return cls.from_dict(d, path)

    @classmethod
    def from_dict(cls, d: dict, path: str = "topology.toml") -> "Deployment":
        from isac_ota.protocol import keys
        from isac_ota.runtime.session import endpoints

        base = os.path.dirname(os.path.abspath(path))
        where = f"topology {path}"
        unknown = set(d) - {"run", "scenario", "coordinator", "set", "zenoh", "tls", "host", "link"}
        if unknown:
            raise ConfigError(f"{where}: unknown keys {sorted(unknown)}")
        run = str(d.get("run", ""))
        try:
            keys.root(run)
        except ValueError as exc:
            raise ConfigError(f"{where}: run = {run!r}: {exc}") from exc
        z = d.get("zenoh", {})
        router = endpoints(z.get("router"))
        if not router:
            raise ConfigError(f"{where}: [zenoh] router = [endpoint, ...] is required (the roles connect to it)")
        hosts, seen_roles = [], {}
        for h in d.get("host", []):
            try:
                host = Host(str(h["name"]), str(h.get("address", "")), tuple(str(r) for r in h.get("roles", [])))
            except KeyError as exc:
                raise ConfigError(f"{where}: a [[host]] without {exc}") from exc
            for r in host.roles:
                if r not in ROLE_NAMES and not r.startswith("agent:"):
                    raise ConfigError(f"{where}: host {host.name}: role {r!r} not in {ROLE_NAMES} or agent:<lo>-<hi>")
                if r in seen_roles:
                    raise ConfigError(f"{where}: role {r!r} on both {seen_roles[r]} and {host.name}: "
                                      "every role runs exactly once")
                seen_roles[r] = host.name
            try:
                host.agents()
            except ValueError as exc:
                raise ConfigError(f"{where}: host {host.name}: agent range: {exc}") from exc
            hosts.append(host)
        if len({h.name for h in hosts}) != len(hosts):
            raise ConfigError(f"{where}: two hosts share a name")
        for r in ("air", "bs"):
            if r not in seen_roles:
                raise ConfigError(f"{where}: no host runs {r!r}")
        tls = dict(d.get("tls", {}))
        for k in ("ca", "cert", "key"):
            if tls.get(k):
                tls[k] = os.path.join(base, os.path.expanduser(tls[k]))
        if tls and not tls.get("ca"):
            raise ConfigError(f"{where}: [tls] needs ca")
        if tls and router and not all(e.startswith(("tls/", "quic/")) for e in router):
            raise ConfigError(f"{where}: [tls] given but the router endpoints {router} are not tls/...")
        scen = d.get("scenario", "")
        return cls(path=os.path.abspath(path), run=run, hosts=hosts, router=router,
                   router_listen=endpoints(z.get("router_listen")) or router, zenohd=bool(z.get("zenohd", False)),
                   scenario_file=os.path.join(base, scen) if scen else "", overrides=dict(d.get("set", {})),
                   tls=tls, links=[Link(**l) for l in d.get("link", [])], coordinator=str(d.get("coordinator", "")))

    # -- what every process derives from it ----------------------------------------------------
    def host(self, name: str) -> Host:
        for h in self.hosts:
            if h.name == name:
                return h
        raise ConfigError(f"host {name!r} is not in {self.path} (hosts: {', '.join(h.name for h in self.hosts)})")

    def scenario(self, extra: dict | None = None):
        from isac_ota.config import Scenario

        sc = Scenario.from_toml(self.scenario_file) if self.scenario_file else Scenario()
        ov = {**{k: v for k, v in self.overrides.items()}, **links_to_emulation(self.links)}
        ov.update({"emulation.zenoh_mode": "client", "emulation.zenoh_connect": ",".join(self.router),
                   "emulation.zenoh_listen": ""})
        if self.tls:
            ov.update({"emulation.tls_ca": self.tls["ca"], "emulation.tls_cert": self.tls.get("cert", ""),
                       "emulation.tls_key": self.tls.get("key", "")})
        ov.update(extra or {})
        sc = sc.with_overrides(ov)
        self.check_agents(sc.swarm.uavs)
        return sc

    def agent_ranges(self) -> list[tuple[int, int]]:
        return sorted(r for h in self.hosts for r in h.agents())

    def check_agents(self, n_uavs: int) -> None:
        covered = []
        for lo, hi in self.agent_ranges():
            if not 0 <= lo <= hi < n_uavs:
                raise ConfigError(f"topology {self.path}: agent range {lo}-{hi} outside the swarm's UAVs 0-{n_uavs - 1}")
            covered += range(lo, hi + 1)
        if sorted(covered) != list(range(n_uavs)):
            dup = sorted({n for n in covered if covered.count(n) > 1})
            missing = sorted(set(range(n_uavs)) - set(covered))
            raise ConfigError(f"topology {self.path}: the agent ranges must cover UAVs 0-{n_uavs - 1} once each "
                              f"(twice: {dup or 'none'}, missing: {missing or 'none'})")

    def senders(self) -> dict[str, str]:
        """{process name: host} of every Zenoh process of the run (the router's ACL subjects)."""
        out = {}
        for h in self.hosts:
            for r in h.roles:
                if r.startswith("agent:") or r == "router":   # the router is infrastructure, no sender
                    continue
                out[r] = h.name
            for lo, hi in h.agents():
                out[agent_ident(lo, hi)] = h.name
        out["launcher"] = self.coordinator or "?"
        return out

    def expected_alive(self) -> set[str]:
        """The liveliness tokens (role/id) the coordinator waits for."""
        out = {"air/air", "bs/bs"} | {f"agent/{agent_ident(lo, hi)}" for lo, hi in self.agent_ranges()}
        if any("recorder" in h.roles for h in self.hosts):
            out.add("recorder/0")
        return out

    def clocked(self) -> set[str]:
        """The processes that measure their clock offset (every role on a Bus)."""
        return {"air", "bs"} | {agent_ident(lo, hi) for lo, hi in self.agent_ranges()}
