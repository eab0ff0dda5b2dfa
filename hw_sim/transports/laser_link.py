"""Laser telegram sinks: a serial pseudo-terminal, or UDP datagrams to loopback."""

from __future__ import annotations

import socket

from hw_sim.errors import TransportError
from hw_sim.transports.base import SinkStats
from hw_sim.transports.pty_port import PtyPort


class PtyLaserSink:
    """LMS telegrams as a byte stream on a pty (open the slave path with pyserial)."""

    def __init__(self, write_timeout_s: float = 0.5) -> None:
        self._port = PtyPort(write_timeout_s)
        self.stats = SinkStats()

    @property
    def path(self) -> str:
        """Slave path for ``serial.Serial(path)``."""
        return self._port.slave_path

    def describe(self) -> str:
        """Banner text."""
        return f"serial {self.path}"

    def send(self, data: bytes) -> bool:
        """Write one telegram; dropped (counted) when the reader is not keeping up."""
        if self._port.write(data):
            self.stats.sent += 1
            self.stats.bytes_sent += len(data)
            return True
        self.stats.dropped += 1
        return False

    def close(self) -> None:
        """Close the pty."""
        self._port.close()


class UdpLaserSink:
    """One LMS telegram per UDP datagram to ``host:port`` (loopback by default)."""

    def __init__(self, port: int, host: str = "127.0.0.1") -> None:
        if not 0 < port < 65536:
            raise TransportError(f"UDP port {port} out of range")
        self.address = (host, port)
        self.stats = SinkStats()
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def describe(self) -> str:
        """Banner text."""
        return f"udp {self.address[0]}:{self.address[1]}"

    def send(self, data: bytes) -> bool:
        """Send one datagram (a refused or full socket counts as a drop)."""
        try:
            self._sock.sendto(data, self.address)
        except OSError:
            self.stats.dropped += 1
            return False
        self.stats.sent += 1
        self.stats.bytes_sent += len(data)
        return True

    def close(self) -> None:
        """Close the socket."""
        self._sock.close()
