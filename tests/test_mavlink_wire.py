"""The agent's MAVLink bytes to the vehicle are the reference code's (main at 9e29cbd, before the
one-selector MAVLink path): tests/data/mavlink_wire_main.json was written by
``python tests/mavlink_wire.py`` on that code; only what a clock decides is masked (tests/mavlink_wire.py)."""
import json
import os

import pytest

from mavlink_wire import capture

pytestmark = pytest.mark.timeout(90)

GOLDEN = os.path.join(os.path.dirname(__file__), "data", "mavlink_wire_main.json")


@pytest.mark.parametrize("mode", ["accel", "velaccel"])
@pytest.mark.parametrize("signing", [False, True])
def test_agent_bytes_as_the_reference_code(mode, signing):
    want = json.load(open(GOLDEN))[f"{mode}-{'signed' if signing else 'plain'}"]
    got = capture(mode, signing)
    assert got["heartbeats"] == want["heartbeats"]
    assert got["bring_up"] == want["bring_up"]
    assert got["control"] == want["control"]
