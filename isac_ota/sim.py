"""The offline simulator: K periods of the whole loop in one process, deterministic per seed.

Per period k (the order of the distributed emulation): each UAV reads its state and sends
gamma*y over 6 uplink slots; the channel emulator superposes them with the radar echo and noise; the BS builds
u_k = Re{W_R r_k} and senses (W_S, MUSIC); it solves the downlink (Algorithm 2) and transmits; the
channel emulator delivers each UAV its 3 samples and the BS its echo; each UAV applies Re{a z} plus its
reference feed-forward.  Baselines (LQR, MPC, Tx-power OTA) replace the BS's control law.
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field

import numpy as np

from isac_ota import controller as ctl
from isac_ota.math.channels import draw_channels
from isac_ota.math.dynamics import step
from isac_ota.period import bs_period, sense_echo
from isac_ota.reference import initial_state, make_reference
from isac_ota.summary import RunSummary


@dataclass
class SimResult:
    controller: str
    uavs: int
    antennas: int
    periods: int
    states: np.ndarray                       # (K+1, N, 6)
    references: np.ndarray                   # (K+1, N, 6)
    state_error: list = field(default_factory=list)    # per period: mean |x_k - x_ref_k|
    alpha_ul: list = field(default_factory=list)
    alpha_dl: list = field(default_factory=list)
    alpha_true: float = float("nan")
    snr_db: list = field(default_factory=list)         # min achieved downlink sensing SNR per period
    dl_power_w: list = field(default_factory=list)     # per period: max expected per-antenna DL power, W
    timings_ms: dict = field(default_factory=dict)
    spectra: dict = field(default_factory=dict)        # last MUSIC spectra (grid, ul, dl) in dB
    downlink_methods: dict = field(default_factory=dict)  # periods per downlink method (what solved them)

    def run_summary(self) -> RunSummary:
        s = RunSummary(self.controller, self.uavs, self.antennas, self.periods,
                       state_error=[float(v) for v in self.state_error],
                       mean_abs_state_error=float(np.mean(self.state_error)),
                       final_state_error=float(self.state_error[-1]),
                       timings_ms={k: float(np.median(v)) for k, v in self.timings_ms.items() if v})
        for name, est in (("ul", self.alpha_ul), ("dl", self.alpha_dl)):
            a = np.array(est, float)
            ok = np.isfinite(a)          # nan: no estimate that period (too few snapshots)
            if ok.any():
                setattr(s, f"sensing_error_{name}_rad", float(np.mean(np.abs(a[ok] - self.alpha_true))))
            if a.size and not ok.all():
                setattr(s, f"sensing_missing_{name}", int(np.sum(~ok)))
        if self.snr_db:
            s.min_sensing_snr_db = float(np.min(self.snr_db))
        if self.dl_power_w:
            s.dl_power_w_max = float(np.max(self.dl_power_w))
        if self.downlink_methods:
            s.extra["downlink_methods"] = dict(sorted(self.downlink_methods.items()))
        return s

    def summary(self) -> dict:
        """``run_summary().to_dict()``: what ``simulate --json`` prints."""
        return self.run_summary().to_dict()


def _progress(total: int, enabled: bool, desc: str):
    if not enabled:
        return None
    from tqdm import tqdm
    return tqdm(total=total, desc=desc, file=sys.stderr, unit="period", leave=False)


def simulate(scenario, progress: bool | None = None) -> SimResult:
    """Run ``scenario.swarm.periods`` periods of ``scenario.controller.kind``."""
    sw = scenario.swarm
    K, N = sw.periods, sw.uavs
    kind = scenario.controller.kind
    ref = make_reference(scenario, K)
    x = initial_state(scenario)
    states = np.empty((K + 1, N, 6))
    states[0] = x
    res = SimResult(kind, N, scenario.bs.antennas_rx, K, states, ref.x)
    times: dict[str, list[float]] = {"uplink": [], "sensing": [], "downlink": [], "period": []}
    res.timings_ms = times

    bs = ctl.BSController(scenario, N)
    gamma = ctl.uplink_gamma(scenario, x - ref.x[0])
    baseline = _baseline(scenario, kind, x - ref.x[0])
    bar = _progress(K, sys.stderr.isatty() if progress is None else progress, kind)
    try:
        for k in range(K):
            t_start = time.perf_counter()
            e = x - ref.x[k]
            res.state_error.append(float(np.mean(np.abs(e))))
            ch = draw_channels(scenario, x[:, :3], k)
            res.alpha_true = ch.alpha
            if kind == "isac-ota":
                u_rx = _isac_period(scenario, bs, ch, e, k, gamma, res, times)
            elif kind == "lqr":
                u_rx = -e @ bs.Kbar.T
            else:
                u_rx = baseline(e, ch, k)
            x = step(x, u_rx + ref.a[k], sw.dt)
            states[k + 1] = x
            times["period"].append(1e3 * (time.perf_counter() - t_start))
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    for key in ("ul", "dl"):   # the last period's MUSIC spectra, evaluated on the grid
        if key in res.spectra:
            res.spectra[key] = res.spectra[key].spectrum_db
    return res


def _baseline(scenario, kind, initial_error):
    if kind in ("isac-ota", "lqr"):
        return None
    from isac_ota.math import baselines
    if kind == "mpc":
        sw, c = scenario.swarm, scenario.controller
        m = baselines.MPC(sw.dt, sw.q_diag, sw.r_diag, c.mpc_horizon, c.mpc_accel_max)
        return lambda e, ch, k: m.control(e)
    if kind == "txpower-ota":
        t = baselines.TxPowerOTA(scenario, initial_error=initial_error)   # its gamma: uplink.gamma_mode
        return lambda e, ch, k: t.control(e, ch, k)
    raise ValueError(f"unknown controller {kind!r}")


def _isac_period(scenario, bs: ctl.BSController, ch, e, k, gamma, res: SimResult, times) -> np.ndarray:
    """One ISAC-OTA period through the same functions the processes use."""
    N = e.shape[0]
    # agents -> channel emulator
    tx = np.stack([ctl.uav_uplink_samples(scenario, n, k, e[n], gamma) for n in range(N)])  # (N, 6)
    radar_tx = bs.radar_uplink_tx(k)
    noise = ctl.uplink_noise(scenario, k)
    R = np.column_stack([ctl.air_uplink_slot(ch.H_ul, tx[:, t], ch.G, radar_tx[:, t], noise[:, t])
                         for t in range(ctl.UL_SLOTS)])
    csi = ctl.channel_estimate(scenario, ch, k)
    # BS (the one BS period every caller runs: isac_ota/period.py)
    p = bs_period(bs, k, csi, R, None, gamma)
    if p.error is not None:
        raise p.error
    up, down = p.up, p.down
    assert down is not None
    res.alpha_ul.append(up.alpha_ul)
    times["uplink"].append(up.t_control_ms)
    times["sensing"].append(up.t_sensing_ms)
    times["downlink"].append(down.t_solve_ms)
    # channel emulator -> agents, channel emulator -> BS echo
    if scenario.downlink.mode == "ideal":
        Z = down.zeta  # (N, 3)
    else:
        dn = ctl.downlink_noise(scenario, k, N)
        Z = np.column_stack([ctl.air_downlink_slot(ch.H_dl, down.zeta[:, t], dn[:, t]) for t in range(ctl.DL_SLOTS)])
        en = ctl.echo_noise(scenario, k)
        echo = np.column_stack([ctl.air_echo_slot(ch.G, down.zeta[:, t], en[:, t]) for t in range(ctl.DL_SLOTS)])
        dres = sense_echo(bs, echo)
        res.alpha_dl.append(float("nan") if dres is None else dres.alpha)
        if dres is not None:
            res.spectra["dl"] = dres   # MusicResult: its spectrum is computed once, after the run
        if down.solution is not None:
            res.snr_db.append(p.snr_db)
            how = p.method()
            res.downlink_methods[how] = res.downlink_methods.get(how, 0) + 1
            res.dl_power_w.append(float(down.dl_power_w_max))
    res.spectra["grid"] = bs.grid
    if up.music is not None:
        res.spectra["ul"] = up.music
    return np.stack([ctl.uav_acceleration(Z[n], down.scale) for n in range(N)])
