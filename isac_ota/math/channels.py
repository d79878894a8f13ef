"""Geometric ULA channels and the radar response (Section II-B, eqs. (eq02) and G).

psi(theta, M) = [exp(j pi m cos theta)], m = 0..M-1 (NOTES 1: the printed vector has M+1 entries,
which no M-antenna array has). theta is the angle to the array axis (x axis), in [0, pi].
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from isac_ota.math.rng import crandn, stream


def steering(theta, M: int) -> np.ndarray:
    """psi(theta, M); theta scalar -> (M,), theta array (G,) -> (M, G)."""
    m = np.arange(M)
    th = np.asarray(theta, dtype=float)
    if th.ndim == 0:
        return np.exp(1j * np.pi * m * np.cos(th))
    return np.exp(1j * np.pi * np.outer(m, np.cos(th)))


def azimuth(points: np.ndarray, origin) -> np.ndarray:
    """Angle to the array (x) axis in the horizontal plane, in [0, pi]: arccos(dx / rho_xy)."""
    d = np.atleast_2d(points)[:, :2] - np.asarray(origin)[:2]
    rho = np.hypot(d[:, 0], d[:, 1])
    rho = np.where(rho > 0, rho, 1.0)
    return np.arccos(np.clip(d[:, 0] / rho, -1.0, 1.0))


def distance(points: np.ndarray, origin) -> np.ndarray:
    d = np.linalg.norm(np.atleast_2d(points) - np.asarray(origin), axis=1)
    return np.maximum(d, 1.0)  # the path-loss law holds beyond the 1 m reference distance


@dataclass(frozen=True)
class LinkDraw:
    """Per-link path gains rho (N, L) complex and angles theta (N, L) rad; column 0 is the LoS."""
    rho: np.ndarray
    theta: np.ndarray


def draw_links(points, origin, L, c0, eta_los, eta_nlos, rng, convention="corrected",
               nlos=None) -> LinkDraw:
    """LoS gain sqrt(C0 d^-eta_LoS) at the geometric angle; L-1 NLoS paths with
    rho ~ CN(0, C0 d^-eta_NLoS/(L-1)) and angles U[0, pi) (corrected) or U[-pi/2, pi/2) (printed).
    ``nlos``: a LinkDraw whose NLoS unit gains/angles are reused (static NLoS); its gains are
    unit-variance and get rescaled by the current distance."""
    pts = np.atleast_2d(points)
    n = pts.shape[0]
    d = distance(pts, origin)
    rho = np.empty((n, L), complex)
    theta = np.empty((n, L))
    rho[:, 0] = np.sqrt(c0 * d ** (-eta_los))
    theta[:, 0] = azimuth(pts, origin)
    if L > 1:
        if nlos is None:
            unit, ang = unit_nlos(n, L, rng, convention)
        else:
            unit, ang = nlos.rho, nlos.theta
        rho[:, 1:] = unit * np.sqrt(c0 * d ** (-eta_nlos) / (L - 1))[:, None]
        theta[:, 1:] = ang
    return LinkDraw(rho, theta)


def unit_nlos(n, L, rng, convention="corrected"):
    """Unit-variance NLoS gains and their angles, (n, L-1) each."""
    unit = crandn(rng, (n, L - 1))
    if convention == "corrected":
        ang = rng.uniform(0.0, np.pi, (n, L - 1))
    else:
        ang = rng.uniform(-np.pi / 2, np.pi / 2, (n, L - 1))
    return unit, ang


def channel_matrix(link: LinkDraw, M: int) -> np.ndarray:
    """(M, N): column n is h_n = sum_l rho_{n,l} psi(theta_{n,l}, M) (uplink orientation)."""
    # psi entries e^m by doubling (e^(f+j) = e^j e^f for the f powers already there): one complex exp
    # per path instead of M, log2 M multiplies, and the sum over paths as one contraction (the channel
    # emulator redraws every link each period: N = 50, M = 60, L = 10 took 0.90 ms with a multiply per m)
    e1 = np.exp(1j * np.pi * np.cos(link.theta))          # (n, L)
    steer = np.empty((M,) + e1.shape, complex)
    steer[0] = 1.0
    f = 1
    while f < M:
        c = min(f, M - f)
        np.multiply(steer[:c], steer[f - 1] * e1, out=steer[f:f + c])
        f += c
    return np.einsum("mnl,nl->mn", steer, link.rho)


def echo_gain(object_position, bs_position, c0, eta_los, rcs_factor=0.1, mode="amplitude") -> float:
    """beta: 0.1 sqrt(C0 d^-2.5) (amplitude reading, NOTES 13) or 0.1 C0 d^-2.5 (as printed)."""
    d = float(distance(np.asarray(object_position, float), bs_position)[0])
    power = c0 * d ** (-eta_los)
    return rcs_factor * (np.sqrt(power) if mode == "amplitude" else power)


def radar_response(beta: float, alpha: float, Nr: int, Nt: int) -> np.ndarray:
    """G = beta psi(alpha, Nr) psi(alpha, Nt)^T (rank one)."""
    return beta * np.outer(steering(alpha, Nr), steering(alpha, Nt))


@dataclass(frozen=True)
class Channels:
    """One period's channels. H_ul (Nr, N) raw (no gamma), H_dl (N, Nt), G (Nr, Nt)."""
    H_ul: np.ndarray
    H_dl: np.ndarray
    G: np.ndarray
    beta: float
    alpha: float


@dataclass(frozen=True)
class NlosPart:
    """What a period's channels take from the random draw alone, not from where the UAVs are (block
    fading): every link's NLoS paths as a unit-gain array response, sum_{l>=1} g_{n,l} psi(theta_{n,l}, M)
    with g ~ CN(0, 1) (the path loss scales column n by sqrt(C0 d_n^-eta_NLoS / (L-1))); ul (Nr, n),
    dl (Nt, n) (None: the reciprocal downlink); both None with L = 1 (LoS only).  The channel emulator
    draws it for the next period off the critical path (``draw_nlos``), so a POSE costs the geometry."""
    ul: np.ndarray | None
    dl: np.ndarray | None


def draw_nlos(scenario, n: int, period: int) -> NlosPart:
    """The NLoS part of period ``period``'s channels for n UAVs (deterministic in (seed, period); period
    0's with ``channel.nlos = 'static'``)."""
    ch, bs = scenario.channel, scenario.bs
    if ch.paths <= 1:
        return NlosPart(None, None)
    draw_period = 0 if ch.nlos == "static" else period
    unit, ang = unit_nlos(n, ch.paths, stream(scenario.seed, "channel_ul", draw_period), ch.angle_convention)
    ul = channel_matrix(LinkDraw(unit, ang), bs.antennas_rx)
    if ch.downlink_nlos == "reciprocal":
        return NlosPart(ul, None)
    rng = stream(scenario.seed, "channel_dl", draw_period)
    if ch.downlink_nlos == "printed":        # new gains on the uplink's angles
        unit_dl, ang_dl = crandn(rng, (n, ch.paths - 1)), ang
    else:
        unit_dl, ang_dl = unit_nlos(n, ch.paths, rng, ch.angle_convention)
    return NlosPart(ul, channel_matrix(LinkDraw(unit_dl, ang_dl), bs.antennas_tx))


def draw_channels(scenario, positions: np.ndarray, period: int, nlos: NlosPart | None = None) -> Channels:
    """The channels of period ``period`` from the UAVs' current positions (block fading): the LoS
    path from the geometry, plus the period's NLoS part (``draw_nlos``, or ``nlos`` drawn ahead)
    scaled by each link's NLoS path loss.

    Deterministic in (scenario.seed, period); with ``channel.nlos = 'static'`` the NLoS draws
    are those of period 0 for the whole run (LoS still follows the positions)."""
    ch, bs, radar = scenario.channel, scenario.bs, scenario.radar
    Nr, Nt = bs.antennas_rx, bs.antennas_tx
    pts = np.atleast_2d(positions)
    n = pts.shape[0]
    if nlos is None:
        nlos = draw_nlos(scenario, n, period)
    for part, M in ((nlos.ul, Nr), (nlos.dl, Nt)):
        if part is not None and part.shape != (M, n):
            raise ValueError(f"NLoS part of shape {part.shape} for {n} UAVs and {M} antennas")
    d = distance(pts, ch.bs_position)
    los = LinkDraw(np.sqrt(ch.c0 * d ** (-ch.eta_los))[:, None].astype(complex), azimuth(pts, ch.bs_position)[:, None])
    s = np.sqrt(ch.c0 * d ** (-ch.eta_nlos) / max(ch.paths - 1, 1))
    H_ul = channel_matrix(los, Nr)
    if nlos.ul is not None:
        H_ul += nlos.ul * s
    if ch.downlink_nlos == "reciprocal":
        H_dl = H_ul.T.copy()
    else:
        H_t = channel_matrix(los, Nt)
        if nlos.dl is not None:
            H_t += nlos.dl * s
        H_dl = np.ascontiguousarray(H_t.T)
    beta = echo_gain(radar.object_position, ch.bs_position, ch.c0, ch.eta_los, radar.rcs_factor, radar.beta_mode)
    alpha = float(azimuth(np.asarray(radar.object_position, float), ch.bs_position)[0])
    return Channels(H_ul, H_dl, radar_response(beta, alpha, Nr, Nt), beta, alpha)
