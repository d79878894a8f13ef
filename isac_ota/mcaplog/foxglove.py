"""Foxglove-native channels derived from a run's frames (for the 3D, Plot and Log panels).

``FoxgloveDeriver`` turns protocol frames into Foxglove messages; ``FoxgloveWriter`` registers
their schemas/channels on an MCAP writer and writes them.  Used by the recorder
(``Recorder(..., foxglove=True)``; ``isac-ota run`` records them unless ``--no-foxglove``), by the
live view (``isac_ota.foxglove_live``: the same messages on a Foxglove WebSocket server) and offline by
``isac_ota.analysis.foxglove.convert(log, out)`` (``isac-ota analyze LOG --foxglove OUT.mcap``).
Poses come from POSE (per UAV) and POSE_BATCH (per agent process: the default, ``emulation.batch``)
frames alike.  Every numeric field a person plots is a JSON number (units in the field name).

Channels (all in the coordinate frame ``swarm``, declared on ``/tf`` as a child of ``world``):

=======================  ==========================  ===========================================
topic                    schema (encoding)           content
=======================  ==========================  ===========================================
``/tf``                  foxglove.FrameTransforms    ``world`` -> ``swarm`` (identity), at start
``/foxglove/swarm``      foxglove.SceneUpdate        per POSE / POSE_BATCH: entity ``uav/<n>``
                                                     (sphere at the UAV, cube at its reference,
                                                     error line); at start: ``bs`` and ``object``
``/foxglove/poses``      foxglove.PosesInFrame       per period: every UAV's position
``/foxglove/references`` foxglove.PosesInFrame       per period: every UAV's reference position
``/foxglove/log``        foxglove.Log                every LOG frame (name = sending process)
``/foxglove/metrics``    JSON (jsonschema)           per period: ``state_error`` (the summary's),
                                                     ``mean_pos_error_m``, ``uav[n]`` = {``state_error``,
                                                     ``pos_error_m``, ``speed_mps``, ``accel_mps2``,
                                                     ``ax/ay/az_mps2``, ``x/y/z_m``}; ``errors[n]``
``/foxglove/bs``         JSON (jsonschema)           per BS DIAG: ``snr_db`` (null for a skipped
                                                     period), ``lost_slots``, ``deadline_miss``,
                                                     ``t_*_ms``, ``solver_status``
``/foxglove/sensing``    JSON (jsonschema)           per SENSING: ``alpha_ul_deg``, ``alpha_dl_deg``,
                                                     ``alpha_true_deg``, ``error_ul_deg``,
                                                     ``error_dl_deg``, ``snr_db`` (and in rad)
=======================  ==========================  ===========================================
"""
from __future__ import annotations

import functools
import json
import math

import numpy as np
import orjson

FRAME_ID = "swarm"
WORLD = "world"
TOPIC_TF = "/tf"
TOPIC_SCENE = "/foxglove/swarm"
TOPIC_POSES = "/foxglove/poses"
TOPIC_REFS = "/foxglove/references"
TOPIC_LOG = "/foxglove/log"
TOPIC_METRICS = "/foxglove/metrics"
TOPIC_BS = "/foxglove/bs"
TOPIC_SENSING = "/foxglove/sensing"
SCHEMAS = {TOPIC_TF: "foxglove.FrameTransforms", TOPIC_SCENE: "foxglove.SceneUpdate",
           TOPIC_POSES: "foxglove.PosesInFrame", TOPIC_REFS: "foxglove.PosesInFrame", TOPIC_LOG: "foxglove.Log"}
_NUM = {"type": ["number", "null"]}
_UAV_ITEM = {"type": "object", "properties": {
    "id": {"type": "integer"}, "state_error": _NUM, "pos_error_m": _NUM, "speed_mps": _NUM,
    "accel_mps2": _NUM, "ax_mps2": _NUM, "ay_mps2": _NUM, "az_mps2": _NUM,
    "x_m": _NUM, "y_m": _NUM, "z_m": _NUM}}
_JSON_SCHEMAS = {
    TOPIC_METRICS: {"type": "object", "properties": {
        "period": {"type": "integer"}, "time_s": {"type": "number"}, "state_error": {"type": "number"},
        "mean_error": {"type": "number"}, "mean_pos_error_m": {"type": "number"},
        "max_pos_error_m": {"type": "number"}, "mean_accel_mps2": _NUM,
        "uav": {"type": "array", "items": _UAV_ITEM},
        "errors": {"type": "array", "items": _NUM}, "pos_error_m": {"type": "array", "items": _NUM}}},
    TOPIC_BS: {"type": "object", "properties": {
        "period": {"type": "integer"}, "time_s": {"type": "number"}, "snr_db": _NUM,
        "lost_slots": {"type": "integer"}, "lost_slots_total": {"type": "integer"},
        "deadline_miss": {"type": "boolean"}, "deadline_misses_total": {"type": "integer"},
        "skipped": {"type": "boolean"}, "t_uplink_ms": _NUM, "t_sensing_ms": _NUM, "t_solve_ms": _NUM,
        "t_downlink_ms": _NUM, "t_period_ms": _NUM, "solver_status": {"type": "string"},
        "solver_iterations": {"type": "integer"}}},
    TOPIC_SENSING: {"type": "object", "properties": {
        "period": {"type": "integer"}, "time_s": {"type": "number"}, "snr_db": _NUM,
        "alpha_ul": _NUM, "alpha_dl": _NUM, "alpha_true": _NUM, "error_ul": _NUM, "error_dl": _NUM,
        "alpha_ul_deg": _NUM, "alpha_dl_deg": _NUM, "alpha_true_deg": _NUM, "error_ul_deg": _NUM,
        "error_dl_deg": _NUM}},
}
TOPICS = (TOPIC_TF, TOPIC_SCENE, TOPIC_POSES, TOPIC_REFS, TOPIC_LOG, TOPIC_METRICS, TOPIC_BS, TOPIC_SENSING)
_LEVELS = ((40, 4), (30, 3), (20, 2), (10, 1))  # python logging level -> foxglove.Log.Level (>=50: FATAL)


def _pb():
    from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
    from foxglove_schemas_protobuf.Log_pb2 import Log
    from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
    return {"foxglove.FrameTransforms": FrameTransforms, "foxglove.SceneUpdate": SceneUpdate,
            "foxglove.PosesInFrame": PosesInFrame, "foxglove.Log": Log}


def _stamp(msg_ts, t_ns: int) -> None:
    msg_ts.seconds, msg_ts.nanos = divmod(int(t_ns), 1_000_000_000)


@functools.lru_cache(maxsize=4096)
def _rgb(i: int) -> tuple:
    import colorsys
    return colorsys.hsv_to_rgb((i * 0.618034) % 1.0, 0.75, 0.95)


def _color(c, i: int, alpha: float = 1.0) -> None:
    c.r, c.g, c.b = _rgb(i)
    c.a = alpha


def _level(py_level: int) -> int:
    if py_level >= 50:
        return 5
    for lo, fl in _LEVELS:
        if py_level >= lo:
            return fl
    return 0


class FoxgloveDeriver:
    """Frames in, Foxglove messages out: ``on_frame(frame, t_ns) -> [(topic, message, t_ns)]`` where
    message is a protobuf object (SCHEMAS) or a dict (the JSON topics)."""

    def __init__(self, scenario_dict: dict | None = None, n_uavs: int | None = None, frame_id: str = FRAME_ID,
                 hz: float | None = None):
        self.frame_id = frame_id
        self.sc = scenario_dict or {}
        self.N = n_uavs or (self.sc.get("swarm", {}) or {}).get("uavs")
        self.dt = float((self.sc.get("swarm", {}) or {}).get("dt", 0.0) or 0.0)
        if hz is not None and not (hz > 0 and math.isfinite(hz)):
            raise ValueError(f"hz {hz!r}: a rate > 0 (or None: every period)")
        # the swarm's channels (scene, poses, references, per-UAV metrics) for every ``every``-th period only:
        # at ``hz`` instead of 1 / dt; the BS and sensing channels and the logs stay at every period
        self.every = max(1, round(1.0 / (hz * self.dt))) if hz and self.dt > 0 else 1
        self.pb = _pb()
        self.open: dict[int, dict] = {}     # period -> uav -> (state, ref)
        self._templates: dict = {}          # uav -> its SceneUpdate entity's fixed part (_entity)
        self.max_k = -1
        self.alpha_true = None
        try:
            ch, radar = self.sc["channel"], self.sc["radar"]
            d = np.asarray(radar["object_position"], float)[:2] - np.asarray(ch["bs_position"], float)[:2]
            self.alpha_true = float(np.arccos(np.clip(d[0] / max(np.hypot(*d), 1e-12), -1, 1)))
        except (KeyError, TypeError, ValueError):
            pass
        self.started = False

    def start(self, t_ns: int) -> list:
        """The static messages: the frame transform and the BS / sensed object entities."""
        self.started = True
        tf = self.pb["foxglove.FrameTransforms"]()
        x = tf.transforms.add()
        _stamp(x.timestamp, t_ns)
        x.parent_frame_id, x.child_frame_id = WORLD, self.frame_id
        x.rotation.w = 1.0
        out = [(TOPIC_TF, tf, t_ns)]
        su = self.pb["foxglove.SceneUpdate"]()
        try:
            bs = self.sc["channel"]["bs_position"]
            e = su.entities.add()
            _stamp(e.timestamp, t_ns)
            e.frame_id, e.id, e.frame_locked = self.frame_id, "bs", True
            c = e.cubes.add()
            c.pose.position.x, c.pose.position.y, c.pose.position.z = (float(v) for v in bs)
            c.pose.orientation.w = 1.0
            c.size.x = c.size.y = c.size.z = 3.0
            c.color.r, c.color.g, c.color.b, c.color.a = 0.2, 0.2, 0.2, 1.0
            t = e.texts.add()
            t.pose.position.x, t.pose.position.y, t.pose.position.z = float(bs[0]), float(bs[1]), float(bs[2]) + 3
            t.pose.orientation.w = 1.0
            t.billboard, t.font_size, t.text = True, 14.0, "BS"
            t.color.r = t.color.g = t.color.b = t.color.a = 1.0
            obj = self.sc["radar"]["object_position"]
            e = su.entities.add()
            _stamp(e.timestamp, t_ns)
            e.frame_id, e.id, e.frame_locked = self.frame_id, "object", True
            s = e.spheres.add()
            s.pose.position.x, s.pose.position.y, s.pose.position.z = (float(v) for v in obj)
            s.pose.orientation.w = 1.0
            s.size.x = s.size.y = s.size.z = 2.0
            s.color.r, s.color.g, s.color.b, s.color.a = 1.0, 0.2, 0.2, 0.9
        except (KeyError, TypeError, ValueError):
            pass
        if su.entities:
            out.append((TOPIC_SCENE, su, t_ns))
        return out

    def on_frame(self, f, t_ns: int) -> list:
        from isac_ota.protocol import Kind

        out = [] if self.started else self.start(t_ns)
        k = f.KIND
        if k in (Kind.POSE, Kind.POSE_BATCH) and f.period % self.every:
            return out
        if k == Kind.POSE:
            out += self._poses(f.period, [(f.uav, f.state, f.reference, f.control)], t_ns)
        elif k == Kind.POSE_BATCH:
            ctl = f.controls if f.controls is not None and len(f.controls) else [None] * len(f.uavs)
            out += self._poses(f.period, list(zip((int(n) for n in f.uavs), f.states, f.references, ctl)), t_ns)
        elif k == Kind.LOG:
            m = self.pb["foxglove.Log"]()
            _stamp(m.timestamp, f.t_send_ns or t_ns)
            m.level, m.message, m.name = _level(f.level), f.message, f.sender
            m.file, m.line = f.file, int(f.line)
            out.append((TOPIC_LOG, m, t_ns))
        elif k == Kind.DIAG and f.sender == "bs" and not f.extra.get("final"):
            skipped = f.solver_status == "skipped"   # a period the BS did not run: no SNR, no timings
            out.append((TOPIC_BS, {
                "period": f.period, "time_s": f.period * self.dt, "snr_db": None if skipped else f.snr_db,
                "lost_slots": f.lost_slots, "lost_slots_total": f.lost_slots_total,
                "deadline_miss": f.deadline_miss, "deadline_misses_total": f.deadline_misses_total,
                "skipped": skipped, "solver_status": f.solver_status, "solver_iterations": f.solver_iterations,
                **{n: (None if skipped else getattr(f, n)) for n in
                   ("t_uplink_ms", "t_sensing_ms", "t_solve_ms", "t_downlink_ms", "t_period_ms")}}, t_ns))
        elif k == Kind.SENSING:
            dl = f.alpha_dl if f.alpha_dl >= 0 else None   # alpha < 0: no estimate (NO_ESTIMATE)
            ul = f.alpha_ul if f.alpha_ul >= 0 else None
            d = {"period": f.period, "time_s": f.period * self.dt, "snr_db": f.snr_db,
                 "alpha_ul": ul, "alpha_dl": dl}
            if self.alpha_true is not None:
                d["alpha_true"] = self.alpha_true
                d["error_ul"] = abs(ul - self.alpha_true) if ul is not None else None
                d["error_dl"] = abs(dl - self.alpha_true) if dl is not None else None
            for name in ("alpha_ul", "alpha_dl", "alpha_true", "error_ul", "error_dl"):
                if d.get(name) is not None:
                    d[name + "_deg"] = math.degrees(d[name])
            out.append((TOPIC_SENSING, d, t_ns))
        return out

    def _poses(self, k: int, items, t_ns: int) -> list:
        """items: (uav, state (6,), reference (6,), control (3,) or None) of period k."""
        su = self.pb["foxglove.SceneUpdate"]()
        per = self.open.setdefault(k, {})
        for n, x, r, u in items:
            x, r = np.asarray(x, float), np.asarray(r, float)
            if x.shape != (6,) or r.shape != (6,):
                continue
            u = None if u is None or np.size(u) != 3 else np.asarray(u, float)
            self._entity(su, n, k, x, r, t_ns)
            per[n] = (x, r, u, t_ns)
        out = [(TOPIC_SCENE, su, t_ns)] if su.entities else []
        if self.N is not None and len(per) >= self.N:
            out += self._close(k)
        if k > self.max_k:
            self.max_k = k
            for j in [j for j in self.open if j < k - 1]:
                out += self._close(j)
        return out

    def _entity(self, su, n: int, k: int, x, r, t_ns: int) -> None:
        """UAV n's entity: a copy of its fixed part (ids, sizes, colours) with this period's stamp,
        positions and period (the same message as built field by field: ~15 protobuf writes, not ~45)."""
        tpl = self._templates.get(n)
        if tpl is None:
            tpl = self._templates[n] = self._entity_template(n)
        e = su.entities.add()
        e.CopyFrom(tpl)
        _stamp(e.timestamp, t_ns)
        e.metadata[0].value = str(k)
        x0, x1, x2 = x[:3].tolist()
        r0, r1, r2 = r[:3].tolist()
        p = e.spheres[0].pose.position
        p.x, p.y, p.z = x0, x1, x2
        p = e.cubes[0].pose.position
        p.x, p.y, p.z = r0, r1, r2
        a, b = e.lines[0].points
        a.x, a.y, a.z = x0, x1, x2
        b.x, b.y, b.z = r0, r1, r2

    def _entity_template(self, n: int):
        """UAV n's entity with every field but the stamp, the period and the positions: a sphere at the
        UAV, a cube at its reference, the error line between them, in UAV n's colour."""
        e = self.pb["foxglove.SceneUpdate"]().entities.add()
        e.frame_id, e.id, e.frame_locked = self.frame_id, f"uav/{n}", True
        e.metadata.add().key = "period"
        s = e.spheres.add()
        s.pose.position.x = 0.0
        s.pose.orientation.w = 1.0
        s.size.x = s.size.y = s.size.z = 1.5
        _color(s.color, n)
        c = e.cubes.add()
        c.pose.orientation.w = 1.0
        c.size.x = c.size.y = c.size.z = 0.6
        _color(c.color, n, 0.4)
        ln = e.lines.add()
        ln.type = 0  # LINE_STRIP
        ln.thickness, ln.scale_invariant = 1.0, True
        ln.pose.orientation.w = 1.0
        ln.points.add()
        ln.points.add()
        _color(ln.color, n, 0.6)
        return e

    def _close(self, k: int) -> list:
        per = self.open.pop(k, None)
        if not per:
            return []
        t_ns = max(v[3] for v in per.values())
        ns = sorted(per)
        x = np.stack([per[n][0] for n in ns])
        ref = np.stack([per[n][1] for n in ns])
        out = []
        for topic, rows in ((TOPIC_POSES, x[:, :3].tolist()), (TOPIC_REFS, ref[:, :3].tolist())):
            m = self.pb["foxglove.PosesInFrame"]()
            _stamp(m.timestamp, t_ns)
            m.frame_id = self.frame_id
            for px, py, pz in rows:
                p = m.poses.add()
                q = p.position
                q.x, q.y, q.z = px, py, pz
                p.orientation.w = 1.0
            out.append((topic, m, t_ns))
        size = max(per) + 1
        errs: list = [None] * size
        pos: list = [None] * size
        uavs: list = [{"id": n} for n in range(size)]
        d = x - ref
        e_state = np.mean(np.abs(d), axis=1).tolist()        # the summary's state error, per UAV
        e_pos = np.sqrt(np.sum(d[:, :3] ** 2, axis=1)).tolist()
        speed = np.sqrt(np.sum(x[:, 3:] ** 2, axis=1)).tolist()
        xl = x[:, :3].tolist()
        acc = []
        for i, n in enumerate(ns):
            errs[n], pos[n] = e_state[i], e_pos[i]
            row = {"id": n, "state_error": e_state[i], "pos_error_m": e_pos[i], "speed_mps": speed[i],
                   "x_m": xl[i][0], "y_m": xl[i][1], "z_m": xl[i][2]}
            u = per[n][2]
            if u is not None:
                ux, uy, uz = u.tolist()
                row.update(ax_mps2=ux, ay_mps2=uy, az_mps2=uz, accel_mps2=math.sqrt(ux * ux + uy * uy + uz * uz))
                acc.append(row["accel_mps2"])
            uavs[n] = row
        pvals = e_pos
        mean = float(np.mean(np.abs(d)))
        out.append((TOPIC_METRICS, {"period": k, "time_s": k * self.dt, "state_error": mean, "mean_error": mean,
                                    "mean_pos_error_m": float(np.mean(pvals)), "max_pos_error_m": float(max(pvals)),
                                    "mean_accel_mps2": float(np.mean(acc)) if acc else None,
                                    "uav": uavs, "errors": errs, "pos_error_m": pos}, t_ns))
        return out

    def flush(self) -> list:
        out = []
        for k in sorted(self.open):
            out += self._close(k)
        return out


class FoxgloveWriter:
    """Registers the Foxglove schemas/channels on an ``mcap.writer.Writer`` on first use."""

    def __init__(self, writer):
        self.w = writer
        self.channels: dict[str, int] = {}
        self.schemas: dict[str, int] = {}   # schema name -> id (PosesInFrame serves two topics)
        self.seq: dict[str, int] = {}
        self.messages = 0

    def _channel(self, topic: str, msg) -> int:
        cid = self.channels.get(topic)
        if cid is not None:
            return cid
        if isinstance(msg, dict):
            sid = self.w.register_schema(name="isac_ota." + topic.strip("/").replace("/", "."), encoding="jsonschema",
                                         data=json.dumps(_JSON_SCHEMAS[topic]).encode())
            cid = self.w.register_channel(topic=topic, message_encoding="json", schema_id=sid,
                                          metadata={"derived": "foxglove"})
        else:
            from mcap_protobuf.schema import build_file_descriptor_set
            sid = self.schemas.get(msg.DESCRIPTOR.full_name)
            if sid is None:
                sid = self.schemas[msg.DESCRIPTOR.full_name] = self.w.register_schema(
                    name=msg.DESCRIPTOR.full_name, encoding="protobuf",
                    data=build_file_descriptor_set(type(msg)).SerializeToString())
            cid = self.w.register_channel(topic=topic, message_encoding="protobuf", schema_id=sid,
                                          metadata={"derived": "foxglove", "frame_id": FRAME_ID})
        self.channels[topic] = cid
        return cid

    def write(self, items) -> int:
        for topic, msg, t_ns in items:
            cid = self._channel(topic, msg)
            data = to_bytes(msg)
            n = self.seq.get(topic, 0) + 1
            self.seq[topic] = n
            self.w.add_message(channel_id=cid, log_time=int(t_ns), publish_time=int(t_ns), data=data, sequence=n)
            self.messages += 1
        return len(items)


def to_bytes(msg) -> bytes:
    """A derived message's bytes: protobuf serialized, or compact JSON (orjson: NaN / inf as null, JSON has
    neither; ~16x faster than json.dumps for the per-period metrics, 410 -> 26 us at N=50)."""
    if not isinstance(msg, dict):
        return msg.SerializeToString()
    return orjson.dumps(msg, default=_unknown_as_null, option=orjson.OPT_SERIALIZE_NUMPY)


def _unknown_as_null(o):
    return None
