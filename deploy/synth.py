"""Synthesised lockstep logs: the frames an ``isac-ota run --clock lockstep`` would record, without
processes or Zenoh (for tests, benchmarks and trying the analysis tools).

``synth_run(scenario, path)`` runs the loop of a lockstep emulation in one process, in the order
the processes exchange frames, and writes every frame to MCAP in the recorder's format (one
channel per key, protobuf schema ``isac_ota.v1.<Msg>``, ``run_config`` metadata, ``log_time`` =
a simulated receive time, ``publish_time`` = ``t_send_ns``):

* agents: POSE (k, n) for every UAV, UPLINK_TX (k, 0..5, n)  (``controller.uav_uplink_samples``);
* the BS: the real BS process core ``bs_controller.core.BSCore`` (BS_RADAR_TX, DL_TX, DIAG,
  SENSING), fed the frames it would receive;
* the channel emulator: CHANNEL_STATE (``draw_channels`` + ``channel_estimate``), BS_RX per slot
  (``air_uplink_slot``; ``lost`` slots are not delivered), its 'ul' / 'dl' DIAG markers,
  UAV_RX and ECHO (``air_downlink_slot`` / ``air_echo_slot``);
* agents apply ``Re{a z} + a_ref`` (``uav_acceleration``) and step the double integrator, as the
  offline simulator does, so a loss-free synthesised run has exactly ``simulate()``'s states;
* after the last period: the final POSE (K) of every UAV, and a few LOG lines.

``LogWriter`` is the recorder's file format without the network (also used by benchmarks).
"""
from __future__ import annotations

import json
import logging

import numpy as np
from mcap.writer import CompressionType, Writer

from isac_ota import controller as ctl
from isac_ota.math.channels import Channels, draw_channels
from isac_ota.math.dynamics import step
from isac_ota.protocol import (PROTOCOL_VERSION, Diag, Echo, Kind, Log, Phase, PhaseEnd, Pose, UavRx, UplinkTx, BsRx,
                               ChannelState, decode, encode, keys)
from isac_ota.reference import initial_state, make_reference
from isac_ota.mcaplog.channels import McapChannels

LIBRARY = "isac-ota synth"


class LogWriter:
    """Write frames to an MCAP file exactly as ``recorder.Recorder`` lays them out."""

    def __init__(self, path, run: str, scenario_dict: dict | None = None, *, prefix: str = keys.DEFAULT_PREFIX,
                 chunk_size: int = 256 * 1024, compression: str = "zstd"):
        self.path = str(path)
        self.run, self.prefix = run, prefix
        self._fh = open(self.path, "wb")
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[compression]
        self.writer = Writer(self._fh, chunk_size=chunk_size, compression=comp)
        self.writer.start(profile="", library=LIBRARY)
        self._channels = McapChannels(self.writer, prefix)
        self.counts: dict = {}
        self.messages = 0
        if scenario_dict is not None:
            self.writer.add_metadata("run_config", {
                "json": json.dumps(scenario_dict, sort_keys=True, default=str), "run": run, "prefix": prefix,
                "protocol_version": str(PROTOCOL_VERSION), "source": "synth"})

    def _channel(self, key: str) -> int:
        return self._channels.id(key)

    def write_raw(self, key: str, data: bytes, log_time_ns: int, publish_time_ns: int) -> None:
        cid = self._channel(key)
        n = self.counts.get(key, 0) + 1
        self.counts[key] = n
        self.messages += 1
        self.writer.add_message(channel_id=cid, log_time=int(log_time_ns), data=data,
                                publish_time=int(publish_time_ns), sequence=n)

    def write(self, frame, log_time_ns: int) -> None:
        self.write_raw(keys.key_for(frame, self.prefix), encode(frame, validate=False), log_time_ns,
                       frame.t_send_ns)

    def close(self, stats: dict | None = None) -> None:
        self.writer.add_metadata("recorder_stats", {"messages": str(self.messages),
                                                    "channels": str(len(self._channels)),
                                                    "counts_json": json.dumps(self.counts, sort_keys=True),
                                                    **({k: str(v) for k, v in (stats or {}).items()})})
        self.writer.finish()
        self._fh.close()


class _Clock:
    """Simulated time: period k starts at t0 + k dt; each frame advances a few microseconds."""

    def __init__(self, t0_ns: int, dt: float):
        self.t0, self.dt_ns = int(t0_ns), int(round(dt * 1e9))
        self.now = self.t0

    def period(self, k: int) -> None:
        self.now = max(self.now, self.t0 + k * self.dt_ns)

    def tick(self, ns: int = 2_000) -> int:
        self.now += ns
        return self.now


def synth_run(scenario, path, run: str = "synth", *, lost=(), t0_ns: int = 1_700_000_000_000_000_000,
              spectra: bool = False, agents_per_process: int = 10, log_lines: bool = True) -> dict:
    """Write a synthesised lockstep log of ``scenario`` to ``path``; returns the run's own summary
    (the keys of ``simulate --json``: state_error per period, mean_abs_state_error, ...).

    ``lost``: (period, slot) uplink slots the channel emulator does not deliver to the BS (counted in its DIAG).
    ``spectra``: also publish the uplink MUSIC spectrum in SENSING (what a BS with spectra on does).
    """
    from bs_controller.core import BSCore

    # the synthesised log is the per-slot (unbatched) form of a lockstep run
    sc = scenario.with_overrides({"emulation.batch": False})
    N, K, dt = sc.swarm.uavs, sc.swarm.periods, sc.swarm.dt
    ideal = sc.downlink.mode == "ideal"
    lost = set(map(tuple, lost))
    w = LogWriter(path, run, sc.to_dict(), prefix=sc.emulation.prefix)
    clock = _Clock(t0_ns, dt)
    ref = make_reference(sc, K)
    x = initial_state(sc)
    gamma = ctl.uplink_gamma(sc, x - ref.x[0])
    ranges = [(lo, min(N, lo + agents_per_process) - 1) for lo in range(0, N, agents_per_process)]
    agent_of = {}
    for lo, hi in ranges:
        for n in range(lo, hi + 1):
            agent_of[n] = f"agent-{lo}" if lo == hi else f"agent-{lo}-{hi}"

    def emit(frame):
        frame.t_send_ns = clock.tick()
        w.write(frame, clock.tick(30_000))   # ~30 us transport latency

    bs = BSCore(sc, run)
    spec_bs = ctl.BSController(sc, N) if spectra else None
    bs_out = list(bs.start(clock.now / 1e9))
    state_error = []
    last_u = [None] * N
    ul_lost_total = 0
    dl_lost_total = {a: 0 for a in set(agent_of.values())}
    spectra_ul = {}
    if log_lines:
        emit(Log(run, 0, 0, "launcher", 0, logging.INFO, f"synthesised lockstep run: N={N}, K={K}", "synth"))

    def to_bs(frames):
        out = []
        for f in frames:  # what the BS process gets: the frame decoded from its wire bytes
            out += bs.on_frame(decode(f.KIND, encode(f, validate=False)), clock.now / 1e9)
        return out

    def flush_bs(outs):
        """Publish the BS's outputs; return the DL_TX frames among them."""
        dl = []
        for _, f in outs:
            if f.KIND == Kind.SENSING and spectra and f.period in spectra_ul:
                f.spectrum_ul = spectra_ul.pop(f.period)
                f.grid_start, f.grid_stop = float(bs.bs.grid[0]), float(bs.bs.grid[-1])
            emit(f)
            if f.KIND == Kind.DL_TX:
                dl.append(f)
        return dl

    for k in range(K):
        clock.period(k)
        flush_bs(bs_out)  # BS_RADAR_TX of period k (opened after k - 1)
        e = x - ref.x[k]
        state_error.append(float(np.mean(np.abs(e))))
        # agents: POSE + uplink
        tx = np.zeros((N, ctl.UL_SLOTS), ctl.WIRE)
        for n in range(N):
            emit(Pose(run, k, 0, agent_of[n], 0, n, x[n].copy(), ref.x[k][n].copy(), last_u[n]))
        for n in range(N):
            s = ctl.uav_uplink_samples(sc, n, k, e[n], gamma)
            tx[n] = s
            for t in range(ctl.UL_SLOTS):
                emit(UplinkTx(run, k, t, agent_of[n], 0, complex(s[t]), n))
        # the channel emulator: channels, CSI, uplink slots
        ch = draw_channels(sc, x[:, :3], k)
        csi = ctl.channel_estimate(sc, ch, k)
        cs = ChannelState(run, k, 0, "air", 0, csi.H_ul, csi.H_dl, csi.G, float(sc.channel.csi_error_std))
        emit(cs)
        outs = to_bs([cs])
        radar = bs.bs.radar_uplink_tx(k)
        noise = ctl.uplink_noise(sc, k)
        n_lost = 0
        r_slots = {}
        for t in range(ctl.UL_SLOTS):
            r = ctl.air_uplink_slot(ch.H_ul, tx[:, t], ch.G, radar[:, t], noise[:, t])
            if (k, t) in lost:
                n_lost += 1
                continue
            f = BsRx(run, k, t, "air", 0, r)
            r_slots[t] = r
            emit(f)
            outs += to_bs([f])
        ul_lost_total += n_lost
        d = Diag(run, k, 0, "air", 0, lost_slots=n_lost, lost_slots_total=ul_lost_total,
                 phase_end=PhaseEnd(Phase.UL, sent=tuple(sorted(r_slots))))
        emit(d)
        outs += to_bs([d])
        if spectra:  # the spectrum the BS computed: same inputs, same function, its own instance
            got = np.array([(k, t) not in lost for t in range(ctl.UL_SLOTS)])
            R = np.column_stack([r_slots.get(t, np.zeros(sc.bs.antennas_rx, ctl.WIRE)) for t in range(ctl.UL_SLOTS)])
            c = Channels(csi.H_ul, csi.H_dl, csi.G, bs.beta, bs.alpha)
            up = spec_bs.uplink(c, R, received=None if got.all() else got, gamma=bs.gamma)
            if up.music is not None:
                spectra_ul[k] = np.asarray(up.spectrum_db, np.float32)
        radar = (Kind.BS_RADAR_TX, Kind.BS_RADAR_TX_BATCH)   # the next period's, sent when it opened
        dl = flush_bs([o for o in outs if o[1].KIND not in radar])
        bs_out = [o for o in outs if o[1].KIND in radar]
        # the channel emulator: downlink to the agents, echo to the BS
        z = np.zeros((N, ctl.DL_SLOTS), complex)
        have = np.zeros((N, ctl.DL_SLOTS), bool)
        a = np.full(ctl.DL_SLOTS, np.nan, complex) if dl else None
        echo_out = []
        echo_sent = []
        for f in dl:
            t = f.slot
            a[t] = f.a
            if ideal:
                zt = ctl.wire(f.samples)
            else:
                zt = ctl.air_downlink_slot(ch.H_dl, f.samples, ctl.downlink_noise(sc, k, N)[:, t])
            for n in range(N):
                emit(UavRx(run, k, t, "air", 0, complex(zt[n]), n))
                z[n, t], have[n, t] = zt[n], True
            if not ideal:
                ef = Echo(run, k, t, "air", 0, ctl.air_echo_slot(ch.G, f.samples, ctl.echo_noise(sc, k)[:, t]))
                emit(ef)
                echo_sent.append(t)
                echo_out += to_bs([ef])
        d = Diag(run, k, 0, "air", 0, lost_slots=n_lost, lost_slots_total=ul_lost_total,
                 phase_end=PhaseEnd(Phase.DL, slots=tuple(sorted(f.slot for f in dl)), echo=tuple(echo_sent)))
        emit(d)
        echo_out += to_bs([d])
        flush_bs(echo_out)
        # agents apply
        u = np.zeros((N, 3))
        for n in range(N):
            if a is not None and have[n].any():
                aa = np.where(np.isnan(a), 0, a)
                aa = aa.real if not np.any(aa.imag) else aa
                u[n] = ctl.uav_acceleration(z[n], aa) + ref.a[k][n]
            else:
                u[n] = ref.a[k][n]
            last_u[n] = u[n].copy()
        for lo, hi in ranges:
            ag = agent_of[lo]
            lost_here = int((~have[lo:hi + 1]).sum())
            dl_lost_total[ag] += lost_here
            emit(Diag(run, k, 0, ag, 0, t_period_ms=1.0 + 0.01 * (k % 7), lost_slots=lost_here,
                      lost_slots_total=dl_lost_total[ag], extra={"uavs": [lo, hi], "failsafe": 0}))
        x = step(x, u, dt)
    clock.period(K)
    for n in range(N):
        emit(Pose(run, K, 0, agent_of[n], 0, n, x[n].copy(), ref.x[K][n].copy(), last_u[n]))
    if log_lines:
        emit(Log(run, K, 0, "bs", 0, logging.INFO, f"{K} periods done", "bs_controller"))
        emit(Log(run, K, 0, "air", 0, logging.WARNING, f"{ul_lost_total} uplink slots lost", "channel_emulator"))
    for proc in ("air", "bs", *sorted(set(agent_of.values()))):   # every process's final DIAG, as a real run's
        emit(Diag(run, K, 0, proc, 0, extra={"final": True, "stats": {}, "rejects": {}, "rejects_total": 0,
                                             "errors": 0, "stopped_by": "STOP"}))
    w.close()
    summary = {"controller": sc.controller.kind, "uavs": N, "antennas": sc.bs.antennas_rx, "periods": K,
               "state_error": state_error, "mean_abs_state_error": float(np.mean(state_error)),
               "final_state_error": float(state_error[-1]), "messages": w.messages,
               "lost_slots": ul_lost_total, "states_final": x.tolist()}
    return summary
