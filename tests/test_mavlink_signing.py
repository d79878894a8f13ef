"""MAVLink 2 signing between the agent (uav_agent/vehicles/mavlink.py) and the built-in vehicle
(isac_ota/vehicle_sim/server.py), over real loopback links; the scenario switch (isac_ota/config.py)."""
import os
import time

import numpy as np
import pytest

from isac_ota.config import ConfigError, Scenario, mavlink_signing_key, redact_secrets
from isac_ota.protocol.mavlink import mavlink
from isac_ota.vehicle_sim.model import ModelParams
from isac_ota.vehicle_sim.server import ServerOptions, VehicleServer
from uav_agent.vehicles import VehicleError
from uav_agent.vehicles.mavlink import MavlinkOptions, MavlinkVehicle

pytestmark = pytest.mark.timeout(60)

KEY = bytes(range(32))
OTHER = bytes(32 - i for i in range(32))
ACCEL_ONLY = 3135


def server(key, lockstep=True):
    o = ServerOptions(ekf_ready_delay=0.3, model=ModelParams(vel_max_up=4.0, accel_max_z=8.0), signing_key=key)
    return VehicleServer("tcpin:127.0.0.1:0", sysid=1, lockstep=lockstep, options=o).start()


def agent(srv, key, **opt):
    o = dict(takeoff_alt=2.0, lockstep=srv.lockstep, heartbeat_timeout=1.5, progress=lambda s: None,
             signing_key=key, command_retries=1, command_timeout=0.3)
    o.update(opt)
    return MavlinkVehicle(srv.url, sysid=1, options=MavlinkOptions(**o))


@pytest.fixture
def cleanup():
    items = []
    yield items
    for x in reversed(items):
        x.close()


def _forged_setpoint(key, link_id: int, east_accel: float) -> bytes:
    """A SET_POSITION_TARGET_LOCAL_NED as another sender on the link would write it: unsigned
    (key None) or signed with ``key`` (its own stream: link id, timestamp now)."""
    enc = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    if key is not None:
        enc.signing.secret_key = key
        enc.signing.link_id = link_id
        enc.signing.timestamp = int((time.time() - 1420070400) * 1e5)
        enc.signing.sign_outgoing = True
    msg = mavlink.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, ACCEL_ONLY, 0, 0, 0, 0, 0, 0, 0.0, east_accel, 0.0, 0, 0)
    return bytes(msg.pack(enc))


def _fly_with_injection(v, frames_key, n_steps=10):
    """The agent holds zero acceleration; in every lockstep step a forged +8 m/s^2 east setpoint is
    written into its link between the agent's setpoint and its step command (what ``step`` sends;
    TCP keeps the order), so if the vehicle took it, it would fly that step on it.  Returns the east
    velocity gained."""
    x0 = v.state()
    for _ in range(n_steps):
        v.command_accel([0.0, 0.0, 0.0])
        v._step_seq += 1
        with v._send_lock:
            v._send_setpoint()
            v._link.write(_forged_setpoint(*frames_key, east_accel=8.0))
        v.command(31010, 0.1, float(v._step_seq))   # MAV_CMD_USER_1: the lockstep step
        v._vclock += 0.1
    return float(v.state()[3] - x0[3])


def test_signed_agent_flies_and_forged_setpoints_are_ignored_and_counted(cleanup):
    """Signed agent <-> vehicle: the bring-up and every setpoint pass (0 rejected, the agent's frames
    carry signatures); setpoints written into the link unsigned or signed with another key are
    ignored and counted; the same injection signed with the right key does move the vehicle (so the
    injection itself works)."""
    srv = server(KEY)
    v = agent(srv, KEY)
    cleanup += [srv, v]
    v.start(timeout=30)
    st = srv.signing_stats()
    assert st["rejected"] == 0 and st["good_signature"] > 10, st
    sp = [m for m in srv.received if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    assert sp and all(m._signed for m in sp)

    dv_unsigned = _fly_with_injection(v, (None, 0))
    dv_wrong = _fly_with_injection(v, (OTHER, 3))
    st = srv.signing_stats()
    print(f"\nsigning: east dv unsigned injection {dv_unsigned:.3g}, wrong key {dv_wrong:.3g}; {st}")
    assert abs(dv_unsigned) < 1e-6 and abs(dv_wrong) < 1e-6
    assert st["rejected_setpoints"] == 20 and st["rejected"] == 20 and st["bad_signature"] == 10, st
    dv_right = _fly_with_injection(v, (KEY, 4), n_steps=3)
    assert dv_right > 0.5, dv_right   # accepted: the forged frames themselves are well-formed
    assert srv.signing_stats()["rejected"] == 20


def test_a_forged_frame_with_a_future_timestamp_does_not_lock_the_agent_out(cleanup):
    """One wrongly signed frame on the agent's own stream (its link id) with a timestamp a day ahead:
    refused, and the agent's next frames are still taken (pymavlink's own check recorded the forged
    timestamp before the signature, so the agent's next step got no ACK; the vehicle checks the
    signature first)."""
    srv = server(KEY)
    v = agent(srv, KEY)
    cleanup += [srv, v]
    v.start(timeout=30)
    enc = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    enc.signing.secret_key, enc.signing.link_id = OTHER, v._link.mav.signing.link_id
    enc.signing.timestamp = int((time.time() - 1420070400 + 86400) * 1e5)
    enc.signing.sign_outgoing = True
    with v._send_lock:
        v._link.write(bytes(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(enc)))
    for _ in range(5):
        v.command_accel([0.0, 1.0, 0.0])
        v.step(0.1)   # acknowledged: raises VehicleTimeout if the vehicle refused the agent's frames
    st = srv.signing_stats()
    assert st["rejected"] == 1 and st["bad_signature"] == 1, st


@pytest.mark.parametrize("agent_key", [None, OTHER], ids=["unsigned", "wrong-key"])
def test_an_agent_without_the_key_cannot_fly_the_vehicle(cleanup, agent_key):
    """Unsigned or wrongly signed: the vehicle answers nothing the agent sends (its commands are
    ignored and counted), the bring-up fails with an error, the vehicle never arms."""
    srv = server(KEY)
    v = agent(srv, agent_key)
    cleanup += [srv, v]
    with pytest.raises(VehicleError):
        v.start(timeout=4)
    st = srv.signing_stats()
    assert st["rejected"] > 0 and not srv.model.armed, st
    assert st["bad_signature"] == (0 if agent_key is None else st["rejected"]), st


def test_signing_off_changes_nothing(cleanup):
    """Without a key the vehicle takes unsigned frames and reports no signing counts."""
    srv = server(None)
    v = agent(srv, None)
    cleanup += [srv, v]
    v.start(timeout=30)
    assert srv.signing_stats() is None
    assert not any(getattr(m, "_signed", False) for m in srv.received)
    assert _fly_with_injection(v, (None, 0), n_steps=3) > 0.5   # no signing: anyone on the link steers


# -- the scenario switch ---------------------------------------------------------------------------

def _sc(**veh):
    return Scenario.from_dict({"vehicle": {"backend": "builtin", **veh}})


def test_config_key_hex_or_file(tmp_path):
    hexkey = KEY.hex()
    assert mavlink_signing_key(_sc(signing="on", signing_key=hexkey).vehicle) == KEY
    f = tmp_path / "k.hex"
    f.write_text(hexkey.upper() + "\n")
    assert mavlink_signing_key(_sc(signing="on", signing_key=str(f)).vehicle) == KEY
    raw = tmp_path / "k.bin"
    raw.write_bytes(OTHER)
    assert mavlink_signing_key(_sc(signing="on", signing_key=str(raw)).vehicle) == OTHER
    assert mavlink_signing_key(_sc(signing="off", signing_key=hexkey).vehicle) is None
    assert mavlink_signing_key(Scenario().vehicle) is None


@pytest.mark.parametrize("veh, msg", [
    ({"signing": "on"}, "needs vehicle.signing_key"),
    ({"signing": "on", "signing_key": "abcd"}, "64 hex digits"),
    ({"signing": "on", "signing_key": "/nonexistent/key"}, "cannot read the key file"),
    ({"signing": "on", "signing_key": KEY.hex(), "backend": "integrator"}, "needs vehicle.backend"),
    ({"signing": "maybe"}, "not allowed"),
])
def test_config_refuses_bad_signing(veh, msg):
    with pytest.raises(ConfigError, match=msg):
        Scenario.from_dict({"vehicle": {"backend": veh.pop("backend", "builtin"), **veh}})


def test_config_refuses_a_key_file_of_the_wrong_size(tmp_path):
    f = tmp_path / "short.bin"
    f.write_bytes(os.urandom(16))
    with pytest.raises(ConfigError, match="32-byte key"):
        _sc(signing="on", signing_key=str(f))


def test_the_log_holds_only_a_fingerprint_of_a_hex_key():
    d = _sc(signing="on", signing_key=KEY.hex()).to_dict()
    red = redact_secrets(d)
    fp = red["vehicle"]["signing_key"]
    assert fp.startswith("sha256:") and KEY.hex() not in str(red) and d["vehicle"]["signing_key"] == KEY.hex()
    sc = Scenario.from_dict(red)   # a log's scenario still loads (analysis), but cannot sign
    with pytest.raises(ConfigError, match="fingerprint"):
        mavlink_signing_key(sc.vehicle)


def test_isac_ota_run_signed_end_to_end(tmp_path):
    """`isac-ota run` on built-in vehicles with vehicle.signing on: every vehicle verifies, nothing is
    ignored (0 in the summary), the trajectory is the unsigned run's bit for bit, and the log's
    run_config holds the key's fingerprint, not the key."""
    import json
    import subprocess
    import sys

    from isac_ota.mcaplog.read import LogReader

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    base = ["--uavs", "4", "--antennas", "16", "--set", "radar.music_grid=256", "--periods", "60",
            "--downlink", "ideal", "--set", "vehicle.profile=ideal", "--json", "--no-foxglove"]
    out = {}
    for name, extra in (("plain", []), ("signed", ["--set", "vehicle.signing=on", "--set",
                                                    f"vehicle.signing_key={KEY.hex()}"])):
        states = tmp_path / f"{name}.npy"
        p = subprocess.run([sys.executable, "-m", "deploy.cli", "run", *base, *extra, "--states-out", str(states),
                            "--out", str(tmp_path / f"{name}.mcap")], cwd=root, capture_output=True, text=True,
                           timeout=170)
        assert p.returncode == 0, p.stderr[-4000:]
        out[name] = (json.loads(p.stdout.strip().splitlines()[-1]), np.load(states))
    s, x = out["signed"]
    assert s["vehicle_signing"] == {"vehicles": 4, "rejected": 0, "rejected_setpoints": 0, "rejected_by_uav": {}}, s
    assert "vehicle_signing" not in out["plain"][0]
    np.testing.assert_array_equal(x, out["plain"][1])
    r = LogReader(tmp_path / "signed.mcap")
    for _ in r:
        pass
    cfg = r.metadata["run_config"]["json"]
    assert KEY.hex() not in cfg and '"signing_key": "sha256:' in cfg


def test_multi_host_deployment_signed(tmp_path):
    """`isac-ota host` x 3 + `isac-ota start` on loopback (Python router), built-in vehicles beside
    their agents, signing on with a key file: the run completes and each agent host's exit line
    reports its vehicles' signing counts (0 ignored)."""
    import json

    from multihost_helpers import local_spawn, run_deployment, write_topology
    from isac_ota.runtime.bus import free_port

    key = tmp_path / "mavlink.key"
    key.write_text(KEY.hex() + "\n")
    hosts = [("h1", "127.0.0.1", ["router", "air", "bs"]), ("h2", "127.0.0.1", ["agent:0-1"]),
             ("h3", "127.0.0.1", ["agent:2-3"])]
    sc = {"swarm.uavs": 4, "swarm.periods": 30, "downlink.mode": "ideal", "vehicle.backend": "builtin",
          "vehicle.profile": "ideal", "bs.antennas_rx": 16, "bs.antennas_tx": 16, "radar.music_grid": 256,
          "vehicle.signing": "on", "vehicle.signing_key": str(key)}
    topo = write_topology(tmp_path / "t.toml", "sig1", [f"tcp/127.0.0.1:{free_port()}"], hosts, sc)
    rc, s, states, logs, host_rc = run_deployment(topo, tmp_path, ["h1", "h2", "h3"], local_spawn, timeout=150,
                                                  router_host="h1")
    assert rc == 0 and s is not None, "\n".join(f"--- {k}\n{v[-2000:]}" for k, v in logs.items())
    assert np.all(np.isfinite(states))
    for h in ("h2", "h3"):
        line = [ln for ln in logs[h].splitlines() if ln.startswith('{"host"')][-1]
        out = json.loads(line)
        assert out["vehicle_signing"] == {"vehicles": 2, "rejected": 0, "rejected_setpoints": 0,
                                          "rejected_by_uav": {}}, out
        assert set(out["exit_codes"].values()) == {0}, out
