"""What `isac-ota run` shows a person: a progress bar on a terminal only, and a summary with units,
the non-zero exit codes only, and the next step with the log's path."""
from __future__ import annotations

import fcntl
import json
import os
import pty
import struct
import subprocess
import sys
import termios

from deploy import launch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ARGS = ["--uavs", "2", "--periods", "6", "--antennas", "12", "--downlink", "ideal", "--vehicle", "integrator"]


def test_progress_bar_only_on_a_terminal(monkeypatch):
    assert launch.progress_bar(10, "lockstep") is None          # pytest captures: not a TTY
    monkeypatch.setattr(sys.stdout, "isatty", lambda: True)
    assert launch.progress_bar(10, "lockstep") is None          # stderr still not a TTY
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True)
    assert launch.progress_bar(10, "lockstep", quiet=True) is None   # --json
    bar = launch.progress_bar(10, "lockstep")
    try:
        assert bar is not None and bar.total == 10
    finally:
        bar.close()


def _on_a_terminal(argv) -> str:
    """Run with stdout and stderr on a pseudo-terminal; everything it wrote."""
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 120, 0, 0))   # a terminal's size
    p = subprocess.Popen([sys.executable, "-m", "deploy.cli", "run", *argv], cwd=ROOT, stdin=subprocess.DEVNULL,
                         stdout=slave, stderr=slave)
    os.close(slave)
    chunks = []
    while True:
        try:
            data = os.read(master, 65536)
        except OSError:   # EIO: the child closed the terminal
            break
        if not data:
            break
        chunks.append(data)
    os.close(master)
    assert p.wait(120) == 0
    return b"".join(chunks).decode(errors="replace")


def test_terminal_run_shows_progress_and_a_readable_summary(tmp_path):
    mcap = tmp_path / "run.mcap"
    out = _on_a_terminal([*ARGS, "--out", str(mcap)])
    assert "lockstep periods" in out and "deadline misses bs" in out          # the tqdm bar and its postfix
    assert "m and m/s mixed" in out and "position" in out and " m/s " in out   # units of the state error
    assert "not a deadline figure" in out                                    # lockstep latency explained
    assert "exit codes" not in out                                           # all 0: not printed
    assert f"isac-ota analyze {mcap}" in out and "Foxglove" in out            # the next step


def test_json_on_a_terminal_prints_only_the_json(tmp_path):
    out = _on_a_terminal([*ARGS, "--no-record", "--json"])
    lines = [ln for ln in out.replace("\r", "\n").splitlines() if ln.strip()]
    assert len(lines) == 1, lines[:5]
    s = json.loads(lines[0])
    assert s["periods"] == 6 and "mean_abs_position_error_m" in s and "mean_abs_velocity_error_mps" in s
