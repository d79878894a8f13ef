"""Issue 16 end to end: `isac-ota run` under kill -9 / restart of each role, SIGTERM, a launcher
killed, a role left gone, a full disk, a slow link.

Here on one host, on loopback: a role is killed and started again by hand with the same id (what an
operator does on another host), and the slow link is the channel emulator's own one-way latency
(``--latency-ms``), which delays the same frames a slow link between hosts would (air -> BS, air ->
UAVs).  The same cases between network namespaces (a role killed and restarted on another "host",
10 ms one way on a real link): tests/test_multihost_netns.py."""
from __future__ import annotations

import glob
import json
import os
import signal
import subprocess
import sys
import tempfile
import time

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SMALL = ["--uavs", "4", "--antennas", "8", "--downlink", "ideal", "--vehicle", "integrator",
         "--agents-per-process", "2"]


def _pids(run_id: str, role: str) -> list[int]:
    """PIDs of `deploy.cli <role> --run <run_id>` processes (by /proc cmdline)."""
    out = []
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/cmdline", "rb") as fh:
                argv = fh.read().split(b"\0")
        except OSError:
            continue
        a = [x.decode(errors="replace") for x in argv]
        if "deploy.cli" in a and role in a and run_id in a and "run" not in a[a.index("deploy.cli") + 1:][:1]:
            out.append(int(d))
    return out


class Run:
    """`isac-ota run` in the background, plus a Zenoh session on its hub watching the DIAGs."""

    def __init__(self, tmp_path, *extra, name="run"):
        from isac_ota.runtime.bus import free_port

        self.port = free_port()
        self.hub = f"tcp/127.0.0.1:{self.port}"
        self.run_id = f"f{os.getpid()}-{name}-{self.port}"
        self.out = tmp_path / f"{name}.mcap"
        self.stdout = open(tmp_path / f"{name}.out", "w+")
        self.stderr = open(tmp_path / f"{name}.err", "w+")
        cmd = [sys.executable, "-m", "deploy.cli", "run", "--json", "--run-id", self.run_id, "--listen", self.hub,
               "--out", str(self.out), *extra]
        self.proc = subprocess.Popen(cmd, cwd=ROOT, stdout=self.stdout, stderr=self.stderr, text=True)
        self.top = -1
        self.extra_procs: list = []
        self._session = None

    def watch(self, timeout=60.0):
        """Connect to the run and follow the latest period the BS / agents report."""
        import zenoh

        t_end = time.time() + timeout
        while self._session is None:
            try:
                conf = zenoh.Config()
                conf.insert_json5("mode", '"peer"')
                conf.insert_json5("scouting/multicast/enabled", "false")
                conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
                conf.insert_json5("connect/endpoints", json.dumps([self.hub]))
                self._session = zenoh.open(conf)
            except Exception:
                if time.time() > t_end or self.proc.poll() is not None:
                    raise
                time.sleep(0.2)
        from isac_ota.protocol.frames import decode

        def cb(sample):
            try:
                f = decode(str(sample.key_expr), sample.payload.to_bytes())
                if not f.extra.get("final") and (f.sender == "bs" or f.sender.startswith("agent")):
                    self.top = max(self.top, f.period)
            except Exception:
                pass

        self._sub = self._session.declare_subscriber(f"isac/{self.run_id}/diag/*", cb)

    def wait_period(self, k, timeout=120.0):
        t_end = time.time() + timeout
        while self.top < k:
            assert self.proc.poll() is None, self.err()
            assert time.time() < t_end, f"period {k} not reached (at {self.top})\n{self.err()}"
            time.sleep(0.05)

    def scenario_json(self) -> str:
        paths = glob.glob(os.path.join(tempfile.gettempdir(), f"isac-{self.run_id}-*", "scenario.json"))
        assert paths, "the launcher's scenario.json"
        return paths[0]

    def kill(self, role: str) -> None:
        pids = _pids(self.run_id, role)
        assert len(pids) == 1, (role, pids)
        os.kill(pids[0], signal.SIGKILL)

    def restart(self, role: str, *extra) -> None:
        """The role started again by hand, as on another host (no launcher of its own)."""
        cmd = [sys.executable, "-m", "deploy.cli", role, "--run", self.run_id, "--scenario-json", self.scenario_json(),
               "--connect", self.hub, "--listen", "tcp/127.0.0.1:0", *extra]
        env = {k: v for k, v in os.environ.items() if k != "ISAC_OTA_LAUNCHER_PID"}
        self.extra_procs.append(subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                                 text=True, env=env))

    def wait(self, timeout=240.0):
        try:
            self.proc.wait(timeout)
        finally:
            self.close()
        self.stdout.seek(0)
        lines = self.stdout.read().strip().splitlines()
        return self.proc.returncode, (json.loads(lines[-1]) if lines else None), self.err()

    def err(self) -> str:
        self.stderr.flush()
        with open(self.stderr.name) as fh:
            return fh.read()[-6000:]

    def close(self):
        if self.proc.poll() is None:
            self.proc.kill()
        for p in self.extra_procs:
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()
        if self._session is not None:
            self._session.close()
            self._session = None


# -- recovery ----------------------------------------------------------------------------------------

# lockstep variants are -m slow (~30 s each; the real-time ones, the harder case, stay in the suite)
# the suite keeps the BS's real-time restart (36 s); the channel emulator's and the agents' (36 s each) and the
# lockstep variants run with the slow tests (the suite must stay well under 20 min on 2 cores)
@pytest.mark.parametrize("clock", [pytest.param("lockstep", marks=pytest.mark.slow), "realtime"])
@pytest.mark.parametrize("role", [pytest.param("channel-emulator", marks=pytest.mark.slow), "bs",
                                  pytest.param("agent", marks=pytest.mark.slow)])
def test_kill9_and_restart_each_role_mid_run(tmp_path, role, clock):
    """kill -9 a role mid-run and start it again by hand: it gets the run's START on request and
    rejoins; the run completes with exit 0 and the outage counted (was: a restarted role never
    rejoined; a restarted real-time air had no t0)."""
    if clock == "lockstep":
        extra = ["--periods", "1500", "--phase-timeout", "0.5"]
        at = 100
    else:
        extra = ["--periods", "1500", "--clock", "realtime", "--no-probe"]   # 30 s: a restart takes 3-25 s here
        at = 60
    r = Run(tmp_path, *SMALL, *extra, "--role-gone-timeout", "40", "--no-foxglove", "--keep-logs", name=f"{role}-{clock}")
    try:
        r.watch()
        r.wait_period(at)
        name = {"channel-emulator": "air", "bs": "bs", "agent": "agent-2-3"}[role]
        r.kill(role if role != "agent" else "agent") if role != "agent" else _kill_agent(r, "2-3")
        time.sleep(1.0)
        r.restart(role, *(["--ids", "2-3"] if role == "agent" else []))
        rc, summary, err = r.wait()
    finally:
        r.close()
    assert rc == 0, err
    out = [o for o in summary["role_outages"] if o["role"] == name]
    assert len(out) == 1, (summary["role_outages"], err)
    assert 0 < out[0]["gone_period"] <= out[0]["back_period"] <= summary["periods"]
    # control came back after the outage (before it, at most gone_period periods had control)
    assert summary["periods_with_control"] > out[0]["gone_period"] + 50, (summary["periods_with_control"], out)
    assert summary["exit_codes"][name] == -signal.SIGKILL
    assert all(p.returncode == 0 for p in r.extra_procs), [p.stderr.read()[-2000:] for p in r.extra_procs]


def _kill_agent(r: Run, ids: str) -> None:
    pids = [p for p in _pids(r.run_id, "agent") if ids in open(f"/proc/{p}/cmdline", "rb").read().decode(errors="replace")]
    assert len(pids) == 1, pids
    os.kill(pids[0], signal.SIGKILL)


def test_a_role_gone_for_good_ends_the_run(tmp_path):
    """The BS killed and never restarted: the run ends after the bound with a clear message and
    exit 1 (was: it crawled at one phase timeout per period, ~50 min for 600 periods, exit 0)."""
    r = Run(tmp_path, *SMALL, "--periods", "3000", "--phase-timeout", "0.5", "--role-gone-timeout", "3", name="gone")
    try:
        r.watch()
        r.wait_period(50)
        t_kill = time.time()
        r.kill("bs")
        rc, summary, err = r.wait(timeout=60)
    finally:
        r.close()
    assert rc == 1
    assert "bs gone for 3 s since period" in err and "--role-gone-timeout" in err
    assert time.time() - t_kill < 30
    assert summary is not None and summary["interrupted"] and summary["periods_done"] < 3000


def test_sigterm_stops_cleanly_with_a_footer_and_a_summary(tmp_path):
    """SIGTERM to `isac-ota run`: the roles stop, the MCAP has its footer, what ran is printed, no
    process is left (was: the recorder ran on forever, no footer)."""
    from isac_ota.mcaplog.read import LogReader

    r = Run(tmp_path, *SMALL, "--periods", "5000", name="term")
    try:
        r.watch()
        r.wait_period(100)
        r.proc.send_signal(signal.SIGTERM)
        rc, summary, err = r.wait(timeout=60)
    finally:
        r.close()
    assert rc == 143, err
    assert summary["interrupted"] and 100 <= summary["periods_done"] < 5000
    assert "terminated (SIGTERM)" in err and "ran " in err
    assert all(v is not None for v in summary["exit_codes"].values())
    reader = LogReader(r.out)
    n = sum(1 for _ in reader)
    assert reader.complete and n > 0
    for role in ("record", "channel-emulator", "bs", "agent"):
        assert _pids(r.run_id, role) == [], role


def test_children_stop_when_their_launcher_is_killed(tmp_path):
    """kill -9 of the launcher: every child, the recorder too, stops by itself (was: the recorder
    ran on forever)."""
    r = Run(tmp_path, *SMALL, "--periods", "100000", name="orphan")
    try:
        r.watch()
        r.wait_period(20)
        r.proc.kill()
        r.proc.wait(10)
        t_end = time.time() + 20
        left = None
        while time.time() < t_end:
            left = {role: _pids(r.run_id, role) for role in ("record", "channel-emulator", "bs", "agent")}
            if not any(left.values()):
                break
            time.sleep(0.2)
    finally:
        for role in ("record", "channel-emulator", "bs", "agent"):
            for p in _pids(r.run_id, role):
                os.kill(p, signal.SIGKILL)
        r.close()
    assert not any(left.values()), left


def test_a_role_started_alone_is_not_orphaned(tmp_path):
    """A role started by a script that exits (its parent gone at once) keeps running (was: it
    stopped itself as 'orphaned' after 1 s)."""
    run_id = f"alone{os.getpid()}"
    script = (f"{sys.executable} -m deploy.cli bs --run {run_id} --uavs 4 --antennas 8 --downlink ideal "
              f"--listen tcp/127.0.0.1:0 > {tmp_path}/bs.log 2>&1 &")
    env = {k: v for k, v in os.environ.items() if k != "ISAC_OTA_LAUNCHER_PID"}
    subprocess.run(["sh", "-c", script], cwd=ROOT, env=env, check=True)
    try:
        time.sleep(6.0)
        assert len(_pids(run_id, "bs")) == 1, open(tmp_path / "bs.log").read()
    finally:
        for p in _pids(run_id, "bs"):
            os.kill(p, signal.SIGTERM)


# -- nothing lost in silence ------------------------------------------------------------------------

def _tmpfs(path, size="300k"):
    path.mkdir()
    p = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True)
    if p.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({p.stderr.decode().strip()}); "
                    "test_recorder_write_error_said_at_once injects the error instead")


def test_full_disk_stops_the_run_and_says_what_was_not_recorded(tmp_path):
    """The recorder on a 300 KB tmpfs: it says so at once, the launcher stops, the summary counts
    what was not recorded (was: the writer thread died silently and the run went on)."""
    disk = tmp_path / "disk"
    _tmpfs(disk)
    try:
        r = Run(tmp_path, *SMALL, "--periods", "20000", "--out", str(disk / "full.mcap"), name="full")
        try:
            rc, summary, err = r.wait(timeout=180)
        finally:
            r.close()
        assert rc == 1, err
        assert "recorder: cannot write" in err and "No space left on device" in err
        assert "stopping the run" in err
        assert summary["interrupted"] and summary["periods_done"] < 20000
        assert summary["not_recorded"] > 0, summary
        r2 = Run(tmp_path, *SMALL, "--periods", "300", "--out", str(disk / "full2.mcap"), "--on-record-error",
                 "continue", name="full2")
        try:
            rc2, summary2, err2 = r2.wait(timeout=180)
        finally:
            r2.close()
        # a full disk from the start: the recorder cannot even open its file, the run refuses to start
        assert rc2 != 0 and ("No space" in err2 or "cannot write" in err2), err2
    finally:
        subprocess.run(["umount", "-l", str(disk)], capture_output=True)


def test_record_never_overwrites_a_log(tmp_path):
    """`isac-ota record` (and `run`) with an existing --out refuse (was: truncated the file, periods
    0-114 gone, and `analyze` reported 0 lost)."""
    out = tmp_path / "log.mcap"
    out.write_bytes(b"previous run")
    p = subprocess.run([sys.executable, "-m", "deploy.cli", "record", "--run", "x", "--out", str(out),
                        "--no-multicast", "--listen", "tcp/127.0.0.1:0", "--duration", "0.5"],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "refusing to overwrite" in p.stderr
    assert out.read_bytes() == b"previous run"
    p = subprocess.run([sys.executable, "-m", "deploy.cli", "run", *SMALL, "--periods", "5", "--out", str(out)],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "refusing to overwrite" in p.stderr
    assert out.read_bytes() == b"previous run"


# -- real time over slow links ----------------------------------------------------------------------

def test_realtime_over_a_slow_link_is_flagged(tmp_path):
    """A slow link at dt = 20 ms: the start warns that it is over the period's budget and the run in
    which no control arrived exits 1 (was: 6000 of 6000 downlink samples lost, exit 0, no warning).
    The campaign's 10 ms between hosts delayed every hop; the channel emulator's latency delays only its own
    outbound hops (air -> BS, air -> UAVs), so 10 ms here still lets ~20 % of the periods through
    (measured: 24 of 100, 1056 of 1200 samples lost); 40 ms (two periods: none can, even with the agents waking late on a loaded machine)."""
    r = Run(tmp_path, *SMALL, "--periods", "100", "--clock", "realtime", "--no-probe", "--latency-ms", "40",
            "--no-record", name="slow")
    try:
        rc, summary, err = r.wait(timeout=120)
    finally:
        r.close()
    assert "warning: emulation.latency_ms + jitter_ms = 40 ms one way > the 2 ms" in err
    # the periods that start before the delayed frames pile up may still get control through (2 of 100
    # seen on an idle machine): then the run says how little arrived; with none it fails
    assert "lost or late" in err, err
    assert summary is None or summary["periods_with_control"] <= 5, summary
    if summary is None or summary["periods_with_control"] == 0:
        assert rc == 1 and "no control ever reached a UAV" in err, err
    else:
        assert rc == 0, err


def test_a_clean_runs_log_is_complete(tmp_path):
    """A clean `isac-ota run`: `analyze` finds every period and every process's final DIAG in the log
    (found by the campaign's completeness check: the recorder stopped 0.2 s after CONTROL STOP, before
    the roles published their final DIAGs, so no real log had them)."""
    out = tmp_path / "clean.mcap"
    p = subprocess.run([sys.executable, "-m", "deploy.cli", "run", *SMALL, "--periods", "30", "--out", str(out)],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-3000:]
    a = subprocess.run([sys.executable, "-m", "deploy.cli", "analyze", str(out), "--out", str(tmp_path / "a"),
                        "--no-plots", "--json"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert a.returncode == 0, a.stderr[-3000:]
    c = json.loads(a.stdout.strip().splitlines()[-1])["completeness"]
    assert c["complete"] and c["finals_missing"] == [] and c["periods_full"] == 30, c


# -- SIGSTOP ------------------------------------------------------------------------------------------

def _role_pid(r: Run, role: str) -> int:
    pids = (_pids(r.run_id, role) if role != "agent" else
            [p for p in _pids(r.run_id, "agent")
             if "2-3" in open(f"/proc/{p}/cmdline", "rb").read().decode(errors="replace")])
    assert len(pids) == 1, pids
    return pids[0]


# lockstep variants are -m slow (the real-time ones, the harder case, stay in the suite)
# lockstep in the suite; the real-time variants (14 s each, and at the mercy of the machine's load: one in
# ~10 runs missed its control-count bound at load 1-5) with the slow tests
@pytest.mark.parametrize("clock", ["lockstep", pytest.param("realtime", marks=pytest.mark.slow)])
# the agent's lockstep case failed here once in two runs before (misses went on 60 periods after SIGCONT,
# 85 s): the BS and the other agents timed out a few ms before the channel emulator's forced close of the frozen
# agent's uplink; their lockstep guards are now 2 / 3 phase timeouts (tests/test_faults.py)
# (the channel emulator's and the BS's lockstep cases, ~15 s each, with the slow set: the suite must stay well under 20 min)
@pytest.mark.parametrize("role", [pytest.param("channel-emulator", marks=pytest.mark.slow),
                                  pytest.param("bs", marks=pytest.mark.slow), "agent"])
def test_sigstop_of_a_role_mid_run(tmp_path, role, clock):
    """SIGSTOP a role for 3 s mid-run, then SIGCONT: the launcher says at once that it is stopped and
    when it continued, the run completes (exit 0) with the freeze in the summary (``role_freezes``)
    and its periods counted as deadline misses; control comes back after it."""
    if clock == "lockstep":
        extra = ["--periods", "400", "--phase-timeout", "0.5"]
    else:
        extra = ["--periods", "450", "--clock", "realtime", "--no-probe"]
    r = Run(tmp_path, *SMALL, *extra, "--no-record", "--no-foxglove", name=f"stop-{role}-{clock}")
    try:
        r.watch()
        r.wait_period(60)
        pid = _role_pid(r, role)
        os.kill(pid, signal.SIGSTOP)
        try:
            time.sleep(3.0)
        finally:
            os.kill(pid, signal.SIGCONT)
        rc, summary, err = r.wait(timeout=180)
    finally:
        r.close()
    name = {"channel-emulator": "air", "bs": "bs", "agent": "agent-2-3"}[role]
    assert rc == 0, err
    assert f"{name} is stopped (SIGSTOP) at period" in err and f"{name} continued at period" in err, err
    fr = summary["role_freezes"]
    assert [f["role"] for f in fr] == [name], fr
    lo, hi = fr[0]["stopped_period"], fr[0]["continued_period"]
    assert 2.5 <= fr[0]["stopped_s"] <= 4.5 and lo >= 55, fr
    missed = set(summary["deadline_miss_periods_bs"]) | set(summary["deadline_miss_periods_agents"])
    in_freeze = [k for k in range(lo, hi + 20) if k in missed]
    print(f"\n{role} {clock}: freeze {fr[0]}; misses {summary['deadline_misses']} (bs {summary['deadline_misses_bs']}), "
          f"{len(in_freeze)} periods with a miss in [{lo}, {hi + 20}); control in {summary['periods_with_control']} "
          f"of {summary['periods']}; air {summary['air']}")
    print(f"  periods with a miss: before {sum(1 for k in range(lo) if k in missed)} of {lo}; "
          f"after {sum(1 for k in range(hi + 50, summary['periods']) if k in missed)} of {summary['periods'] - hi - 50}")
    if clock == "realtime":   # ~150 periods of the schedule passed while it was frozen: each one counted
        assert hi - lo >= 100 and len(in_freeze) >= 0.8 * (hi - lo), (lo, hi, len(in_freeze))
    elif role == "agent":     # lockstep: the channel emulator closes each uplink without it at its phase timeout;
        # the BS and the other agents wait for that close (no deadline of theirs runs out), so the
        # freeze is the frozen agent's missing uplink (2 UAVs x 6 slots a period) and, after SIGCONT, its own
        # period the channel emulator closed without it (caught up: one agent miss, at the freeze's start,
        # which the launcher's 0.2 s freeze check places in or just before [lo, hi)), nothing more
        assert summary["air"]["ul_missing"] >= 12 * 3, summary["air"]
        assert summary["deadline_misses_bs"] == 0 and summary["deadline_misses"] <= 1, sorted(missed)
        assert all(k <= lo for k in in_freeze), (lo, sorted(missed))
        assert summary["air"]["dl_without_channel"] == 0 and summary["periods_with_control"] == summary["periods"]
    elif role == "bs":        # lockstep: the channel emulator closes each downlink without the BS's DL_TX at its phase
        # timeout; its 'dl' marker tells the agents nothing came (no control that period, no timeout of
        # theirs), and the BS's backlog DL_TX after SIGCONT is late at the channel emulator, counted
        assert summary["periods_with_control"] < summary["periods"] and summary["air"]["late"] > 0, summary["air"]
    else:                     # lockstep waits: a few phase timeouts, each a miss
        assert in_freeze, (lo, hi, sorted(missed))
    assert summary["periods_with_control"] > 0
    if clock == "lockstep":   # it recovers: 50 periods after the freeze no period misses any more
        # (real time is not judged so: at a load of 11-15 on 2 cores a run without any freeze missed
        # 40-50 of every 50 periods; tests/test_faults.py checks the channel emulator's backlog rule instead)
        assert not [k for k in range(hi + 50, summary["periods"]) if k in missed], sorted(missed)
    if role == "channel-emulator" and clock == "realtime":   # the channel emulator's backlog of the frozen periods, counted
        assert summary["air"]["stale"] > 0, summary["air"]


def test_a_role_stopped_past_the_bound_ends_the_run(tmp_path):
    """The BS SIGSTOPped and never continued: the run ends after --role-gone-timeout with the role
    named and exit 1, not a silent crawl or an anonymous stall."""
    r = Run(tmp_path, *SMALL, "--periods", "3000", "--phase-timeout", "0.5", "--role-gone-timeout", "3",
            "--no-record", name="stopped")
    try:
        r.watch()
        r.wait_period(30)
        t_stop = time.time()
        os.kill(_role_pid(r, "bs"), signal.SIGSTOP)
        rc, summary, err = r.wait(timeout=60)
    finally:
        for p in _pids(r.run_id, "bs"):
            os.kill(p, signal.SIGKILL)
        r.close()
    assert rc == 1, err
    assert "bs is stopped (SIGSTOP) at period" in err and "bs stopped (SIGSTOP) for 3 s since period" in err, err
    assert time.time() - t_stop < 40
    assert summary["interrupted"] and summary["periods_done"] < 3000
