"""Vehicle profiles: how a built-in vehicle responds, as measured on a real autopilot.

A profile is the set of parameters of the built-in vehicle's model (isac_ota/vehicle_sim/model.py) and
of its autopilot's boot behaviour (isac_ota/vehicle_sim/server.py).  Three are built in
(docs/model.md "Built-in vehicle profiles" gives each parameter's source and the figure it reproduces):

* ``arducopter``: ArduCopter 4.7 SITL in GUIDED with acceleration setpoints (issue 12): a jerk-limited
  acceleration ramp (3.9 m/s^3), no drag, 45 deg tilt limit, 10.2 m/s speed limit, GUID_TIMEOUT 3 s
  then a brake, ArduPilot's boot (mode reset at "ArduPilot Ready", position only once the EKF uses GPS).
* ``px4``: PX4 SIH in OFFBOARD: a = 0.89 a_sp(t - 0.24 s) - drag v, a climb bias, tilt limit,
  offboard loss after 1 s -> RTL.
* ``ideal``: the model as it was before profiles (first-order lag 0.3 s, no drag, wide limits).

Or a TOML file with the same keys (``save`` writes one; ``isac-ota vehicle-id`` fits one from a real
vehicle's step responses, :func:`fit_axis`).  Pure numpy, no MAVLink, no I/O except load/save.
"""
from __future__ import annotations

import dataclasses
import math
import os
import tomllib
from dataclasses import dataclass, field

import numpy as np

G = 9.80665
INF = math.inf


class ProfileError(ValueError):
    """A profile name that is not built in, an unreadable file, or a parameter out of range."""


# name -> (lo, hi, doc); lo/hi inclusive; inf allowed where hi is inf
_RULES: dict[str, tuple[float, float, str]] = {
    "gain": (0.05, 5.0, "achieved / commanded acceleration (steady state, before drag)"),
    "gain_z": (0.05, 5.0, "the same, vertical"),
    "delay": (0.0, 2.0, "pure dead time between a setpoint and the response, s"),
    "tau": (0.0, 5.0, "first-order lag of the achieved acceleration, s"),
    "jerk_max_xy": (0.1, INF, "horizontal jerk limit of the acceleration ramp, m/s^3 (inf: none)"),
    "jerk_max_z": (0.1, INF, "vertical jerk limit, m/s^3 (inf: none)"),
    "accel_max_xy": (0.1, INF, "horizontal acceleration limit (norm), m/s^2 (tilt limit: g tan(tilt))"),
    "accel_max_z": (0.1, INF, "vertical acceleration limit, m/s^2"),
    "drag": (0.0, 100.0, "horizontal linear drag under acceleration setpoints, 1/s (0: double integrator)"),
    "drag_z": (0.0, 100.0, "vertical linear drag under acceleration setpoints, 1/s"),
    "climb_bias": (-20.0, 20.0, "upward acceleration under a zero vertical command, m/s^2 (thrust estimate error)"),
    "speed_max_xy": (0.1, INF, "horizontal speed limit, m/s"),
    "climb_max": (0.1, INF, "climb rate limit, m/s"),
    "descent_max": (0.1, INF, "descent rate limit, m/s"),
    "kp_pos": (0.0, 100.0, "the autopilot's position -> velocity gain, 1/s (position targets)"),
    "kv": (0.0, 100.0, "the autopilot's velocity -> acceleration gain, 1/s (velocity targets)"),
    "setpoint_timeout": (0.05, 3600.0, "setpoints older than this trigger timeout_action, s"),
    "brake_accel": (0.05, INF, "deceleration limit of the timeout brake, m/s^2"),
    "rtl_alt": (0.0, 1000.0, "RTL climbs to this height above home first, m"),
    "land_speed": (0.05, 10.0, "descent rate when landing, m/s"),
    "boot_ready_s": (0.0, 600.0, "boot: 'ArduPilot Ready' (mode reset to STABILIZE) at this time after connect, s"),
    "boot_arm_s": (0.0, 600.0, "boot: pre-arm checks pass at this time after connect, s"),
    "boot_position_s": (0.0, 600.0, "boot: the EKF uses GPS (LOCAL_POSITION_NED starts) at this time, s"),
    "disarm_delay_s": (0.0, 600.0, "armed on the ground this long without taking off -> disarm, s (0: never)"),
}
_CHOICES = {"autopilot": ("ardupilot", "px4"), "timeout_action": ("brake", "rtl")}


@dataclass(frozen=True)
class VehicleProfile:
    """Parameters of one vehicle type (defaults: the ``ideal`` profile).  Frames: the vehicle's own
    (horizontal = any direction, vertical = up for climb_bias / climb_max)."""
    name: str = "ideal"
    autopilot: str = "ardupilot"        # protocol and boot flavour of the built-in server
    description: str = ""
    gain: float = 1.0
    gain_z: float = 1.0
    delay: float = 0.0
    tau: float = 0.3
    jerk_max_xy: float = INF
    jerk_max_z: float = INF
    accel_max_xy: float = 100.0
    accel_max_z: float = 100.0
    drag: float = 0.0
    drag_z: float = 0.0
    climb_bias: float = 0.0
    speed_max_xy: float = 50.0
    climb_max: float = 10.0
    descent_max: float = 10.0
    kp_pos: float = 1.0
    kv: float = 3.0
    setpoint_timeout: float = 3.0
    timeout_action: str = "brake"
    brake_accel: float = INF
    rtl_alt: float = 30.0
    land_speed: float = 0.7
    boot_ready_s: float = 0.0
    boot_arm_s: float = 0.0
    boot_position_s: float = 0.0
    disarm_delay_s: float = 0.0
    sys_status: bool = True             # sends SYS_STATUS unrequested (ArduPilot SERIAL0: no)
    notes: dict = field(default_factory=dict, compare=False)   # provenance (vehicle-id writes it)

    def validate(self) -> "VehicleProfile":
        for k, (lo, hi, _) in _RULES.items():
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or math.isnan(v):
                raise ProfileError(f"profile {self.name!r}: {k} = {v!r} must be a number in [{lo:g}, {hi:g}]")
            if not (lo <= v <= hi) or (math.isinf(v) and not math.isinf(hi)):
                raise ProfileError(f"profile {self.name!r}: {k} = {v!r} is out of range [{lo:g}, {hi:g}] ({_RULES[k][2]})")
        for k, ch in _CHOICES.items():
            if getattr(self, k) not in ch:
                raise ProfileError(f"profile {self.name!r}: {k} = {getattr(self, k)!r}; choose one of {', '.join(ch)}")
        if not isinstance(self.sys_status, bool):
            raise ProfileError(f"profile {self.name!r}: sys_status must be true or false")
        if not self.boot_ready_s <= self.boot_position_s or not self.boot_arm_s <= max(self.boot_position_s, self.boot_arm_s):
            raise ProfileError(f"profile {self.name!r}: boot_ready_s must not be after boot_position_s")
        return self

    # ---- derived ------------------------------------------------------------------------------
    @property
    def tilt_max_deg(self) -> float:
        """The tilt that accel_max_xy corresponds to (a = g tan(tilt))."""
        return math.degrees(math.atan(self.accel_max_xy / G))

    def replace(self, **kw) -> "VehicleProfile":
        return dataclasses.replace(self, **kw).validate()

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["notes"] = dict(self.notes)
        return d


# ---------------------------------------------------------------------------------------------
# built-in profiles (sources and the figures they reproduce: docs/model.md "Built-in vehicle profiles")
BUILTIN: dict[str, VehicleProfile] = {
    "ideal": VehicleProfile(
        name="ideal", autopilot="ardupilot",
        description="the built-in vehicle before profiles: first-order lag 0.3 s, no drag, wide limits",
        boot_position_s=0.0),
    "arducopter": VehicleProfile(
        name="arducopter", autopilot="ardupilot",
        description="ArduCopter 4.7.0-dev SITL, GUIDED, acceleration setpoints (issue 12 measurements)",
        gain=1.0, gain_z=1.0, delay=0.0, tau=0.0,
        jerk_max_xy=3.9,                 # 1.5 s at +3/+6/+10/+20 gave 3.3/4.4/4.3/4.3 m/s
        jerk_max_z=5.0,                  # PSC_JERK_Z default (not measured)
        accel_max_xy=G * math.tan(math.radians(45.0)),   # ANGLE_MAX 45 deg
        accel_max_z=5.0,
        drag=0.0, drag_z=0.0, climb_bias=0.0,            # zero acceleration holds the velocity
        speed_max_xy=10.2,               # measured
        climb_max=2.5, descent_max=1.5,  # WPNAV_SPEED_UP / _DN defaults (not measured)
        kp_pos=1.0, kv=2.0,              # PSC_POSXY_P, PSC_VELXY_P defaults
        setpoint_timeout=3.0, timeout_action="brake",    # GUID_TIMEOUT 3 s, then stop
        brake_accel=1.8,                 # ~3 s from the ~2.9 m/s that 3 s of +1 m/s^2 gives
        boot_ready_s=2.35, boot_arm_s=22.0, boot_position_s=41.0, disarm_delay_s=10.0,
        sys_status=False),
    "px4": VehicleProfile(
        name="px4", autopilot="px4",
        description="PX4 main (2026-03) SIH quadrotor 10040, OFFBOARD, acceleration setpoints (issue 12)",
        gain=0.89, gain_z=0.89, delay=0.24, tau=0.0,
        jerk_max_xy=INF, jerk_max_z=INF,
        accel_max_xy=G * math.tan(math.radians(45.0)),   # MPC_TILTMAX_AIR 45 deg
        accel_max_z=5.0,
        drag=0.75, drag_z=0.75,          # fitted 0.83; 0.75 meets both step figures (docs/model.md)
        climb_bias=0.45,                 # zero vertical command climbs 0.3-0.9 m/s (0.6 steady)
        speed_max_xy=12.0,               # MPC_XY_VEL_MAX default (not reached under drag)
        climb_max=3.0, descent_max=1.5,  # MPC_Z_VEL_MAX_UP / _DN defaults
        kp_pos=0.95, kv=1.8,             # MPC_XY_P, MPC_XY_VEL_P_ACC defaults
        setpoint_timeout=1.0, timeout_action="rtl",      # COM_OF_LOSS_T 1 s, COM_OBL_RC_ACT RTL
        rtl_alt=30.0, land_speed=0.7,    # RTL_RETURN_ALT 30 m, MPC_LAND_SPEED 0.7
        boot_ready_s=0.0, boot_arm_s=0.0, boot_position_s=5.0, disarm_delay_s=10.0,  # COM_DISARM_PRFLT
        sys_status=True),
}
for _p in BUILTIN.values():
    _p.validate()


def names() -> tuple[str, ...]:
    return tuple(BUILTIN)


def load(spec: str) -> VehicleProfile:
    """A built-in profile by name, or a TOML profile file by path.  Raises ProfileError."""
    if not isinstance(spec, str) or not spec.strip():
        raise ProfileError(f"vehicle profile must be one of {', '.join(BUILTIN)} or a TOML file, got {spec!r}")
    spec = spec.strip()
    if spec in BUILTIN:
        return BUILTIN[spec]
    if not (spec.endswith(".toml") or os.sep in spec or os.path.exists(spec)):
        raise ProfileError(f"unknown vehicle profile {spec!r}: choose one of {', '.join(BUILTIN)} "
                           "or give the path of a TOML profile file (isac-ota vehicle-id writes one)")
    try:
        with open(spec, "rb") as fh:
            data = tomllib.load(fh)
    except OSError as exc:
        raise ProfileError(f"cannot read vehicle profile {spec}: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ProfileError(f"vehicle profile {spec}: not valid TOML: {exc}") from None
    return from_dict(data, source=spec)


def from_dict(data: dict, source: str = "<dict>") -> VehicleProfile:
    """A profile from a dict (a TOML file's tables [profile], [response], [limits], [autopilot],
    [boot], [notes] or a flat dict of the fields).  Fields not given come from ``base`` (a built-in
    profile name, e.g. base = "px4") or else from the ideal profile."""
    if not isinstance(data, dict):
        raise ProfileError(f"{source}: a profile must be a table")
    flat: dict = {}
    for k, v in data.items():
        if isinstance(v, dict) and k != "notes":
            flat.update(v)
        else:
            flat[k] = v
    base_name = flat.pop("base", None)
    if base_name is not None and base_name not in BUILTIN:
        raise ProfileError(f"{source}: base = {base_name!r}; choose one of {', '.join(BUILTIN)}")
    names_ = {f.name: f for f in dataclasses.fields(VehicleProfile)}
    unknown = sorted(set(flat) - set(names_))
    if unknown:
        raise ProfileError(f"{source}: unknown profile key(s) {', '.join(unknown)}; known: "
                           f"{', '.join(sorted(names_))}")
    base = BUILTIN[base_name] if base_name else VehicleProfile()
    kw = {}
    for k, v in flat.items():
        f = names_[k]
        default = getattr(base, k)
        if k == "notes":
            if not isinstance(v, dict):
                raise ProfileError(f"{source}: notes must be a table")
        elif isinstance(default, bool):
            if not isinstance(v, bool):
                raise ProfileError(f"{source}: {k} = {v!r} must be true or false")
        elif isinstance(default, float):
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                if isinstance(v, str) and v.strip().lower() in ("inf", "+inf", "infinity"):
                    v = INF
                else:
                    raise ProfileError(f"{source}: {k} = {v!r} must be a number")
            v = float(v)
        elif not isinstance(v, str):
            raise ProfileError(f"{source}: {k} = {v!r} must be a string")
        kw[f.name] = v
    kw.setdefault("name", os.path.splitext(os.path.basename(source))[0] if source != "<dict>" else "custom")
    return dataclasses.replace(base, **kw).validate()


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(float(v))
    if isinstance(v, int):
        return str(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    s = str(v).replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n")
    return f'"{s}"'


_SECTIONS = {
    "profile": ("name", "autopilot", "description"),
    "response": ("gain", "gain_z", "delay", "tau", "jerk_max_xy", "jerk_max_z", "drag", "drag_z", "climb_bias"),
    "limits": ("accel_max_xy", "accel_max_z", "speed_max_xy", "climb_max", "descent_max"),
    "autopilot": ("kp_pos", "kv", "setpoint_timeout", "timeout_action", "brake_accel", "rtl_alt", "land_speed"),
    "boot": ("boot_ready_s", "boot_arm_s", "boot_position_s", "disarm_delay_s", "sys_status"),
}


def dumps(p: VehicleProfile) -> str:
    """The profile as TOML (each parameter with its meaning as a comment)."""
    lines = [f"# vehicle profile {p.name!r}: isac-ota run --set vehicle.profile=<this file>",
             "# parameters: docs/model.md \"Built-in vehicle profiles\""]
    for sec, keys in _SECTIONS.items():
        lines += ["", f"[{sec}]"]
        for k in keys:
            doc = _RULES.get(k, (0, 0, ""))[2]
            lines.append(f"{k} = {_toml_value(getattr(p, k))}" + (f"    # {doc}" if doc else ""))
    if p.notes:
        lines += ["", "[notes]"]
        for k, v in p.notes.items():
            if isinstance(v, dict):
                continue
            lines.append(f"{k} = {_toml_value(v)}")
    return "\n".join(lines) + "\n"


def save(p: VehicleProfile, path: str) -> None:
    p.validate()
    tmp = path + ".tmp"
    with open(tmp, "w") as fh:
        fh.write(dumps(p))
    os.replace(tmp, path)


# ---------------------------------------------------------------------------------------------
# fit of an axis' response to acceleration steps (used by isac-ota vehicle-id; pure numpy)

def shape(a_sp: np.ndarray, h: float, delay, tau, jerk, accel_max) -> np.ndarray:
    """The achieved acceleration (before gain and drag) for commanded accelerations ``a_sp``
    sampled every ``h`` seconds, for many candidate (delay, tau, jerk, accel_max) at once.

    a_sp (T,) for one axis; delay, tau, jerk, accel_max broadcastable arrays (C,).  Returns (T, C):
    clip to +-accel_max, dead time, jerk-limited ramp, first-order lag (the model's order)."""
    return np.array(list(_shaped(a_sp, h, delay, tau, jerk, accel_max)))


def _shaped(a_sp, h, delay, tau, jerk, accel_max):
    a_sp = np.asarray(a_sp, float)
    delay, tau, jerk, accel_max = np.broadcast_arrays(*(np.atleast_1d(np.asarray(x, float))
                                                        for x in (delay, tau, jerk, accel_max)))
    C = delay.size
    lag_k = np.where(tau > 0, 1.0 - np.exp(-h / np.where(tau > 0, tau, 1.0)), 1.0)
    nd = np.rint(delay / h).astype(int)
    r = np.zeros(C)
    a = np.zeros(C)
    dj = jerk * h
    for i in range(len(a_sp)):
        src = i - nd
        target = np.where(src >= 0, a_sp[np.maximum(src, 0)], 0.0)
        target = np.clip(target, -accel_max, accel_max)
        r = r + np.clip(target - r, -dj, dj)
        a = a + (r - a) * lag_k
        yield a


@dataclass
class AxisFit:
    gain: float
    drag: float
    bias: float
    delay: float
    tau: float
    jerk: float
    accel_max: float
    rms: float                  # m/s, rms velocity residual of the simulated response
    accel_max_observed: bool    # a step was clipped (else accel_max is a lower bound)


def simulate_axis(t, a_sp, seg, gain, drag, bias, delay, tau, jerk, accel_max, v0=None,
                  speed_max=INF) -> np.ndarray:
    """Velocity of the model (one axis) at the samples (t, a_sp), restarted at each segment start
    (seg: segment number per sample) from v0 (the measured velocity there; default 0)."""
    t = np.asarray(t, float)
    seg = np.asarray(seg)
    v = np.empty(len(t))
    for s in np.unique(seg):
        idx = np.flatnonzero(seg == s)
        h = float(np.median(np.diff(t[idx]))) if len(idx) > 1 else 0.02
        u = shape(np.asarray(a_sp)[idx], h, delay, tau, jerk, accel_max)[:, 0]
        vs = 0.0 if v0 is None else float(v0[idx[0]])
        for j, i in enumerate(idx):
            v[i] = vs
            vs = vs + h * (gain * u[j] - drag * vs + bias)
            vs = min(max(vs, -speed_max), speed_max)
    return v


def _normal_sums(t, a_sp, v, seg, D, Tau, J, A, bias: bool, skip: int = 0):
    """Sums of the integrated regression v(t)-v(t0) = gain*U - drag*V (+ bias*(t-t0)) for every
    candidate: M (C, k, k), b (C, k), y'y.  Nothing of size T x C is stored.  The first ``skip``
    samples of a segment only feed the shaping (input history), not the regression."""
    k = 3 if bias else 2
    C = D.size
    M = np.zeros((C, k, k))
    b = np.zeros((C, k))
    yy = 0.0
    for s in np.unique(seg):
        idx = np.flatnonzero(seg == s)
        if len(idx) < 3:
            continue
        ts, vs = t[idx], v[idx]
        h = float(np.median(np.diff(ts)))
        U = np.zeros(C)
        Vi = 0.0
        j0 = min(skip, len(idx) - 3)
        for j, u in enumerate(_shaped(a_sp[idx], h, D, Tau, J, A)):
            if j < j0:
                continue
            y = vs[j] - vs[j0]
            cols = [U, np.full(C, -Vi)] + ([np.full(C, ts[j] - ts[j0])] if bias else [])
            for p in range(k):
                b[:, p] += cols[p] * y
                for q in range(p, k):
                    M[:, p, q] += cols[p] * cols[q]
            yy += y * y
            U = U + u * h
            Vi += vs[j] * h
    for p in range(k):
        for q in range(p):
            M[:, p, q] = M[:, q, p]
    return M, b, yy


def _solve(M, b, yy, n):
    k = M.shape[1]
    x = np.linalg.solve(M + np.eye(k)[None] * 1e-9, b[..., None])[..., 0]
    neg = x[:, 1] < 0                   # no negative drag: refit those with drag = 0
    if np.any(neg):
        keep = [0] + list(range(2, k))
        Ms = M[neg][:, keep][:, :, keep]
        xs = np.linalg.solve(Ms + np.eye(len(keep))[None] * 1e-9, b[neg][:, keep][..., None])[..., 0]
        x[neg] = 0.0
        x[np.ix_(np.flatnonzero(neg), keep)] = xs
    sse = yy - 2 * np.einsum("ck,ck->c", x, b) + np.einsum("ck,ckl,cl->c", x, M, x)
    return x, np.sqrt(np.maximum(sse, 0.0) / max(n, 1))


def fit_axis(t, a_sp, v, seg, *, bias=False, delays=None, taus=None, jerks=None, accel_maxs=None,
             skip_s: float = 0.0) -> AxisFit:
    """Fit v' = gain * shape(a_sp) - drag * v (+ bias) to measured velocities of one axis.

    t, a_sp, v: (T,) samples (time s, commanded and measured); seg: (T,) segment number (each
    step experiment one segment; the model restarts at each from the measured velocity, its
    internal acceleration from 0).  A grid over (delay, tau, jerk, accel_max), refined once
    around the best point; for each candidate gain, drag (and bias) by linear least squares on
    the integrated equation  v(t) - v(t0) = gain int(u) - drag int(v) + bias (t - t0);
    the smallest residual wins.  Samples at a speed limit must be removed by the caller.
    skip_s: the first seconds of each segment are input history only (the autopilot's dead time
    still holds what it was doing before the segment).  A fitted accel_max is kept only if it
    clips the shaped command by more than 10 % (else it is reported unobserved, inf)."""
    t, a_sp, v, seg = (np.asarray(x, float) for x in (t, a_sp, v, seg))
    if not (len(t) == len(a_sp) == len(v) == len(seg)) or len(t) < 10:
        raise ValueError("fit_axis needs t, a_sp, v, seg of the same length (>= 10 samples)")
    if not np.all(np.isfinite(np.concatenate([t, a_sp, v]))):
        raise ValueError("fit_axis: non-finite samples")
    amax = float(np.max(np.abs(a_sp))) or 1.0
    h0 = float(np.median(np.diff(t))) if len(t) > 1 else 0.02
    skip = int(round(skip_s / h0)) if skip_s > 0 else 0
    delays = np.arange(0.0, 0.52, 0.04) if delays is None else np.asarray(delays, float)
    taus = np.array([0.0, 0.05, 0.1, 0.2, 0.3, 0.45]) if taus is None else np.asarray(taus, float)
    jerks = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 7.0, 10.0, 15.0, 25.0, INF]) if jerks is None \
        else np.asarray(jerks, float)
    accel_maxs = np.array([INF, *np.linspace(0.2, 0.95, 9) * amax]) if accel_maxs is None \
        else np.asarray(accel_maxs, float)

    def search(ds, ts_, js, as_):
        D, Tau, J, A = (x.ravel() for x in np.meshgrid(ds, ts_, js, as_, indexing="ij"))
        M, b, yy = _normal_sums(t, a_sp, v, seg, D, Tau, J, A, bias, skip)
        x, res = _solve(M, b, yy, len(t))
        i = int(np.argmin(res))
        return D[i], Tau[i], J[i], A[i], x[i], res[i]

    d, ta, j, a, x, _ = search(delays, taus, jerks, accel_maxs)
    # refine around the coarse optimum
    ds = np.clip(d + np.arange(-0.04, 0.0401, 0.01), 0.0, None)
    ts_ = np.clip(ta + np.array([-0.05, -0.025, 0.0, 0.025, 0.05]), 0.0, None)
    js = np.array([INF]) if np.isinf(j) else j * np.array([0.8, 0.87, 0.93, 1.0, 1.07, 1.15, 1.25])
    js = np.append(js, INF) if np.isfinite(j) and j >= 20 else js
    as_ = np.array([INF, 0.9 * amax]) if np.isinf(a) else a * np.array([0.9, 0.95, 1.0, 1.05, 1.1])
    d, ta, j, a, x, res = search(np.unique(ds), np.unique(ts_), js, as_)
    if np.isfinite(a):
        # a clip that barely bites is the ramp's / lag's doing, not a limit: refit without it
        peak = float(np.max(np.abs(np.concatenate([shape(a_sp[seg == s], h0, d, ta, j, INF)[:, 0]
                                                   for s in np.unique(seg)]))))
        if a > 0.9 * peak:
            d, ta, j, a, x, res = search(np.unique(ds), np.unique(ts_), js, np.array([INF]))
    gain, drag = float(x[0]), float(x[1])
    bias_v = float(x[2]) if bias else 0.0
    vsim = simulate_axis(t, a_sp, seg, gain, drag, bias_v, d, ta, j, a, v0=v)
    rms = float(np.sqrt(np.mean((vsim - v) ** 2)))
    return AxisFit(gain=gain, drag=drag, bias=bias_v, delay=float(d), tau=float(ta), jerk=float(j),
                   accel_max=float(a), rms=rms, accel_max_observed=bool(np.isfinite(a)))
