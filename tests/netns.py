"""Network namespaces as "hosts" for the multi-host tests, and the test suite's own link emulator.

``Lab(n)`` makes namespaces ``<tag>-h0 .. h<n-1>`` (10.77.0.1.. /24 on eth0, loopback up) and a hub
namespace ``<tag>-hub`` holding the other end of every veth pair.  This kernel has no sch_netem, so the
links are impaired by ``hub`` (below, run inside the hub namespace): a learning Ethernet switch over
AF_PACKET sockets that delays every frame by ``delay_ms`` + U(0, ``jitter_ms``) and drops it with
probability ``loss``, once per direction (host -> hub -> host: one hop, so the round trip sees the delay
twice).  Frames are whole Ethernet frames: TCP's own retransmission and congestion control react to
the loss as on a real link.  The hosts' veths have checksum, TSO and GSO offloads off (SIOCETHTOOL)
so every frame the hub forwards is a complete, checksummed, MTU-sized packet.

A link goes down for a window (``Lab.link_down(i, seconds)``): the hub drops every frame from or to
host ``i``'s port until then (counted apart, printed at exit), as a pulled cable would; TCP above it
retransmits when the link is back.  Requests reach the hub as lines ``<port> <seconds>`` in its
``--ctl`` file, read on SIGUSR1.

Addresses exist only inside these namespaces; ``Lab.close`` (also at exit, and from a finally) deletes
them and the hub, whatever happened.

    python tests/netns.py hub --ports p0,p1 --delay-ms 10 --jitter-ms 2 --loss 0.05 --seed 1 --ctl /tmp/ctl
    python tests/netns.py offload-off eth0
"""
from __future__ import annotations

import atexit
import os
import shutil
import subprocess
import sys
import time

SUBNET = "10.77.0"


def can_create() -> str:
    """'' when namespaces can be made here, else the reason (the tests skip with it)."""
    if sys.platform != "linux":
        return "network namespaces need Linux"
    if os.geteuid() != 0:
        return "network namespaces need root (CI runs as root)"
    if shutil.which("ip") is None:
        return "the `ip` command (iproute2) is not installed"
    name = f"isacprobe{os.getpid()}"
    p = subprocess.run(["ip", "netns", "add", name], capture_output=True, text=True)
    if p.returncode:
        return f"cannot create a network namespace: {p.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", name], capture_output=True)
    return ""


def _ip(*args, check=True):
    p = subprocess.run(["ip", *args], capture_output=True, text=True)
    if check and p.returncode:
        raise RuntimeError(f"ip {' '.join(args)}: {p.stderr.strip()}")
    return p


class Lab:
    def __init__(self, n: int, delay_ms: float = 0.0, jitter_ms: float = 0.0, loss: float = 0.0, seed: int = 1,
                 tag: str | None = None):
        self.n = n
        self.tag = tag or f"i15{os.getpid() % 100000}"
        self.hosts = [f"{self.tag}-h{i}" for i in range(n)]
        self.hub_ns = f"{self.tag}-hub"
        self.addrs = [f"{SUBNET}.{i + 1}" for i in range(n)]
        self.hub = None
        self.procs: list = []
        self.params = (delay_ms, jitter_ms, loss, seed)
        self.ctl = f"/tmp/{self.tag}-hub.ctl"
        self.hub_log = f"/tmp/{self.tag}-hub.log"   # a file, not a pipe: a full pipe nobody reads would stall
        self._hub_report = ""                       # the hub (and with it every link)
        atexit.register(self.close)
        try:
            self._make()
        except Exception:
            self.close()
            raise

    def _make(self) -> None:
        _ip("netns", "add", self.hub_ns)
        _ip("-n", self.hub_ns, "link", "set", "lo", "up")
        ports = []
        for i, ns in enumerate(self.hosts):
            _ip("netns", "add", ns)
            _ip("-n", ns, "link", "set", "lo", "up")
            port = f"p{i}"
            _ip("link", "add", f"{self.tag}e{i}", "netns", ns, "type", "veth", "peer", "name", port,
                "netns", self.hub_ns)
            _ip("-n", ns, "link", "set", f"{self.tag}e{i}", "name", "eth0")
            _ip("-n", ns, "addr", "add", f"{self.addrs[i]}/24", "dev", "eth0")
            _ip("-n", ns, "link", "set", "eth0", "up")
            _ip("-n", self.hub_ns, "link", "set", port, "up")
            self.exec(ns, [sys.executable, os.path.abspath(__file__), "offload-off", "eth0"], check=True)
            ports.append(port)
        d, j, l, s = self.params
        self.hub = subprocess.Popen(["ip", "netns", "exec", self.hub_ns, sys.executable, os.path.abspath(__file__),
                                     "hub", "--ports", ",".join(ports), "--delay-ms", str(d), "--jitter-ms", str(j),
                                     "--loss", str(l), "--seed", str(s), "--ctl", self.ctl],
                                    stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                    stderr=open(self.hub_log, "wb"), start_new_session=True)
        time.sleep(0.3)
        if self.hub.poll() is not None:
            raise RuntimeError(f"hub exited: {self.hub_report()[-2000:]}")

    def link_down(self, host: int, seconds: float) -> None:
        """Host ``host``'s link drops every frame, both ways, for ``seconds`` from now."""
        import signal

        with open(self.ctl, "w") as fh:
            fh.write(f"p{host} {seconds}\n")
        os.kill(self.hub.pid, signal.SIGUSR1)

    def hub_report(self) -> str:
        """What the hub said: the links taken down, and at exit its counts (forwarded / dropped /
        dropped while a link was down)."""
        try:
            with open(self.hub_log, errors="replace") as fh:
                return fh.read().strip()
        except OSError:
            return self._hub_report

    def exec(self, ns: str, argv, check=False, **kw):
        return subprocess.run(["ip", "netns", "exec", ns, *argv], capture_output=True, text=True, check=check, **kw)

    def popen(self, ns: str, argv, log_path: str, **kw):
        fh = open(log_path, "wb")
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        p = subprocess.Popen(["ip", "netns", "exec", ns, *argv], stdout=fh, stderr=subprocess.STDOUT,
                             stdin=subprocess.DEVNULL, start_new_session=True, env=env, **kw)
        p.log_path = log_path
        self.procs.append(p)
        return p

    def rtt_ms(self, src: int = 1, dst: int = 0, count: int = 5) -> float:
        """Mean TCP connect round trip (a SYN / SYN-ACK), from host ``src`` to a listener on ``dst``."""
        code = ("import socket,time,sys\n"
                "ts=[]\n"
                f"for _ in range({count}):\n"
                "  s=socket.socket(); t=time.perf_counter()\n"
                "  try:\n"
                f"    s.settimeout(5); s.connect(('{self.addrs[dst]}', 9))\n"
                "  except (ConnectionRefusedError, OSError): pass\n"
                "  ts.append(time.perf_counter()-t); s.close()\n"
                "print(1e3*sorted(ts)[len(ts)//2])\n")
        p = self.exec(self.hosts[src], [sys.executable, "-c", code], check=True)
        return float(p.stdout.strip())

    def close(self) -> None:
        import signal

        for p in self.procs + ([self.hub] if self.hub else []):
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
        for p in self.procs + ([self.hub] if self.hub else []):
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
        self.procs, self.hub = [], None
        self._hub_report = self.hub_report()
        for path in (self.ctl, self.hub_log):
            try:
                os.unlink(path)
            except OSError:
                pass
        for ns in self.hosts + [self.hub_ns]:
            _ip("netns", "del", ns, check=False)


# ------------------------------------------------------------------------------ inside a namespace

def offload_off(ifname: str) -> None:
    """ethtool -K IF tx off tso off gso off, by ioctl (no ethtool binary here)."""
    import array
    import fcntl
    import socket
    import struct

    SIOCETHTOOL = 0x8946
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for cmd in (0x1F, 0x24, 0x17):   # ETHTOOL_STSO, ETHTOOL_SGSO, ETHTOOL_STXCSUM (in dependency order)
        buf = array.array("B", struct.pack("II", cmd, 0))
        ifr = struct.pack("16sP", ifname.encode(), buf.buffer_info()[0])
        fcntl.ioctl(s, SIOCETHTOOL, ifr)
    s.close()


def hub(ports, delay_ms: float, jitter_ms: float, loss: float, seed: int, ctl: str | None = None) -> None:
    """A learning switch over AF_PACKET with per-frame delay, jitter and loss (see the module doc)."""
    import heapq
    import random
    import select
    import signal
    import socket

    rng = random.Random(seed)
    ETH_P_ALL = 0x0003
    PACKET_OUTGOING = 4
    socks = []
    for p in ports:
        s = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(ETH_P_ALL))
        s.bind((p, 0))
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        s.setblocking(False)
        socks.append(s)
    where: dict[bytes, int] = {}
    heap: list = []
    seq = 0
    running = [True]
    signal.signal(signal.SIGTERM, lambda *_: running.__setitem__(0, False))
    down_until = [0.0] * len(ports)   # a port's link is down (every frame dropped) until then

    def on_usr1(*_):
        try:
            for line in open(ctl or "").read().split("\n"):
                if line.strip():
                    name, secs = line.split()
                    down_until[ports.index(name)] = time.monotonic() + float(secs)
                    print(f"hub: {name} down for {float(secs):g} s", file=sys.stderr, flush=True)
        except (OSError, ValueError) as exc:
            print(f"hub: bad link-down request: {exc}", file=sys.stderr, flush=True)

    signal.signal(signal.SIGUSR1, on_usr1)
    d, j = delay_ms / 1e3, jitter_ms / 1e3
    fwd = dropped = down = errors = 0
    while running[0]:
        now = time.monotonic()
        while heap and heap[0][0] <= now:
            _, _, out, frame = heapq.heappop(heap)
            if down_until[out] > now:   # the link went down while the frame was in flight
                down += 1
                continue
            try:
                socks[out].send(frame)
                fwd += 1
            except OSError:
                dropped += 1
        timeout = max(0.0, heap[0][0] - time.monotonic()) if heap else 0.5
        r, _, _ = select.select(socks, [], [], timeout)
        now = time.monotonic()
        for s in r:
            i = socks.index(s)
            for _ in range(64):
                try:
                    frame, addr = s.recvfrom(65535)
                except BlockingIOError:
                    break
                except OSError:   # ENETDOWN once, after `ip link set <port> down`: the socket works
                    errors += 1   # again when the port is up (an uncaught one ended the hub, and with
                    break         # it every link, for good: the likely cause of session 4's stalled link-down trial)
                if addr[2] == PACKET_OUTGOING:
                    continue
                if down_until[i] > now:
                    down += 1
                    continue
                src, dst = frame[6:12], frame[0:6]
                where[src] = i
                outs = [where[dst]] if dst in where else [k for k in range(len(socks)) if k != i]
                for o in outs:
                    if o == i:
                        continue
                    if down_until[o] > now:
                        down += 1
                        continue
                    if loss and rng.random() < loss:
                        dropped += 1
                        continue
                    seq += 1
                    heapq.heappush(heap, (now + d + (rng.random() * j if j else 0.0), seq, o, frame))
    print(f"hub: forwarded {fwd}, dropped {dropped}, dropped while a link was down {down}, port errors {errors}",
          file=sys.stderr)


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers(dest="cmd", required=True)
    h = sub.add_parser("hub")
    h.add_argument("--ports", required=True)
    h.add_argument("--delay-ms", type=float, default=0.0)
    h.add_argument("--jitter-ms", type=float, default=0.0)
    h.add_argument("--loss", type=float, default=0.0)
    h.add_argument("--seed", type=int, default=1)
    h.add_argument("--ctl", help="link-down requests (<port> <seconds> lines), read on SIGUSR1")
    o = sub.add_parser("offload-off")
    o.add_argument("ifname")
    a = ap.parse_args()
    if a.cmd == "hub":
        hub(a.ports.split(","), a.delay_ms, a.jitter_ms, a.loss, a.seed, a.ctl)
    else:
        offload_off(a.ifname)
