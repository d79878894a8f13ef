"""Loss and latency of the emulated links (pure, deterministic per seed).

Links are named: ``ul`` (the BS's reception of a whole uplink slot), ``ul/<n>`` (UAV n's uplink
transmission), ``dl/<n>`` (UAV n's downlink sample), ``echo`` (the downlink echo at the BS).
Every draw of link L in period k comes from ``stream(seed, 'loss'|'latency', k, link_id(L))``,
indexed by slot, so the outcome does not depend on frame arrival order or process timing.
The Gilbert-Elliott state of a link is carried from slot to slot and period to period.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, replace

import numpy as np

from isac_ota.math.rng import stream


def link_id(name: str) -> int:
    if name == "ul":
        return 1_000_000
    if name == "echo":
        return 3_000_000
    kind, _, n = name.partition("/")
    if kind == "ul" and n.isdigit():
        return int(n)
    if kind == "dl" and n.isdigit():
        return 2_000_000 + int(n)
    raise ValueError(f"unknown link {name!r} (ul, echo, ul/<n>, dl/<n>)")


@dataclass(frozen=True)
class LinkParams:
    loss: float = 0.0
    latency_ms: float = 0.0
    jitter_ms: float = 0.0
    model: str = "bernoulli"
    p_gb: float = 0.05
    p_bg: float = 0.3
    loss_bad: float = 0.8
    loss_good: float = 0.0


class Impairments:
    """Per-link loss (Bernoulli or Gilbert-Elliott) and latency (fixed + uniform jitter)."""

    def __init__(self, emulation, seed: int, slots_per_period: dict | None = None):
        self.seed = int(seed)
        self._slots = slots_per_period or {"ul": 6, "dl": 3, "echo": 3}
        self._ge_state: dict[str, tuple[int, int]] = {}   # link -> (last period rolled, state 0 good/1 bad)
        self._cache: dict[tuple[str, int], np.ndarray] = {}
        self.configure(emulation)

    # -- configuration (also at run time, from a CONTROL CONFIG frame) ---------------------------
    def configure(self, em, overrides: dict | None = None) -> None:
        self.em = em
        self._shared_cache: dict[tuple[str, ...], LinkParams | None] = {}
        base = LinkParams(0.0, em.latency_ms, em.jitter_ms, em.loss_model, em.ge_p_good_bad,
                          em.ge_p_bad_good, em.ge_loss_bad, em.ge_loss_good)
        self.defaults = {
            "ul": replace(base, loss=em.ul_loss),
            "ul/": replace(base, loss=em.ul_uav_loss),
            "dl/": replace(base, loss=em.dl_loss),
            "echo": replace(base, loss=0.0),
        }
        ov = {}
        if em.link_overrides:
            ov.update(json.loads(em.link_overrides))
        if overrides:
            ov.update(overrides)
        self.overrides = {k: dict(v) for k, v in ov.items()}
        for name in self.overrides:
            link_id(name)  # validate names
        self._cache.clear()

    def update(self, changes: dict) -> None:
        """Run-time change: ``{"ul_loss": 0.2, "latency_ms": 5, "links": {"dl/3": {"loss": 1}}}``."""
        links = changes.get("links") or {}
        flat = {k: v for k, v in changes.items() if k != "links"}
        em = replace(self.em, **flat) if flat else self.em
        ov = dict(self.overrides)
        ov.update(links)
        self.configure(em, ov)
        self.em = replace(em, link_overrides="")
        self.overrides = ov

    def params(self, link: str) -> LinkParams:
        group = link if link in ("ul", "echo") else link.split("/")[0] + "/"
        p = self.defaults[group]
        o = self.overrides.get(link)
        if o:
            p = replace(p, **{("latency_ms" if k == "latency" else k): v for k, v in o.items()})
        return p

    def _nslots(self, link: str) -> int:
        return self._slots["ul"] if link.startswith("ul") else self._slots["dl"] if link.startswith("dl") else self._slots["echo"]

    # -- loss ---------------------------------------------------------------------------------
    def lost_mask(self, link: str, period: int) -> np.ndarray:
        """(slots,) bool: which slots of ``link`` in ``period`` are lost."""
        key = (link, period)
        m = self._cache.get(key)
        if m is not None:
            return m
        p = self.params(link)
        ns = self._nslots(link)
        if p.model == "gilbert-elliott":
            m = self._ge(link, period, p, ns)
        elif p.loss <= 0.0:
            m = np.zeros(ns, bool)
        else:
            u = stream(self.seed, "loss", period, link_id(link)).random(ns)
            m = u < p.loss
        self._cache[key] = m
        if len(self._cache) > 200_000:
            self._cache.clear()
        return m

    def _ge(self, link, period, p: LinkParams, ns: int) -> np.ndarray:
        last, state = self._ge_state.get(link, (-1, 0))
        if period <= last:  # already rolled (cache evicted): recompute from scratch is not possible
            last, state = period - 1, state
        out = None
        for k in range(last + 1, period + 1):
            rng = stream(self.seed, "loss", k, link_id(link))
            trans, draw = rng.random(ns), rng.random(ns)
            lost = np.zeros(ns, bool)
            for t in range(ns):
                if state == 0 and trans[t] < p.p_gb:
                    state = 1
                elif state == 1 and trans[t] < p.p_bg:
                    state = 0
                lost[t] = draw[t] < (p.loss_bad if state else p.loss_good)
            out = lost
        self._ge_state[link] = (period, state)
        return out

    def lost(self, link: str, period: int, slot: int) -> bool:
        return bool(self.lost_mask(link, period)[slot])

    def _shared(self, links: list[str]) -> LinkParams | None:
        """The parameters every link of ``links`` (one per-UAV group, e.g. all ``dl/<n>``) has, when
        none of them is overridden; else None."""
        key = tuple(links)
        if key not in self._shared_cache:   # the emulator asks for the same few lists every slot
            group = links[0].split("/")[0] + "/"
            mixed = any(link in self.overrides or not link.startswith(group) for link in links)
            self._shared_cache[key] = None if mixed else self.defaults[group]
        return self._shared_cache[key]

    def lost_matrix(self, links: list[str], period: int) -> np.ndarray:
        """(len(links), slots) bool: ``lost_mask`` of each link, stacked; all False at once when the
        links share a loss-free Bernoulli default (the channel emulator asks for N links a slot)."""
        p = self._shared(links)
        if p is not None and p.model != "gilbert-elliott" and p.loss <= 0.0:
            return np.zeros((len(links), self._nslots(links[0])), bool)
        return np.stack([self.lost_mask(link, period) for link in links])

    # -- latency ------------------------------------------------------------------------------
    def _delays_ms(self, link: str, period: int, p: LinkParams) -> np.ndarray | float:
        if p.jitter_ms > 0:
            return p.latency_ms + stream(self.seed, "latency", period, link_id(link)).uniform(
                0.0, p.jitter_ms, self._nslots(link))
        return p.latency_ms

    def delay_s(self, link: str, period: int, slot: int) -> float:
        d = self._delays_ms(link, period, self.params(link))
        return float(d if np.isscalar(d) else d[slot]) / 1e3

    def delays_s(self, links: list[str], period: int) -> np.ndarray:
        """(len(links), slots) s: ``delay_s`` of each link and slot, the same numbers."""
        ns = self._nslots(links[0])
        p = self._shared(links)
        if p is not None and p.jitter_ms <= 0:
            return np.full((len(links), ns), p.latency_ms / 1e3)
        out = np.empty((len(links), ns))
        for i, link in enumerate(links):
            out[i] = self._delays_ms(link, period, self.params(link))
        return out / 1e3
