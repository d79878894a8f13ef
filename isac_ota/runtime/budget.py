"""The latency budget of a real-time period (docs/architecture.md, "Latency budget"), from the
``emulation.rt_*`` fractions of dt: how long each hop of the loop may take before its frames miss
the deadline that waits for them.

Within period k (times as fractions of dt from the period start t0 + k dt):

* the agents spread their 6 uplink slots over the first ``rt_ul_close / 2``; the channel emulator
  closes the uplink at ``rt_ul_close``: the last slot's agent -> channel emulator hop has
  ``rt_ul_close (1 - 5/12)``;
* the channel emulator's BS_RX must reach the BS by ``rt_bs_deadline``: channel emulator -> BS has
  ``rt_bs_deadline - rt_ul_close``;
* the BS solves until ``rt_dl_deadline - rt_solve_margin`` and must send by ``rt_dl_deadline``;
* DL_TX (BS -> channel emulator) and UAV_RX (channel emulator -> agent) must be in by ``rt_apply``: the
  two hops share ``rt_apply - rt_dl_deadline`` when the BS sends at its deadline, and the channel
  emulator closes the downlink at ``(rt_dl_deadline + rt_apply) / 2``.

A one-way delay beyond a hop's budget loses that hop's frames every period: with 10 ms between
hosts at dt = 20 ms no control ever arrives (the fault campaign: 6000 of 6000 downlink samples lost).
"""
from __future__ import annotations

from isac_ota.constants import UL_SLOTS


def latency_budget(sc) -> dict:
    """Per-hop one-way budgets in ms (and the whole loop's round trip) at the scenario's dt."""
    em, dt_ms = sc.emulation, 1e3 * sc.swarm.dt
    last_ul = (UL_SLOTS - 1) * em.rt_ul_close / (2 * UL_SLOTS)
    hops = {
        "agent_to_air": (em.rt_ul_close - last_ul) * dt_ms,
        "air_to_bs": (em.rt_bs_deadline - em.rt_ul_close) * dt_ms,
        "bs_solve": (em.rt_dl_deadline - em.rt_solve_margin - em.rt_bs_deadline) * dt_ms,
        "bs_to_air_to_agent": (em.rt_apply - em.rt_dl_deadline) * dt_ms,
    }
    # the loop's four network hops with a solve of zero: what a round trip agent -> BS -> agent may take
    hops["round_trip"] = (em.rt_apply - last_ul) * dt_ms
    return {k: round(v, 3) for k, v in hops.items()}


def loop_round_trip_ms(delays: dict) -> float | None:
    """The loop's round trip agent -> channel emulator -> BS -> channel emulator -> agent estimated from
    the roles' clock-sync round trips to the coordinator ``delays`` {sender: ms} (clocksync.measure, the
    least-delay round; the channel emulator's sender id is ``air``): by the triangle inequality
    RTT(agent, air) >= |d_agent - d_air| and RTT(air, BS) >= |d_air - d_bs|, so the slowest agent's
    ``|d_agent - d_air| + |d_air - d_bs|`` is a lower bound (what a warning may rest on).  With the
    coordinator beside the channel emulator (one host, or the channel emulator's host) it is the round
    trip itself.  None when the channel emulator, the BS or every agent has no measurement."""
    try:
        air, bs = float(delays["air"]), float(delays["bs"])
        agents = [float(v) for k, v in delays.items() if k.startswith("agent") and v is not None]
    except (KeyError, TypeError, ValueError):
        return None
    if not agents:
        return None
    return max(abs(a - air) for a in agents) + abs(air - bs)


def budget_warnings(sc, round_trip_ms: float | None = None) -> list[str]:
    """Warnings for a real-time run whose configured (the channel emulator's latency) or measured round trip exceeds
    the budget; empty when it fits (or in lockstep, which waits for every frame)."""
    if sc.emulation.clock != "realtime":
        return []
    b = latency_budget(sc)
    em = sc.emulation
    out = []
    one_way = em.latency_ms + em.jitter_ms   # the channel emulator adds it to BS_RX, UAV_RX and ECHO
    if one_way > b["air_to_bs"]:
        out.append(f"emulation.latency_ms + jitter_ms = {one_way:g} ms one way > the {b['air_to_bs']:g} ms the "
                   f"channel emulator -> BS hop has at dt = {1e3 * sc.swarm.dt:g} ms (rt_bs_deadline - rt_ul_close): "
                   "the BS will miss its uplink every period")
    if one_way > b["bs_to_air_to_agent"]:
        out.append(f"emulation.latency_ms + jitter_ms = {one_way:g} ms > the {b['bs_to_air_to_agent']:g} ms "
                   "BS -> channel emulator -> agent has (rt_apply - rt_dl_deadline): downlink samples will arrive after the apply")
    if round_trip_ms is not None and round_trip_ms > b["round_trip"]:
        out.append(f"measured round trip {round_trip_ms:.1f} ms > the period's budget {b['round_trip']:g} ms "
                   "(docs/architecture.md, latency budget): expect no control to arrive")
    return out
