"""A transparent UDP MAVLink proxy that records (parses) what passes through, for tests and debugging.

    proxy = UdpSniffer(("127.0.0.1", vehicle_port)).start()   # vehicle served on udpin:127.0.0.1:<port>
    agent connects to proxy.url (udpout:127.0.0.1:<proxy port>)
    proxy.from_agent -> list of parsed MAVLink messages the agent sent, in order
"""
from __future__ import annotations

import socket
import threading

from isac_ota.protocol.mavlink import mavlink


class UdpSniffer:
    def __init__(self, upstream: tuple[str, int], listen: tuple[str, int] = ("127.0.0.1", 0)):
        self.upstream = upstream
        self.sock_agent = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)   # faces the agent
        self.sock_agent.bind(listen)
        self.sock_vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # faces the vehicle
        self.sock_vehicle.bind(("127.0.0.1", 0))
        for s in (self.sock_agent, self.sock_vehicle):
            s.settimeout(0.05)
        self.agent_addr = None
        self.from_agent: list = []
        self.from_vehicle: list = []
        self._p_agent = mavlink.MAVLink(None)
        self._p_vehicle = mavlink.MAVLink(None)
        for p in (self._p_agent, self._p_vehicle):
            p.robust_parsing = True
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []

    @property
    def url(self) -> str:
        host, port = self.sock_agent.getsockname()[:2]
        return f"udpout:{host}:{port}"

    def _pump_agent(self) -> None:
        while not self._stop.is_set():
            try:
                data, addr = self.sock_agent.recvfrom(65535)
            except (socket.timeout, OSError):
                continue
            self.agent_addr = addr
            self.from_agent.extend(m for m in (self._p_agent.parse_buffer(data) or [])
                                   if m.get_type() != "BAD_DATA")
            self.sock_vehicle.sendto(data, self.upstream)

    def _pump_vehicle(self) -> None:
        while not self._stop.is_set():
            try:
                data, _ = self.sock_vehicle.recvfrom(65535)
            except (socket.timeout, OSError):
                continue
            self.from_vehicle.extend(m for m in (self._p_vehicle.parse_buffer(data) or [])
                                     if m.get_type() != "BAD_DATA")
            if self.agent_addr is not None:
                self.sock_agent.sendto(data, self.agent_addr)

    def start(self) -> "UdpSniffer":
        self._threads = [threading.Thread(target=f, daemon=True) for f in (self._pump_agent,
                                                                           self._pump_vehicle)]
        for t in self._threads:
            t.start()
        return self

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=1.0)
        self.sock_agent.close()
        self.sock_vehicle.close()
