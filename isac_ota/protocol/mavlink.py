"""The MAVLink wire protocol (autopilot side): pymavlink imported with MAVLink 2 selected, shared by
the agent's vehicle backend and the built-in vehicle (ArduPilot and PX4 SITL speak MAVLink 2).

pymavlink picks the wire protocol from the MAVLINK20 environment variable at import time and can
switch it globally when a v2 frame arrives on a v1 link; select v2 up front, once, for everyone.
"""
import os

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":
    os.environ["MAVLINK20"] = "1"
    mavutil.set_dialect(mavutil.current_dialect)

mavlink = mavutil.mavlink


def enum_name(enum: str, value: int) -> str:
    e = mavlink.enums.get(enum, {})
    return e[value].name if value in e else f"{enum}({value})"
