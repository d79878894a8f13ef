"""The ISAC-OTA controller as a library: one BS period and one UAV's share of it.

These pure functions are the whole loop of a period, in the order the data flows:
agents -> channel emulator -> BS -> channel emulator -> agents.  The offline simulator composes them in one process; the
distributed emulation runs each group in its own process with the same functions on either side
of the wire, so both give the same numbers.  Everything that crosses a process boundary is
rounded to its wire type (complex64 samples) here, at the same place for both.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from isac_ota.config import Scenario
from isac_ota.constants import DL_SLOTS, UL_SLOTS
from isac_ota.math import music as mu
from isac_ota.math import uplink as ul
from isac_ota.math.channels import Channels, steering
from isac_ota.math.dynamics import uav_lqr
from isac_ota.math.rng import crandn, stream

if TYPE_CHECKING:
    from isac_ota.math.downlink import DownlinkSolution

WIRE = np.complex64


def object_geometry(scenario) -> tuple[float, float]:
    """(beta, alpha) of the sensed object: echo gain and angle, fixed by the scenario (as in draw_channels)."""
    from isac_ota.math.channels import azimuth, echo_gain

    ch, radar = scenario.channel, scenario.radar
    beta = echo_gain(radar.object_position, ch.bs_position, ch.c0, ch.eta_los, radar.rcs_factor, radar.beta_mode)
    alpha = float(azimuth(np.asarray(radar.object_position, float), ch.bs_position)[0])
    return beta, alpha


def run_gamma(scenario) -> float:
    """gamma_ul of the run, from the initial errors (as simulate computes it)."""
    from isac_ota.reference import initial_state, make_reference

    return uplink_gamma(scenario, initial_state(scenario) - make_reference(scenario, 1).x[0])


def wire(a) -> np.ndarray:
    """Round to the wire's sample type (complex64)."""
    return np.asarray(a).astype(WIRE)


# ---------------------------------------------------------------- agents (one UAV each)

def uplink_gamma(scenario, initial_error: np.ndarray) -> float:
    """gamma_ul: the paper's value, or sqrt(P_UAV)/max|y| from the run's initial errors (NOTES 7)."""
    upl = scenario.uplink
    if upl.gamma_mode == "paper":
        return float(upl.gamma_ul)
    peak = float(np.max(np.abs(initial_error))) if initial_error.size else 1.0
    return float(np.sqrt(upl.uav_tx_power) / max(peak, 1e-12))


def uav_uplink_samples(scenario, uav: int, period: int, error: np.ndarray, gamma: float) -> np.ndarray:
    """The 6 uplink samples gamma * y of one UAV, y = e + n (observation noise, eq. (ode1))."""
    y = np.asarray(error, float)
    std = scenario.swarm.obs_noise_std
    if std > 0:
        y = y + std * stream(scenario.seed, "obs", period, uav).standard_normal(6)
    return wire(gamma * y)


def uav_acceleration(z: np.ndarray, scale) -> np.ndarray:
    """u^(n) = Re{a z^(n)} (eq. (uav_receive1), NOTES 6) from the 3 received samples.
    ``scale`` is a, or the (3,) per-slot scaling a * s_t of the normalised power form."""
    return np.real(np.asarray(scale) * np.asarray(z, dtype=np.complex128))


# ---------------------------------------------------------------- the channel emulator

def uplink_noise(scenario, period: int) -> np.ndarray:
    """(Nr, 6) receiver noise of the 6 uplink slots."""
    return crandn(stream(scenario.seed, "noise_ul", period), (scenario.bs.antennas_rx, UL_SLOTS), scenario.sigma2)


def downlink_noise(scenario, period: int, n_uavs: int) -> np.ndarray:
    """(N, 3) UAV receiver noise of the 3 downlink slots."""
    return crandn(stream(scenario.seed, "noise_dl", period), (n_uavs, DL_SLOTS), scenario.sigma2)


def echo_noise(scenario, period: int) -> np.ndarray:
    return crandn(stream(scenario.seed, "noise_echo", period), (scenario.bs.antennas_rx, DL_SLOTS), scenario.sigma2)


def air_uplink_slot(H_ul: np.ndarray, tx: np.ndarray, G: np.ndarray, radar_tx: np.ndarray,
                    noise: np.ndarray) -> np.ndarray:
    """r[t] = sum_n h_n (gamma y_t^(n)) + G v_ul s[t] + eps[t] (eq. (receive1), NOTES 3).
    tx (N,) holds each UAV's sample (0 for a UAV whose frame was lost)."""
    r = H_ul @ tx.astype(np.complex128) + G @ radar_tx.astype(np.complex128) + noise
    return wire(r)


def air_downlink_slot(H_dl: np.ndarray, zeta: np.ndarray, noise: np.ndarray) -> np.ndarray:
    """z[t] = H_dl zeta[t] + eps[t]: every UAV's received sample of slot t, (N,)."""
    return wire(H_dl @ zeta.astype(np.complex128) + noise)


def air_echo_slot(G: np.ndarray, zeta: np.ndarray, noise: np.ndarray) -> np.ndarray:
    """r_dl[t] = G zeta[t] + eps_dl[t] (eq. (receive33))."""
    return wire(G @ zeta.astype(np.complex128) + noise)


def channel_estimate(scenario, ch: Channels, period: int) -> Channels:
    """The channel state the BS is given: perfect, or with relative estimation error; complex64."""
    std = scenario.channel.csi_error_std
    H_ul, H_dl = ch.H_ul, ch.H_dl
    if std > 0:
        rng = stream(scenario.seed, "csi", period)
        H_ul = H_ul + std * np.sqrt(np.mean(np.abs(H_ul) ** 2)) * crandn(rng, H_ul.shape)
        H_dl = H_dl + std * np.sqrt(np.mean(np.abs(H_dl) ** 2)) * crandn(rng, H_dl.shape)
    # C order, as decoded frames are: BLAS sums in a layout-dependent order, and the SCA turns
    # last-bit differences into visible ones
    c = np.ascontiguousarray
    return Channels(c(wire(H_ul)), c(wire(H_dl)), c(wire(ch.G)), ch.beta, ch.alpha)


# ---------------------------------------------------------------- the BS

@dataclass
class UplinkResult:
    u: np.ndarray                 # (N, 3) control signal u_k = Re{W_R r_k}
    alpha_ul: float               # uplink MUSIC estimate (nan: no estimate, too few slots received)
    music: mu.MusicResult | None  # the uplink MUSIC result (None: no estimate)
    lost_slots: int = 0
    t_control_ms: float = 0.0
    t_sensing_ms: float = 0.0
    sensing_slots: int = 0        # received slots the estimate used
    _sense_input: tuple | None = field(default=None, repr=False)  # (gamma H_ul, R, received) for the sensing half

    @property
    def spectrum_db(self) -> np.ndarray | None:
        """The uplink MUSIC spectrum on the BS grid (computed on first access; None: no estimate)."""
        return None if self.music is None else self.music.spectrum_db


@dataclass
class DownlinkResult:
    zeta: np.ndarray              # (Nt, 3) transmitted samples zeta[t] = W_T u~[t] + v s[t]
    a: float                      # UAV receive scaling a (Algorithm 2)
    scale: np.ndarray             # (3,) what each UAV multiplies slot t by: a, or a s_t (normalised form)
    solution: object | None       # DownlinkSolution (None for the ideal downlink)
    t_solve_ms: float = 0.0
    dl_power_w_max: float = float("nan")   # max expected per-antenna power of the 3 slots, W (nan: ideal)


class _Prepared(NamedTuple):
    """What ``BSController.prepare_channels`` computed ahead for one channel state."""
    csi: Channels
    gamma: float
    uplink: tuple[np.ndarray, np.ndarray]   # (H = gamma H_ul, the combiner C)
    chan: Any                               # the downlink's ChannelPrep; None: ideal downlink, unusable H_dl
    uplink_ms: float                        # what each took: counted in the period's reported times
    chan_ms: float


def _c128(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.complex128)   # layout fixed, see channel_estimate


@dataclass
class BSController:
    """The ISAC-OTA BS: Algorithm 1 (W_R, W_S), MUSIC and Algorithm 2, period by period."""
    scenario: Scenario
    n_uavs: int
    Kbar: np.ndarray = field(init=False)
    grid: np.ndarray = field(init=False)
    psi_grid: np.ndarray | None = field(init=False)
    music: mu.UlaMusic = field(init=False)
    last_slots: np.ndarray | None = field(init=False, default=None)
    warm: DownlinkSolution | None = field(init=False, default=None)
    _pre: _Prepared | None = field(init=False, default=None, repr=False)   # the latest prepare_channels

    def __post_init__(self):
        sw, bs = self.scenario.swarm, self.scenario.bs
        self.Kbar, _ = uav_lqr(sw.dt, sw.q_diag, sw.r_diag)
        radar = self.scenario.radar
        self.grid = mu.angle_grid(radar.music_grid)
        self.music = mu.UlaMusic(self.grid, bs.antennas_rx)
        # the grid-peak estimator's steering table (radar.music_estimator = grid only)
        self.psi_grid = steering(self.grid, bs.antennas_rx) if radar.music_estimator == "grid" else None

    # radar waveform: 6 uplink + 3 downlink samples of s[t] ~ CN(0, 1)
    def radar_waveform(self, period: int) -> np.ndarray:
        return crandn(stream(self.scenario.seed, "radar", period), UL_SLOTS + DL_SLOTS)

    def radar_uplink_tx(self, period: int) -> np.ndarray:
        """(Nt, 6) radar emission v_ul s[t] during the uplink: full per-antenna power steered to
        the configured look direction (NOTES 3: the echo is G v_ul s[t])."""
        bs, radar = self.scenario.bs, self.scenario.radar
        v_ul = np.sqrt(bs.p_bs) * np.conj(steering(radar.ul_beam_angle, bs.antennas_tx))
        return wire(np.outer(v_ul, self.radar_waveform(period)[:UL_SLOTS]))

    def prepare_channels(self, csi: Channels, gamma: float = 1.0) -> None:
        """The period's work that needs its channels only: the uplink combiner C of W_R (eq. (19)) and
        the downlink problem's ``ChannelPrep`` (A, the QR of Hs^H).  A real-time BS calls it when the
        period's CHANNEL_STATE arrives, ahead of the uplink slots, so that work is off the path between
        BS_RX and DL_TX (issue 14 section 1); ``uplink_control`` and ``downlink`` use it for this same
        ``csi`` object and compute it inline otherwise: the same numbers either way.  Channels the
        downlink cannot use (H_dl zero) or a combiner that fails are left to the period to report, as
        without the preparation."""
        self._pre = None
        t0 = time.perf_counter()
        try:
            comb = self._combiner(csi, gamma)
        except (ValueError, np.linalg.LinAlgError):
            return
        t1 = time.perf_counter()
        chan = None
        if self.scenario.downlink.mode != "ideal":
            from isac_ota.math import downlink as dl  # cvxpy is heavy: import on first use

            try:
                chan = dl.ChannelPrep(_c128(csi.H_dl), _c128(csi.G)).warm_up()
            except (ValueError, np.linalg.LinAlgError):
                chan = None
        # the times go into the uplink's and the downlink's reported times: a DIAG times the work, done
        # ahead or not (its t_period_ms is the wall time from the uplink to the DL_TX)
        self._pre = _Prepared(csi, gamma, comb, chan, 1e3 * (t1 - t0), 1e3 * (time.perf_counter() - t1))

    def _prepared(self, csi: Channels, gamma: float | None = None) -> _Prepared | None:
        pre = self._pre
        if pre is None or pre.csi is not csi or (gamma is not None and pre.gamma != gamma):
            return None
        return pre

    def _combiner(self, csi: Channels, gamma: float) -> tuple[np.ndarray, np.ndarray]:
        H = gamma * csi.H_ul.astype(np.complex128)
        psi_r = steering(csi.alpha, H.shape[0])
        return H, ul.combiner(H, psi_r, self.scenario.sigma2, self.scenario.uplink.w_form)

    def uplink(self, csi: Channels, R_slots: np.ndarray, received: np.ndarray | None = None,
               gamma: float = 1.0) -> UplinkResult:
        """u_k and the uplink sensing estimate from the 6 received slots R_slots (Nr, 6).
        ``received`` (6,) bool marks slots that arrived; for the control a missing slot is replaced
        by the same slot of the previous period (zero before any) and counted; the sensing uses the
        received slots only (``uplink_sensing``)."""
        return self.uplink_sensing(self.uplink_control(csi, R_slots, received, gamma))

    def uplink_control(self, csi: Channels, R_slots: np.ndarray, received: np.ndarray | None = None,
                       gamma: float = 1.0) -> UplinkResult:
        """The control half of ``uplink``: u_k = Re{W_R r_k} (the sensing fields are left unset,
        so a real-time BS can transmit before it runs MUSIC)."""
        t0 = time.perf_counter()
        R = np.array(R_slots, dtype=np.complex128)
        lost = 0
        got = None
        if received is not None and not np.all(received):
            got = np.asarray(received, bool)
            miss = ~got
            lost = int(miss.sum())
            R[:, miss] = 0.0 if self.last_slots is None else self.last_slots[:, miss]
        self.last_slots = R
        pre = self._prepared(csi, gamma)
        H, C = pre.uplink if pre is not None else self._combiner(csi, gamma)
        u = ul.control_from_slots(C, self.Kbar, R)
        ahead_ms = pre.uplink_ms if pre is not None else 0.0
        up = UplinkResult(u, float("nan"), None, lost, 1e3 * (time.perf_counter() - t0) + ahead_ms)
        up._sense_input = (H, R, got)
        return up

    def uplink_sensing(self, up: UplinkResult) -> UplinkResult:
        """The sensing half of ``uplink``: W_S and MUSIC (Section IV-B) on the slots that were
        received: a slot replaced for the control (last period's) carries the UAVs' signals through
        last period's channel, which this period's W_S does not null. Fewer than
        ``radar.min_snapshots`` received slots: no estimate (alpha_ul = nan, music None)."""
        t1 = time.perf_counter()
        assert up._sense_input is not None, "uplink_sensing runs once, after uplink_control"
        H, R, got = up._sense_input
        del up._sense_input
        if got is not None:
            R = R[:, got]
        up.sensing_slots = int(R.shape[1])
        if up.sensing_slots < self.scenario.radar.min_snapshots:
            up.alpha_ul, up.music = float("nan"), None
        else:
            d = ul.sensing_dim(H.shape[0], H.shape[1], self.scenario.uplink.sensing_dim)
            W_S = ul.sensing_matrix(H, d)
            res = self._music(W_S @ R, W_S, self.scenario.radar.music_normalize)
            up.alpha_ul, up.music = res.alpha, res
        up.t_sensing_ms = 1e3 * (time.perf_counter() - t1)
        return up

    def _music(self, X: np.ndarray, W: np.ndarray | None, normalize: bool) -> mu.MusicResult:
        """MUSIC with the configured estimator: the continuous optimum (default) or the grid peak."""
        if self.psi_grid is None:
            return self.music.estimate(X, W, normalize=normalize)
        steer = self.psi_grid if W is None else W @ self.psi_grid
        return mu.music(X, steer, self.grid, normalize=normalize)

    def downlink(self, period: int, csi: Channels, u: np.ndarray, deadline: float | None = None) -> DownlinkResult:
        """Algorithm 2 (or the ideal downlink): the 3 transmitted vectors zeta[t] and a.  ``deadline``
        (time.perf_counter() value, real-time BS): the solver returns its best feasible point by then."""
        s = self.radar_waveform(period)[UL_SLOTS:]
        u_slots = np.asarray(u, float).T  # (3, N): row t is u~[t]
        if self.scenario.downlink.mode == "ideal":
            return DownlinkResult(wire(u_slots.T), 1.0, np.ones(DL_SLOTS), None)
        from isac_ota.math import downlink as dl  # cvxpy is heavy: import on first use

        t0 = time.perf_counter()
        pre = self._prepared(csi)
        chan = None if pre is None else pre.chan
        H_dl, G = (chan.H, chan.G) if chan is not None else (_c128(csi.H_dl), _c128(csi.G))
        sol = dl.solve_downlink(u_slots, H_dl, G,
                                self.scenario.sigma2, self.scenario.gamma_snr, self.scenario.bs.p_bs,
                                self.scenario.downlink, warm=self.warm, deadline=deadline, chan=chan)
        t1 = time.perf_counter()
        self.warm = sol
        zeta = sol.zeta(u_slots, s)
        ahead_ms = pre.chan_ms if pre is not None and chan is not None else 0.0
        return DownlinkResult(wire(zeta), float(sol.a), np.asarray(sol.uav_scale, float), sol, 1e3 * (t1 - t0) + ahead_ms,
                              sol.dl_power_w_max(u_slots))

    def sense_downlink(self, echo: np.ndarray) -> mu.MusicResult | None:
        """MUSIC on the received downlink echo snapshots (Nr, T <= 3), a = psi(alpha, Nr); None
        (no estimate) with fewer than ``radar.min_snapshots`` of them."""
        echo = np.asarray(echo)
        if echo.ndim != 2 or echo.shape[1] < self.scenario.radar.min_snapshots:
            return None
        return self._music(echo.astype(np.complex128), None, True)
