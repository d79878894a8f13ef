"""The real-time schedule of a control period, written once for the channel emulator, the BS and
the agents.

Period k starts at ``t0 + k dt``; every event of the period is at a fraction of dt after that start
(``emulation.rt_*``, docs/architecture.md "Latency budget"):

===================  ==========================================  =========================
event                time after the period start                 who waits for it
===================  ==========================================  =========================
uplink slot t        ``t rt_ul_close dt / (2 UL)`` (t = 0..5)     agents send
uplink closes        ``rt_ul_close dt``                           the channel emulator
BS stops waiting     ``rt_bs_deadline dt``                        the BS (missing slots)
solver stops         ``(rt_dl_deadline - rt_solve_margin) dt``    the BS's downlink solver
DL_TX deadline       ``rt_dl_deadline dt``                        the BS (a later one is a miss)
downlink closes      ``(rt_dl_deadline + rt_apply) dt / 2``       the channel emulator
control applied      when complete, at the latest ``rt_apply dt`` agents
echo window ends     ``dt`` (the next period's start)             the BS's downlink sensing
===================  ==========================================  =========================

Lockstep runs have no schedule: each phase waits for its frames (or ``phase_timeout_s``).
"""
from __future__ import annotations

from dataclasses import dataclass

from isac_ota.config import EmulationConfig
from isac_ota.constants import UL_SLOTS


@dataclass(frozen=True)
class Schedule:
    t0: float          # start of period 0 (the launcher's START, time.time() seconds)
    dt: float          # control interval Delta_t (s)
    em: EmulationConfig  # the scenario's emulation section (its rt_* fractions)

    def start(self, k: int) -> float:
        return self.t0 + k * self.dt

    def period_at(self, now: float) -> int:
        """The period running at ``now`` (negative before t0)."""
        return int((now - self.t0) // self.dt)

    def uplink_slot(self, k: int, t: int) -> float:
        return self.start(k) + t * (self.em.rt_ul_close * self.dt / (2 * UL_SLOTS))

    def ul_close(self, k: int) -> float:
        return self.start(k) + self.em.rt_ul_close * self.dt

    def bs_deadline(self, k: int) -> float:
        return self.start(k) + self.em.rt_bs_deadline * self.dt

    def solver_stop(self, k: int) -> float:
        return self.start(k) + (self.em.rt_dl_deadline - self.em.rt_solve_margin) * self.dt

    def dl_deadline(self, k: int) -> float:
        return self.start(k) + self.em.rt_dl_deadline * self.dt

    def dl_close(self, k: int) -> float:
        return self.start(k) + 0.5 * (self.em.rt_dl_deadline + self.em.rt_apply) * self.dt

    def apply(self, k: int) -> float:
        return self.start(k) + self.em.rt_apply * self.dt

    def echo_end(self, k: int) -> float:
        return self.start(k) + self.dt
