"""Laser telegram sinks: a serial pseudo-terminal, or UDP datagrams to loopback.

Both model when a telegram reaches the host (:meth:`delay_ns`, which the player adds to
each sweep's time): an LMS2xx starts sending ``sweep_to_send_s`` after the end of a sweep,
and a serial line then takes 10 bits per byte at its baud (732 bytes at 38,400 baud:
190.6 ms). A pty moves bytes at once, so the pty sink's telegram is written whole at the
moment its last byte would arrive. The UDP sink sends at ``sweep_to_send_s`` and puts the
sender's clock (the simulated time of sending) in the stamped carriage of
:mod:`protocol.lms`.
"""

from __future__ import annotations

import socket

from hw_sim.errors import TransportError
from hw_sim.transports.base import SinkStats
from hw_sim.transports.pty_port import PtyPort
from protocol.lms import stamp_datagram

#: Bits per byte on a serial line (start, 8 data, stop).
BITS_PER_BYTE = 10
#: Default serial baud of the simulated LMS (the gateway's default too), bit/s.
DEFAULT_BAUD = 38400


class PtyLaserSink:
    """LMS telegrams as a byte stream on a pty (open the slave path with pyserial).

    Args:
        write_timeout_s: longest wait for room in the pty before a telegram is dropped.
        baud: the serial line's baud the transmission time is modelled at, bit/s.
        sweep_to_send_s: end of a sweep to the first byte, s.
    """

    def __init__(self, write_timeout_s: float = 0.5, baud: int = DEFAULT_BAUD,
                 sweep_to_send_s: float = 0.0) -> None:
        if baud <= 0 or sweep_to_send_s < 0:
            raise TransportError("laser baud must be > 0 and sweep-to-send >= 0")
        self._port = PtyPort(write_timeout_s)
        self.stats = SinkStats()
        self.baud = baud
        self.sweep_to_send_ns = int(round(sweep_to_send_s * 1e9))

    @property
    def path(self) -> str:
        """Slave path for ``serial.Serial(path)``."""
        return self._port.slave_path

    def describe(self) -> str:
        """Banner text."""
        return f"serial {self.path}"

    def delay_ns(self, n_bytes: int) -> int:
        """Sweep end to the last byte of a telegram of ``n_bytes``, ns."""
        return self.sweep_to_send_ns + n_bytes * BITS_PER_BYTE * 1_000_000_000 // self.baud

    def send(self, data: bytes, t_ns: int | None = None) -> bool:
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
    """One LMS telegram per UDP datagram to ``host:port`` (loopback by default).

    Args:
        port, host: destination. sweep_to_send_s: end of a sweep to the datagram, s.
        stamped: put the send time in the stamped carriage (else bare telegrams).
    """

    def __init__(self, port: int, host: str = "127.0.0.1", sweep_to_send_s: float = 0.0,
                 stamped: bool = True) -> None:
        if not 0 < port < 65536:
            raise TransportError(f"UDP port {port} out of range")
        self.address = (host, port)
        self.stats = SinkStats()
        self.sweep_to_send_ns = int(round(sweep_to_send_s * 1e9))
        self.stamped = stamped
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def describe(self) -> str:
        """Banner text."""
        return f"udp {self.address[0]}:{self.address[1]}"

    def delay_ns(self, n_bytes: int) -> int:
        """Sweep end to the datagram, ns (the network takes no modelled time)."""
        return self.sweep_to_send_ns

    def send(self, data: bytes, t_ns: int | None = None) -> bool:
        """Send one datagram, stamped with ``t_ns`` when given and ``stamped`` (a
        refused or full socket counts as a drop)."""
        if t_ns is not None and self.stamped:
            data = stamp_datagram(data, max(0, t_ns))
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
