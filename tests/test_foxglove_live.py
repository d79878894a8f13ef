"""The live view: frames on Zenoh -> Foxglove WebSocket server; a WebSocket client (the Foxglove
protocol, as the Foxglove app speaks it) subscribes and receives the swarm."""
import asyncio
import json
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from isac_ota.config import Scenario
from isac_ota.mcaplog.foxglove import TOPICS
from isac_ota.protocol import encode, keys
from isac_ota.protocol.frames import Diag, PoseBatch
from zenoh_helpers import free_port, zconf

websockets = pytest.importorskip("websockets")
ROOT = Path(__file__).resolve().parents[1]
RUN = "live-1"
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]


async def _collect(port, topics, until, timeout=30.0):
    """Connect, subscribe to ``topics``, collect {topic: [payload bytes]} until ``until(got)``; also the
    advertise messages' topic lists and the server's status messages, in order."""
    from websockets.asyncio.client import connect

    got = {t: [] for t in topics}
    adverts, statuses = [], []
    deadline = time.monotonic() + timeout
    while True:   # the server may not be up yet
        try:
            ws = await connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, max_size=None)
            break
        except OSError:
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.1)
    async with ws:
        subs = {}
        chans = {}
        while time.monotonic() < deadline and not until(got):
            try:
                msg = await asyncio.wait_for(ws.recv(), timeout=0.5)
            except asyncio.TimeoutError:
                continue
            except websockets.ConnectionClosed:   # the server stopped (the run ended)
                break
            if isinstance(msg, str):
                m = json.loads(msg)
                if m.get("op") == "status":
                    statuses.append(m)
                if m.get("op") == "advertise":
                    adverts.append([ch["topic"] for ch in m["channels"]])
                    new = []
                    for ch in m["channels"]:
                        chans[ch["id"]] = ch
                        if ch["topic"] in topics and ch["topic"] not in subs.values():
                            sid = len(subs) + 1
                            subs[sid] = ch["topic"]
                            new.append({"id": sid, "channelId": ch["id"]})
                    if new:
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
            elif msg[0] == 0x01:   # message data: opcode, subscription id (u32), log time (u64), payload
                sid, _t = struct.unpack_from("<IQ", msg, 1)
                got[subs[sid]].append(bytes(msg[13:]))
    return got, chans, adverts, statuses


def _pose_batch(k, n, t):
    states = np.zeros((n, 6))
    states[:, 0] = np.arange(n) * 10.0 + k
    states[:, 2] = 50.0
    refs = states + 1.0
    return PoseBatch(RUN, k, 0, "agent-0", t, np.arange(n), states, refs, np.full((n, 3), 0.5))


def test_live_view_serves_the_swarm_to_a_websocket_client():
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    from isac_ota.foxglove_live.live import LiveView

    n = 3
    sc = Scenario().with_overrides({"swarm.uavs": n}).to_dict()
    ep = f"tcp/127.0.0.1:{free_port()}"
    pub = zenoh.open(zconf(listen=ep))
    sub = zenoh.open(zconf(connect=ep))
    port = free_port()
    view = LiveView(sub, RUN, sc, port=port, static_every=0.2).start()
    stop = False

    async def feed():
        k = 0
        while not stop:
            pub.put(keys.pose_batch(RUN, "agent-0"), encode(_pose_batch(k, n, time.time_ns())))
            pub.put(keys.diag(RUN, "bs"), encode(Diag(RUN, k, 0, "bs", time.time_ns(), snr_db=25.0 + k)))
            pub.put(keys.pose_batch(RUN, "agent-0"), b"garbage")   # counted and dropped, the view goes on
            k += 1
            await asyncio.sleep(0.02)

    async def main():
        nonlocal stop
        task = asyncio.create_task(feed())
        try:
            return await _collect(port, ["/foxglove/swarm", "/foxglove/metrics", "/foxglove/bs"],
                                  lambda g: len(g["/foxglove/metrics"]) >= 5 and len(g["/foxglove/bs"]) >= 5
                                  and any(b"object" in d for d in g["/foxglove/swarm"]))
        finally:
            stop = True
            await task

    try:
        got, chans, adverts, statuses = asyncio.run(main())
    finally:
        view.close()
        sub.close()
        pub.close()
    assert {c["topic"] for c in chans.values()} >= {"/tf", "/foxglove/swarm", "/foxglove/poses", "/foxglove/metrics"}
    # every channel in the client's first advertise, and no subscription refused: a channel advertised
    # while the client is connected could be refused as "Unknown channel ID" (foxglove-sdk 0.30.3)
    assert set(adverts[0]) == set(TOPICS) and not statuses, (adverts, statuses)
    enc = {c["topic"]: (c["encoding"], c["schemaName"]) for c in chans.values()}
    assert enc["/foxglove/swarm"] == ("protobuf", "foxglove.SceneUpdate") and enc["/foxglove/metrics"][0] == "json"
    scenes = [SceneUpdate.FromString(d) for d in got["/foxglove/swarm"]]
    ids = {e.id for s in scenes for e in s.entities}
    assert {"uav/0", "uav/1", "uav/2", "bs", "object"} <= ids   # the static scene re-sent to a late client
    xs = sorted({e.spheres[0].pose.position.x for s in scenes for e in s.entities if e.id == "uav/1"})
    assert len(xs) >= 5   # it moves
    metrics = [json.loads(d) for d in got["/foxglove/metrics"]]
    assert all(len(m["uav"]) == n and m["uav"][1]["accel_mps2"] == pytest.approx(0.5 * 3 ** 0.5) for m in metrics)
    assert all(m["uav"][0]["pos_error_m"] == pytest.approx(3 ** 0.5) for m in metrics)
    assert all(isinstance(json.loads(d)["snr_db"], float) for d in got["/foxglove/bs"])
    assert view.rejects.total >= 5 and view.frames >= 10


def test_isac_ota_run_foxglove_live(tmp_path):
    """`isac-ota run --foxglove-live PORT`: a client connected during the run sees every UAV move."""
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    port = free_port()
    # real time (dt = 20 ms, 12 s): a viewer connects while it runs, as a person would
    # (600 periods, 12 s: a fresh clone's CI once collected 20+ metrics and no swarm scene in a 300-period run)
    proc = subprocess.Popen([sys.executable, "-m", "deploy.cli", "run", "--uavs", "3", "--periods", "600",
                             "--clock", "realtime", "--downlink", "ideal", "--antennas", "8", "--vehicle", "integrator",
                             "--set", "radar.music_grid=128", "--no-record", "--foxglove-live", str(port), "--json"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        # wait for the data, not a count: 20 metrics AND a swarm scene with its UAVs in it (a scene
        # message can come before the first poses: a fresh clone's CI once stopped at 20 metrics with none)
        def enough(g):
            return len(g["/foxglove/metrics"]) >= 20 and any(
                SceneUpdate.FromString(d).entities for d in g["/foxglove/swarm"])

        got, chans, adverts, statuses = asyncio.run(
            _collect(port, ["/foxglove/swarm", "/foxglove/metrics"], enough, timeout=120))
        out, err = proc.communicate(timeout=180)
    finally:
        proc.kill()
    assert proc.returncode == 0, err[-2000:]
    assert json.loads(out.strip().splitlines()[-1])["periods"] == 600
    seen = {t: len(v) for t, v in got.items()}
    print(f"\nmessages per topic {seen}; channels advertised {sorted(c['topic'] for c in chans.values())}")
    periods = [json.loads(d)["period"] for d in got["/foxglove/metrics"]]
    assert len(periods) >= 20 and periods == sorted(periods)
    assert not [m for m in statuses if m.get("level", 0) >= 2], statuses   # no refused subscription
    ids = {e.id for d in got["/foxglove/swarm"] for e in SceneUpdate.FromString(d).entities}
    assert {"uav/0", "uav/1", "uav/2"} <= ids, (seen, sorted(c["topic"] for c in chans.values()), err[-2000:])


def test_live_view_channels_exist_before_its_server_starts(monkeypatch):
    """A client connected while a channel is added may have its subscription refused ("Unknown channel
    ID", foxglove-sdk 0.30.3: 1 live-view run in 10 never got /foxglove/swarm); so every channel is
    created before the server accepts a client."""
    import foxglove

    from isac_ota.foxglove_live.live import LiveView

    at_start = []
    real = foxglove.start_server

    def spy(*a, **kw):
        at_start.append(set(view._channels))
        return real(*a, **kw)

    monkeypatch.setattr(foxglove, "start_server", spy)
    session = zenoh.open(zconf())
    view = LiveView(session, RUN, Scenario().to_dict(), port=free_port(), liveliness=False)
    try:
        view.start()
    finally:
        view.close()
        session.close()
    assert at_start == [set(TOPICS)]
