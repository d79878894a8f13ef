"""The one configuration type: a typed, validated scenario.

A scenario is loaded from TOML (``Scenario.from_toml``), from a dict, or built from the
defaults, which are the paper's Table I with the NOTES readings (corrected forms, docs/model.md
"Readings of the paper") switched on.
Every field declares its allowed range or choices; a bad value raises ``ConfigError`` naming
the field (``section.key``) and what is allowed.  Processes receive the resulting frozen
object and never re-validate.
"""
from __future__ import annotations

import dataclasses
import json
import math
import re
import tomllib
from dataclasses import dataclass, field
from typing import Any, get_type_hints


class ConfigError(ValueError):
    """A configuration value outside its allowed range or choices."""


def _f(default, *, lo=None, hi=None, choices=None, lo_open=False, doc=""):
    """A dataclass field with its validation rule in the metadata."""
    meta = {"lo": lo, "hi": hi, "choices": choices, "lo_open": lo_open, "doc": doc}
    if isinstance(default, (list, tuple)):
        return field(default_factory=lambda d=tuple(default): d, metadata=meta)
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class SwarmConfig:
    uavs: int = _f(50, lo=1, hi=10000, doc="N, number of UAVs (Table I: 50)")
    dt: float = _f(0.02, lo=1e-4, hi=10.0, doc="control interval Delta_t in s (Table I: 0.02)")
    periods: int = _f(600, lo=1, hi=10_000_000, doc="K, control periods to run")
    q_diag: tuple = _f((1.0, 1.0, 1.0, 0.1, 0.1, 0.1), lo=0.0, doc="diagonal of Qbar (Table I)")
    r_diag: tuple = _f((1.0, 1.0, 1.0), lo=0.0, lo_open=True, doc="diagonal of Rbar (Table I)")
    init_xy_range: tuple = _f((0.0, 100.0), lo=-1e6, hi=1e6, doc="initial x, y ~ U(lo, hi) m")
    init_z: float = _f(0.0, lo=-1e4, hi=1e4, doc="initial altitude m (Table I: 0)")
    obs_noise_std: float = _f(0.0, lo=0.0, hi=1e3, doc="sigma_n, std of each UAV's state observation noise")


@dataclass(frozen=True)
class ReferenceConfig:
    kind: str = _f("formation", choices=("formation", "paths"),
                   doc="formation: hold a grid; paths: lines and circles as in Fig. 8")
    altitude: float = _f(10.0, lo=-1e4, hi=1e4, doc="reference altitude m")
    spacing: float = _f(10.0, lo=0.0, hi=1e4, doc="formation grid spacing m")
    center: tuple = _f((50.0, 50.0), lo=-1e6, hi=1e6, doc="formation / paths centre (x, y) m")
    speed: float = _f(2.0, lo=0.0, hi=100.0, doc="path speed m/s")
    radius: float = _f(15.0, lo=0.0, lo_open=True, hi=1e4, doc="circle radius m")


@dataclass(frozen=True)
class ChannelConfig:
    bs_position: tuple = _f((0.0, 0.0, 5.0), lo=-1e6, hi=1e6, doc="BS xyz m (Table I)")
    paths: int = _f(10, lo=1, hi=1000, doc="L, paths per link (1 LoS + L-1 NLoS)")
    c0: float = _f(1e-3, lo=0.0, lo_open=True, hi=1.0, doc="C0, path loss at 1 m")
    eta_los: float = _f(2.5, lo=0.0, hi=10.0, doc="LoS path-loss exponent")
    eta_nlos: float = _f(3.0, lo=0.0, hi=10.0, doc="NLoS path-loss exponent")
    angle_convention: str = _f("corrected", choices=("corrected", "printed"),
                               doc="NLoS path angles: corrected: U[0, pi); printed: U[-pi/2, pi/2) as printed (with cos this folds every path into half the spatial spectrum). psi has M entries in both: the printed M+1-entry vector fits no M-antenna array (NOTES 1)")
    nlos: str = _f("block", choices=("block", "static"),
                   doc="block: NLoS gains/angles re-drawn every period; static: drawn once per run")
    downlink_nlos: str = _f("independent", choices=("independent", "reciprocal", "printed"),
                            doc="independent: own draws (NOTES 12); reciprocal: h_dl = h_ul^T (needs Nt = Nr); printed: reuse uplink angles")
    csi_error_std: float = _f(0.0, lo=0.0, hi=10.0, doc="relative std of the BS's channel-estimate error")


@dataclass(frozen=True)
class BSConfig:
    antennas_rx: int = _f(60, lo=1, hi=4096, doc="Nr, BS receive antennas")
    antennas_tx: int = _f(60, lo=1, hi=4096, doc="Nt, BS transmit antennas")
    p_bs: float = _f(1.0, lo=0.0, lo_open=True, hi=1e6, doc="P_BS, per-antenna power W")
    sigma2_dbw: float = _f(-110.0, lo=-300.0, hi=100.0, doc="sigma^2, receiver noise variance dBW")


@dataclass(frozen=True)
class UplinkConfig:
    gamma_mode: str = _f("paper", choices=("paper", "power"),
                         doc="paper: gamma_ul as set; power: sqrt(P_UAV)/max|y| (NOTES 7)")
    gamma_ul: float = _f(100.0, lo=0.0, lo_open=True, hi=1e12, doc="gamma_ul (Table I: 100)")
    uav_tx_power: float = _f(0.1, lo=0.0, lo_open=True, hi=1e3, doc="UAV Tx power W (Table I: 0.1)")
    w_form: str = _f("corrected", choices=("corrected", "printed"),
                     doc="W_R closed form: corrected (NOTES 5) or as printed in eq. (W)")
    sensing_dim: int = _f(0, lo=0, hi=4096, doc="d, columns of W_S^H; 0 = auto (Nr - N, at least 2)")


@dataclass(frozen=True)
class RadarConfig:
    object_position: tuple = _f((10.0, 10.0, 1.0), lo=-1e6, hi=1e6, doc="sensed object xyz m (Table I)")
    beta_mode: str = _f("amplitude", choices=("amplitude", "printed"),
                        doc="amplitude: beta = 0.1 sqrt(C0 d^-2.5); printed: 0.1 C0 d^-2.5 (NOTES 13)")
    rcs_factor: float = _f(0.1, lo=0.0, hi=1e6, doc="the 0.1 factor of beta")
    ul_beam_angle: float = _f(math.pi / 4, lo=0.0, hi=math.pi,
                              doc="look direction of the radar beam radiated during the uplink (rad)")
    music_grid: int = _f(3142, lo=16, hi=10_000_000,
                         doc="MUSIC grid points on [0, pi]: where the reported spectrum is evaluated (and, with music_estimator = grid, searched)")
    music_estimator: str = _f("continuous", choices=("continuous", "grid"),
                              doc="continuous: the maximum of the MUSIC output over [0, pi] (ULA polynomial, FFT search + Newton; no grid bias); grid: the largest music_grid point refined by a parabola (biased by up to ~1.5e-4 rad at 3142 points)")
    music_normalize: bool = _f(True, doc="normalise a(alpha) in the MUSIC spectrum (uplink a = W_S psi)")
    min_snapshots: int = _f(1, lo=1, hi=6,
                            doc="fewest received snapshots (uplink slots / downlink echoes) MUSIC estimates from; fewer: no estimate for that period")


@dataclass(frozen=True)
class DownlinkConfig:
    mode: str = _f("sca", choices=("sca", "ideal"), doc="sca: Algorithm 2; ideal: u delivered exactly")
    solver: str = _f("fast", choices=("fast", "cvxpy"), doc="P2-2 solver: fast (dual interior point) or cvxpy (the reference)")
    gamma_snr_db: float = _f(20.0, lo=-100.0, hi=200.0, doc="gamma_SNR dB (paper: 10..70)")
    power_form: str = _f("per-slot", choices=("normalised", "per-slot", "printed"),
                         doc="per-antenna power (NOTES 10): per-slot (default): what each antenna actually radiates in each slot, |[W u[t]]_m|^2+|v_m|^2 <= P_BS; normalised: u[t] scaled to unit power (scale known to the UAVs) under the paper's row-norm constraint (exceeds P_BS in what is radiated, see docs/model.md); printed: row norm on the raw u")
    snr_noise: str = _f("Nr", choices=("Nr", "printed"), doc="SNR denominator Nr sigma^2 (NOTES 9) or N sigma^2 as printed")
    taylor: str = _f("corrected", choices=("corrected", "printed"), doc="SCA minoriser (NOTES 11)")
    sca_max_iter: int = _f(20, lo=1, hi=1000, doc="SCA iteration cap")
    sca_tol: float = _f(1e-4, lo=0.0, lo_open=True, hi=1.0, doc="SCA stop: relative objective change")


@dataclass(frozen=True)
class ControllerConfig:
    kind: str = _f("isac-ota", choices=("isac-ota", "lqr", "txpower-ota", "mpc"), doc="controller")
    mpc_horizon: int = _f(20, lo=1, hi=10000, doc="MPC horizon (periods)")
    mpc_accel_max: float = _f(10.0, lo=0.0, lo_open=True, hi=1e4, doc="MPC |acceleration| bound m/s^2")


# per-link impairment keys (channel_emulator/impairments.py LinkParams; "latency" = latency_ms):
# name -> (lo, hi) or choices
LINK_KEYS: dict[str, tuple[Any, Any]] = {"loss": (0.0, 1.0), "latency_ms": (0.0, 60000.0), "latency": (0.0, 60000.0),
             "jitter_ms": (0.0, 60000.0), "model": ("bernoulli", "gilbert-elliott"), "p_gb": (0.0, 1.0),
             "p_bg": (0.0, 1.0), "loss_bad": (0.0, 1.0), "loss_good": (0.0, 1.0)}
_LINK_RE = re.compile(r"^(ul|echo|(ul|dl)/(0|[1-9][0-9]{0,8}))$")
_KEY_CHUNK = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")   # protocol/keys.py ids: no '*', '$', '?', '#'


@dataclass(frozen=True)
class EmulationConfig:
    """The distributed emulation: clock, the channel emulator's impairments, Zenoh. Owned by the process layer."""
    clock: str = _f("lockstep", choices=("lockstep", "realtime"),
                    doc="lockstep: each phase waits for its frames (deterministic); realtime: slots on a wall clock")
    phase_timeout_s: float = _f(5.0, lo=0.0, lo_open=True, hi=3600.0, doc="lockstep: the channel emulator's longest wait for a phase's frames (the BS waits 2x, agents 3x, against a silent channel emulator)")
    ul_loss: float = _f(0.0, lo=0.0, hi=1.0, doc="uplink frame loss probability (per link and slot)")
    dl_loss: float = _f(0.0, lo=0.0, hi=1.0, doc="downlink frame loss probability (per link and slot)")
    loss_model: str = _f("bernoulli", choices=("bernoulli", "gilbert-elliott"), doc="loss process")
    ge_p_good_bad: float = _f(0.05, lo=0.0, hi=1.0, doc="Gilbert-Elliott P(good -> bad) per slot")
    ge_p_bad_good: float = _f(0.3, lo=0.0, hi=1.0, doc="Gilbert-Elliott P(bad -> good) per slot")
    ge_loss_bad: float = _f(0.8, lo=0.0, hi=1.0, doc="Gilbert-Elliott loss probability in the bad state")
    ge_loss_good: float = _f(0.0, lo=0.0, hi=1.0, doc="Gilbert-Elliott loss probability in the good state")
    latency_ms: float = _f(0.0, lo=0.0, hi=60000.0, doc="fixed one-way latency added by the channel emulator, ms")
    jitter_ms: float = _f(0.0, lo=0.0, hi=60000.0, doc="uniform latency jitter added by the channel emulator, ms")
    prefix: str = _f("isac", doc="Zenoh key prefix: '/'-separated chunks of A-Z a-z 0-9 _ . - (no wildcards)")
    zenoh_mode: str = _f("peer", choices=("peer", "client"), doc="Zenoh session mode")
    zenoh_connect: str = _f("", doc="comma-separated Zenoh endpoints to connect to, e.g. tcp/10.0.0.2:7447")
    zenoh_listen: str = _f("", doc="comma-separated Zenoh endpoints to listen on")
    zenoh_config_file: str = _f("", doc="a Zenoh JSON5 config file every process of the run starts from (explicit endpoints and the TLS fields still apply)")
    tls_ca: str = _f("", doc="TLS: the CA certificate (PEM) every Zenoh link is verified against; empty: no TLS (docs/security.md)")
    tls_cert: str = _f("", doc="mutual TLS: each process's certificate (PEM); {name} is the process (bs, air, agent-0-4, launcher, recorder), e.g. certs/{name}.pem")
    tls_key: str = _f("", doc="mutual TLS: each process's private key (PEM), e.g. certs/{name}.key")
    clock_offset_max_ms: float = _f(2.0, lo=0.0, lo_open=True, hi=1e6, doc="realtime: the run refuses to start when a role's measured clock offset to the coordinator exceeds this (NTP on a LAN keeps well under 1 ms)")
    ul_uav_loss: float = _f(0.0, lo=0.0, hi=1.0,
                            doc="per-UAV uplink transmission loss (the sample drops out of the superposition; counted by the channel emulator). ul_loss is the BS's loss of a whole received slot")
    link_overrides: str = _f("", doc='per-link impairments, a TOML table, e.g. [emulation.link_overrides] "dl/3" = {loss = 0.5, latency_ms = 2}; links: ul, ul/<n>, dl/<n>, echo; keys: ' + ", ".join(LINK_KEYS) + ' (the JSON string form is deprecated, still read; stored as canonical JSON)')
    rt_ul_close: float = _f(0.45, lo=0.0, lo_open=True, hi=1.0, doc="realtime: the channel emulator closes the uplink at this fraction of dt")
    rt_bs_deadline: float = _f(0.55, lo=0.0, lo_open=True, hi=1.0, doc="realtime: the BS stops waiting for uplink slots at this fraction of dt")
    rt_dl_deadline: float = _f(0.85, lo=0.0, lo_open=True, hi=1.0, doc="realtime: DL_TX sent after this fraction of dt is a deadline miss")
    rt_solve_margin: float = _f(0.20, lo=0.0, hi=1.0, doc="realtime: the downlink solver stops this fraction of dt before the DL_TX deadline (0.65 dt: the channel emulator and the agents' apply after it take ~0.3-0.4 dt on a busy host, so a later stop pushes the next period's uplink late) and the BS sends its best feasible point (status 'time-limit'); lockstep runs are not limited")
    rt_apply: float = _f(0.97, lo=0.0, lo_open=True, hi=1.0, doc="realtime: agents apply the control as soon as their downlink is complete, at the latest (or count it lost) at this fraction of dt")
    failsafe_s: float = _f(1.0, lo=0.0, lo_open=True, hi=3600.0, doc="agent failsafe: no control for this long -> vehicle.hold()")
    batch: bool = _f(True, doc="batched frames: one UPLINK_BATCH / POSE_BATCH per agent process and period, one UAV_RX_BATCH back, BS_RX_BATCH, DL_TX_BATCH and BS_RADAR_TX_BATCH (false: one frame per UAV and slot)")


@dataclass(frozen=True)
class VehicleConfig:
    """How the agents fly their UAVs (uav_agent/vehicles/fleet.py; docs/sitl.md). The agent's
    no-control failsafe is emulation.failsafe_s."""
    backend: str = _f("builtin", choices=("builtin", "integrator", "mavlink"),
                      doc="builtin: built-in MAVLink vehicles (vehicle_sim) started by `isac-ota run`; integrator: in-process double integrator (bit-for-bit `simulate`); mavlink: external SITL / real autopilots at vehicle.connection")
    connection: str = _f("tcp:127.0.0.1:{port}",
                         doc="mavlink backend: connection string of UAV i, a format string with {i} (UAV index), {port} (= base_port + port_step*i), {sysid}; e.g. tcp:127.0.0.1:{port} (ArduCopter SITL -I i), udpin:0.0.0.0:{port} with base_port 14540, port_step 1 (PX4 SITL -i i)")
    base_port: int = _f(5760, lo=0, hi=65535, doc="{port} of UAV 0 in vehicle.connection")
    port_step: int = _f(10, lo=0, hi=1000, doc="{port} increment per UAV (ArduCopter SITL -I: 10, PX4 SITL -i: 1)")
    sysid_base: int = _f(1, lo=0, hi=255, doc="MAVLink system id of UAV i = sysid_base + i (0: accept the first autopilot heartbeat)")
    homes: str = _f("start", choices=("start", "line", "list"),
                    doc="swarm-frame home (local origin) of each vehicle: start: under the UAV's start point (x0, y0, init_z - takeoff_alt); line: (i*home_spacing, 0, -takeoff_alt) (SITL homes ~home_spacing m apart eastwards); list: vehicle.home_list")
    home_spacing: float = _f(10.0, lo=0.0, hi=1e5, doc="homes = line: east spacing of the homes m")
    home_list: str = _f("", doc="homes = list: [[east, north, up], ...] swarm-frame home of every UAV (N entries), a TOML list (the JSON string form is deprecated, still read; stored as canonical JSON)")
    takeoff_alt: float = _f(2.0, lo=0.5, hi=1e4,
                            doc="height of the swarm frame's z = 0 plane above the vehicles' homes (start/line homes lie at z = -takeoff_alt), so the paper's initial altitude init_z = 0 is flyable; every vehicle takes off and flies to its start point = isac_ota.reference.initial_state, the simulator's initial state")
    start_timeout_s: float = _f(60.0, lo=0.0, lo_open=True, hi=3600.0, doc="per vehicle: connect, arm, take off, reach the start point (ArduCopter SITL: 120, its EKF needs ~40 s)")
    start_tolerance: float = _f(0.05, lo=0.0, lo_open=True, hi=100.0, doc="at the start point: within this many m and m/s for 1 s (vehicle time); SITL: 0.25")
    setpoint_mode: str = _f("accel", choices=("accel", "velaccel"), doc="accel: type_mask 3135 (acceleration only); velaccel: 3079 (integrated velocity + acceleration, against drag / GUID_OPTIONS=48)")
    heartbeat_timeout_s: float = _f(3.0, lo=0.0, lo_open=True, hi=600.0, doc="a vehicle without HEARTBEAT (or any other message) for this long is gone (its UAV's liveliness token alive/uav/<n> is dropped)")
    command_timeout_s: float = _f(0.0, lo=0.0, hi=60.0, doc="COMMAND_ACK wait per attempt; 0: auto (1 s)")
    recover_timeout_s: float = _f(90.0, lo=0.0, lo_open=True, hi=3600.0, doc="a gone vehicle: one reconnect / wait for position / re-arm / rejoin attempt (retried until the run ends); above ArduCopter's ~41 s EKF wait after a restart")
    profile: str = _f("arducopter",
                      doc="builtin: how the built-in vehicles respond and boot: arducopter (ArduCopter 4.7 SITL as measured: jerk-limited ramp 3.9 m/s^3, 45 deg tilt, 10.2 m/s), px4 (PX4 SIH OFFBOARD: 0.89 a_sp(t - 0.24 s) - 0.75 v, climb bias, RTL on offboard loss), ideal (first-order lag 0.3 s, no drag, wide limits: the model before profiles), or the path of a TOML profile (isac-ota vehicle-id writes one); docs/model.md 'Built-in vehicle profiles'")
    boot: str = _f("simple", choices=("simple", "autopilot"),
                   doc="builtin: simple: arming refused for ekf_delay_s, then GUIDED/OFFBOARD, arm, take off (position streamed from boot, SYS_STATUS sent); autopilot: the profile's autopilot boot as measured (ArduCopter: GUIDED accepted early then reset to STABILIZE at 'ArduPilot Ready', arming allowed in STABILIZE without position, LOCAL_POSITION_NED and GUIDED only once the EKF uses GPS at ekf_delay_s, auto-disarm after DISARM_DELAY 10 s on the ground, no SYS_STATUS unless requested); the profile's other boot times scale with ekf_delay_s")
    ekf_delay_s: float = _f(0.5, lo=0.0, hi=600.0, doc="builtin: the EKF is ready (arming accepted; boot = autopilot: position available) this long after boot (real ArduCopter SITL: 41 s)")
    # the agent's side (uav_agent/vehicles/mavlink.py, docs/sitl.md)
    limits: str = _f("auto", choices=("auto", "none"),
                     doc="achievable acceleration / speed the agent clips commands to (and counts, per UAV): auto: builtin: the profile's; mavlink: read from the autopilot (ArduPilot ANGLE_MAX, WPNAV_ACCEL, WPNAV_SPEED*; PX4 MPC_TILTMAX_AIR, MPC_XY_VEL_MAX, MPC_Z_VEL_MAX_*); none: commands sent as computed")
    velaccel_window: float = _f(1.0, lo=0.0, lo_open=True, hi=100.0, doc="setpoint_mode velaccel: the velocity reference stays within this many m/s of the measured velocity (anti-windup under saturation)")
    stale_s: float = _f(0.5, lo=0.0, lo_open=True, hi=60.0, doc="real time: an acceleration / velocity setpoint the agent has not renewed for this long is replaced by a zero-velocity hold (a stalled agent never keeps accelerating a vehicle; the keep-alive re-sends a fresh one)")
    on_exit: str = _f("hold", choices=("hold", "land"), doc="end of run, Ctrl-C, abort: every airborne vehicle is handed back in hold (ArduPilot BRAKE, else GUIDED position hold; PX4 HOLD) or land (ArduPilot LAND, PX4 AUTO.LAND)")
    external_lockstep: str = _f("refuse", choices=("refuse", "pace"), doc="backend mavlink with clock lockstep (the autopilot runs on its own wall clock): refuse (use --clock realtime), or pace every period to at least dt of wall time")
    signing: str = _f("off", choices=("off", "on"), doc="MAVLink 2 message signing between agent and vehicle: on: the agent signs everything it sends with vehicle.signing_key; the built-in vehicle then ignores and counts unsigned or wrongly signed messages (SET_POSITION_TARGET_* counted apart); ArduPilot after SETUP_SIGNING with the same key (docs/security.md); off: the bytes on the wire are unchanged")
    signing_key: str = _f("", doc="vehicle.signing = on: the 32-byte secret key, as 64 hex digits or the path of a file holding them (or the 32 raw bytes); a hex key is stored in the run's log only as its fingerprint sha256:<16 hex>")


@dataclass(frozen=True)
class Scenario:
    """A whole run: swarm, reference, channels, BS, uplink, radar, downlink, controller, seed."""
    swarm: SwarmConfig = field(default_factory=SwarmConfig)
    reference: ReferenceConfig = field(default_factory=ReferenceConfig)
    channel: ChannelConfig = field(default_factory=ChannelConfig)
    bs: BSConfig = field(default_factory=BSConfig)
    uplink: UplinkConfig = field(default_factory=UplinkConfig)
    radar: RadarConfig = field(default_factory=RadarConfig)
    downlink: DownlinkConfig = field(default_factory=DownlinkConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    emulation: EmulationConfig = field(default_factory=EmulationConfig)
    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    seed: int = _f(1, lo=0, hi=2**63 - 1, doc="master seed; every random draw derives from it")

    # -- construction ---------------------------------------------------------------------
    @classmethod
    def from_dict(cls, data: dict) -> "Scenario":
        data = dict(data or {})
        kwargs: dict[str, Any] = {}
        hints = get_type_hints(cls)
        for f in dataclasses.fields(cls):
            if f.name not in data:
                continue
            value = data.pop(f.name)
            sub = hints[f.name]
            if dataclasses.is_dataclass(sub):
                if not isinstance(value, dict):
                    raise ConfigError(f"[{f.name}] must be a table, got {value!r}")
                kwargs[f.name] = _build(sub, value, f.name)
            else:
                kwargs[f.name] = _coerce(f, value, f.name)
        if data:
            known = ", ".join(f.name for f in dataclasses.fields(cls))
            raise ConfigError(f"unknown scenario section(s) {', '.join(sorted(data))}; known: {known}")
        scenario = cls(**kwargs)
        scenario.validate()
        return scenario

    @classmethod
    def from_toml(cls, path) -> "Scenario":
        try:
            with open(path, "rb") as fh:
                data = tomllib.load(fh)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{path}: not valid TOML: {exc}") from None
        except UnicodeDecodeError as exc:   # TOML is UTF-8 (a Latin-1 file, a binary)
            raise ConfigError(f"{path}: not valid TOML: not UTF-8 text (byte {exc.start}: "
                              f"{exc.object[exc.start:exc.start + 1]!r})") from None
        except OSError as exc:
            raise ConfigError(f"cannot read scenario {path}: {exc.strerror}") from None
        return cls.from_dict(data)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def with_overrides(self, overrides: dict[str, Any]) -> "Scenario":
        """Return a copy with dotted-key overrides applied ({'bs.antennas_rx': 30})."""
        data = self.to_dict()
        for key, value in overrides.items():
            if value is None:
                continue
            parts = key.split(".")
            node = data
            for p in parts[:-1]:
                if p not in node or not isinstance(node[p], dict):
                    node[p] = {}
                node = node[p]
            node[parts[-1]] = value
        return Scenario.from_dict(data)

    # -- cross-field checks -----------------------------------------------------------------
    def validate(self) -> None:
        if self.channel.downlink_nlos == "reciprocal" and self.bs.antennas_rx != self.bs.antennas_tx:
            raise ConfigError("channel.downlink_nlos = 'reciprocal' needs bs.antennas_tx == bs.antennas_rx "
                              f"(got {self.bs.antennas_tx} and {self.bs.antennas_rx})")
        lo, hi = self.swarm.init_xy_range
        if not lo <= hi:
            raise ConfigError(f"swarm.init_xy_range must be (lo, hi) with lo <= hi, got {self.swarm.init_xy_range}")
        if self.uplink.sensing_dim and self.uplink.sensing_dim > self.bs.antennas_rx:
            raise ConfigError(f"uplink.sensing_dim must be in [0, bs.antennas_rx={self.bs.antennas_rx}], "
                              f"got {self.uplink.sensing_dim}")
        if tuple(self.channel.bs_position[:2]) == tuple(self.radar.object_position[:2]):
            raise ConfigError("radar.object_position must not lie on the BS's vertical (its angle is undefined)")
        if (self.vehicle.backend == "mavlink" and self.emulation.clock == "lockstep"
                and self.vehicle.external_lockstep == "refuse"):
            raise ConfigError("vehicle.backend = 'mavlink' with emulation.clock = 'lockstep': an external autopilot "
                              "flies on its own wall clock while lockstep periods run as fast as the machine "
                              "allows (10-19 ms instead of dt); use --clock realtime, or --set "
                              "vehicle.external_lockstep=pace to pace each period to dt of wall time")
        from isac_ota.vehicle_profile import ProfileError, load

        try:
            load(self.vehicle.profile)
        except ProfileError as exc:
            raise ConfigError(f"vehicle.profile: {exc}") from None
        N = self.swarm.uavs
        for link in json.loads(self.emulation.link_overrides or "{}"):
            if "/" in link and int(link.split("/")[1]) >= N:
                raise ConfigError(f"emulation.link_overrides: link {link!r} names UAV "
                                  f"{link.split('/')[1]}, but swarm.uavs = {N} (UAVs 0..{N - 1})")
        if self.vehicle.signing == "on":
            if not self.vehicle.signing_key:
                raise ConfigError("vehicle.signing = 'on' needs vehicle.signing_key (64 hex digits, or a key file)")
            if self.vehicle.backend == "integrator":
                raise ConfigError("vehicle.signing = 'on' needs vehicle.backend builtin or mavlink (the integrator "
                                  "backend has no MAVLink link to sign)")
        if self.vehicle.homes == "list":
            n_homes = len(json.loads(self.vehicle.home_list or "[]"))
            if n_homes != N:
                raise ConfigError(f"vehicle.home_list holds {n_homes} homes; vehicle.homes = 'list' needs "
                                  f"one [east, north, up] per UAV (swarm.uavs = {N})")

    # -- derived quantities -------------------------------------------------------------------
    @property
    def sigma2(self) -> float:
        """Noise variance sigma^2 in W (linear)."""
        return 10.0 ** (self.bs.sigma2_dbw / 10.0)

    @property
    def gamma_snr(self) -> float:
        return 10.0 ** (self.downlink.gamma_snr_db / 10.0)


RUNTIME_EMULATION_KEYS = ("ul_loss", "dl_loss", "ul_uav_loss", "latency_ms", "jitter_ms", "loss_model",
                          "ge_p_good_bad", "ge_p_bad_good", "ge_loss_bad", "ge_loss_good")


def check_emulation_change(scenario: "Scenario", changes) -> dict:
    """A CONTROL CONFIG's run-time change of the channel emulator's impairments (``{"ul_loss": 0.2, "links":
    {"dl/3": {"loss": 1}}}``), checked with the scenario's own rules; returns it coerced, or raises
    ConfigError (the channel emulator then rejects the whole frame and counts it)."""
    if not isinstance(changes, dict) or not changes:
        raise ConfigError(f"CONFIG: expected a non-empty table of emulation changes, got {changes!r}")
    unknown = sorted(set(changes) - set(RUNTIME_EMULATION_KEYS) - {"links"})
    if unknown:
        raise ConfigError(f"CONFIG: cannot change {', '.join(unknown)} at run time; "
                          f"allowed: {', '.join(RUNTIME_EMULATION_KEYS)}, links")
    flat = {f"emulation.{k}": v for k, v in changes.items() if k != "links"}
    if "links" in changes:
        flat["emulation.link_overrides"] = changes["links"]
    sc = scenario.with_overrides(flat)
    out = {k: getattr(sc.emulation, k) for k in changes if k != "links"}
    if "links" in changes:
        out["links"] = json.loads(sc.emulation.link_overrides or "{}")
    return out


def _build(cls, data: dict, prefix: str):
    names = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise ConfigError(f"[{prefix}] has unknown key(s) {', '.join(unknown)}; "
                          f"known: {', '.join(sorted(names))}")
    kwargs = {k: _coerce(names[k], v, f"{prefix}.{k}") for k, v in data.items()}
    return cls(**kwargs)


def _field_default(f: dataclasses.Field) -> Any:
    """A field's default value (called through its factory when it has one)."""
    if f.default is not dataclasses.MISSING:
        return f.default
    factory: Any = f.default_factory
    return factory()


def _coerce(f: dataclasses.Field, value, name: str):
    """Convert ``value`` to the field's type and check its rule; raise ConfigError naming ``name``."""
    meta = f.metadata
    default = _field_default(f)
    rule = _describe(meta)
    special = _SPECIAL.get(name)
    if special is not None:
        return special(value, name)
    try:
        if isinstance(default, bool):
            if isinstance(value, str):
                if value.lower() not in ("true", "false", "1", "0", "yes", "no"):
                    raise ValueError
                value = value.lower() in ("true", "1", "yes")
            elif not isinstance(value, bool):
                raise ValueError
        elif isinstance(default, int):
            if isinstance(value, bool):
                raise ValueError
            if isinstance(value, float):
                if not value.is_integer():
                    raise ValueError
            value = int(value)
        elif isinstance(default, float):
            if isinstance(value, bool):
                raise ValueError
            value = float(value)
        elif isinstance(default, str):
            value = str(value)
        elif isinstance(default, tuple):
            if isinstance(value, str):
                value = [v for v in value.replace("(", "").replace(")", "").split(",") if v.strip()]
            value = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise ConfigError(f"{name} = {value!r} has the wrong type: expected "
                          f"{type(default).__name__}{' ' + rule if rule else ''}") from None
    if isinstance(default, tuple) and len(value) != len(default):
        raise ConfigError(f"{name} must have {len(default)} values, got {len(value)}")
    items = value if isinstance(value, tuple) else (value,)
    for v in items:
        if isinstance(v, float) and not math.isfinite(v):
            raise ConfigError(f"{name} = {value!r} must be finite{' and ' + rule if rule else ''}")
        if meta.get("choices") is not None and v not in meta["choices"]:
            raise ConfigError(f"{name} = {value!r} is not allowed; choose one of {', '.join(meta['choices'])}")
        lo, hi = meta.get("lo"), meta.get("hi")
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            if lo is not None and (v < lo or (meta.get("lo_open") and v == lo)):
                raise ConfigError(f"{name} = {value!r} is out of range: must be {rule}")
            if hi is not None and v > hi:
                raise ConfigError(f"{name} = {value!r} is out of range: must be {rule}")
    return value


def _json_form(value, name: str):
    """A native TOML table / list, or (deprecated) the same as a JSON string."""
    if isinstance(value, str):
        if not value.strip():
            return None
        try:
            return json.loads(value)
        except ValueError as exc:
            raise ConfigError(f"{name} = {value!r} is not valid JSON ({exc}); write it as a native TOML "
                              "table / list instead") from None
    return value


def _link_overrides(value, name: str) -> str:
    """emulation.link_overrides -> canonical JSON of {link: {key: value}}, every key and range checked
    here (the channel emulator reads it as is)."""
    v = _json_form(value, name)
    if v is None or v == {}:
        return ""
    if not isinstance(v, dict):
        raise ConfigError(f"{name} must be a table of links, got {type(v).__name__}")
    out = {}
    for link, params in v.items():
        if not isinstance(link, str) or not _LINK_RE.match(link):
            raise ConfigError(f"{name}: unknown link {link!r}; links are ul, echo, ul/<n>, dl/<n>")
        if not isinstance(params, dict):
            raise ConfigError(f"{name}.{link} must be a table of {', '.join(LINK_KEYS)}, got {params!r}")
        p = {}
        for k, x in params.items():
            rule = LINK_KEYS.get(k)
            if rule is None:
                raise ConfigError(f"{name}.{link} has unknown key {k!r}; known: {', '.join(LINK_KEYS)}")
            if isinstance(rule[0], str):
                if x not in rule:
                    raise ConfigError(f"{name}.{link}.{k} = {x!r} is not allowed; choose one of {', '.join(rule)}")
            else:
                if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
                    raise ConfigError(f"{name}.{link}.{k} = {x!r} must be a finite number in [{rule[0]:g}, {rule[1]:g}]")
                if not rule[0] <= x <= rule[1]:
                    raise ConfigError(f"{name}.{link}.{k} = {x!r} is out of range: must be in [{rule[0]:g}, {rule[1]:g}]")
                x = float(x)
            p["latency_ms" if k == "latency" else k] = x
        out[link] = p
    return json.dumps(out, sort_keys=True)


def _home_list(value, name: str) -> str:
    """vehicle.home_list -> canonical JSON of [[east, north, up], ...] (the count is checked against N
    in Scenario.validate)."""
    v = _json_form(value, name)
    if v is None or v == []:
        return ""
    if not isinstance(v, (list, tuple)):
        raise ConfigError(f"{name} must be a list of [east, north, up], got {type(v).__name__}")
    out = []
    for i, h in enumerate(v):
        if (not isinstance(h, (list, tuple)) or len(h) != 3
                or any(isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x) for x in h)):
            raise ConfigError(f"{name}[{i}] = {h!r} must be 3 finite numbers [east, north, up]")
        out.append([float(x) for x in h])
    return json.dumps(out)


def _prefix(value, name: str) -> str:
    v = str(value)
    if not v or any(not _KEY_CHUNK.match(c) for c in v.split("/")):
        raise ConfigError(f"{name} = {v!r} must be '/'-separated chunks of 1..64 of A-Z a-z 0-9 _ . - "
                          "(no Zenoh wildcards '*' / '**', no '$', '?', '#', no empty chunk)")
    return v


_HEX_KEY = re.compile(r"[0-9a-fA-F]{64}")
_KEY_FINGERPRINT = re.compile(r"sha256:[0-9a-f]{16}")


def _key_bytes(data: bytes, where: str) -> bytes:
    """A 32-byte MAVLink signing key from 32 raw bytes or 64 hex digits (surrounding white space ignored)."""
    text = data.strip()
    if _HEX_KEY.fullmatch(text.decode("ascii", "replace")):
        return bytes.fromhex(text.decode("ascii"))
    if len(data) == 32:
        return bytes(data)
    raise ConfigError(f"{where} must be a 32-byte key: 64 hex digits or 32 raw bytes (got {len(data)} bytes)")


def _signing_key(value, name: str) -> str:
    """'' (none), 64 hex digits, a fingerprint (a log's redacted key: not usable), or a readable key file."""
    v = str(value).strip()
    if not v or _HEX_KEY.fullmatch(v) or _KEY_FINGERPRINT.fullmatch(v):
        return v
    if all(c in "0123456789abcdefABCDEF" for c in v) and len(v) < 200:
        raise ConfigError(f"{name}: a hex key must have 64 hex digits (32 bytes), got {len(v)}")
    try:
        with open(v, "rb") as fh:
            data = fh.read(4096)
    except OSError as exc:
        raise ConfigError(f"{name}: cannot read the key file {v!r}: {exc.strerror}") from None
    _key_bytes(data, f"{name} (file {v!r})")
    return v


def mavlink_signing_key(vehicle) -> bytes | None:
    """The MAVLink 2 signing key of ``scenario.vehicle`` (None: signing off)."""
    if vehicle.signing != "on":
        return None
    v = vehicle.signing_key
    if _HEX_KEY.fullmatch(v):
        return bytes.fromhex(v)
    if _KEY_FINGERPRINT.fullmatch(v):
        raise ConfigError(f"vehicle.signing_key = {v!r} is a fingerprint (a run log's record of the key), not a "
                          "key: give the key (64 hex digits or a key file)")
    try:
        with open(v, "rb") as fh:
            return _key_bytes(fh.read(4096), f"vehicle.signing_key (file {v!r})")
    except OSError as exc:
        raise ConfigError(f"vehicle.signing_key: cannot read the key file {v!r}: {exc.strerror}") from None


def redact_secrets(scenario: dict) -> dict:
    """A scenario dict fit for a log: a hex signing key replaced by its fingerprint (a key file's path stays)."""
    import copy
    import hashlib

    out = copy.deepcopy(scenario)
    veh = out.get("vehicle")
    if isinstance(veh, dict) and isinstance(veh.get("signing_key"), str) and _HEX_KEY.fullmatch(veh["signing_key"]):
        veh["signing_key"] = "sha256:" + hashlib.sha256(bytes.fromhex(veh["signing_key"])).hexdigest()[:16]
    return out


_SPECIAL = {"emulation.link_overrides": _link_overrides, "vehicle.home_list": _home_list,
            "emulation.prefix": _prefix, "vehicle.signing_key": _signing_key}


def _describe(meta) -> str:
    if meta.get("choices"):
        return "one of " + ", ".join(meta["choices"])
    lo, hi = meta.get("lo"), meta.get("hi")
    left = "(" if meta.get("lo_open") else "["
    if lo is not None and hi is not None:
        return f"in {left}{lo:g}, {hi:g}]"
    if lo is not None:
        return (">" if meta.get("lo_open") else ">=") + f" {lo:g}"
    if hi is not None:
        return f"<= {hi:g}"
    return ""


def describe_fields() -> list[tuple[str, Any, str, str]]:
    """(dotted name, default, rule, doc) for every field; used by docs and ``isac-ota config``."""
    rows = []
    for top in dataclasses.fields(Scenario):
        sub = get_type_hints(Scenario)[top.name]
        if dataclasses.is_dataclass(sub):
            for f in dataclasses.fields(sub):
                d = _field_default(f)
                rows.append((f"{top.name}.{f.name}", d, _describe(f.metadata), f.metadata.get("doc", "")))
        else:
            rows.append((top.name, top.default, _describe(top.metadata), top.metadata.get("doc", "")))
    return rows
