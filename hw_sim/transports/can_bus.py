"""CAN sinks through python-can: ``virtual`` (in-process) and ``socketcan`` (vcan0)."""

from __future__ import annotations

import can

from hw_sim.errors import TransportError
from hw_sim.transports.base import SinkStats


class PythonCanSink:
    """Sends frames on a python-can bus.

    Args:
        interface: python-can interface name (``"virtual"``, ``"socketcan"``).
        channel: bus channel (``"vcan0"``, or any name for the virtual bus).
    """

    def __init__(self, interface: str, channel: str) -> None:
        self.interface = interface
        self.channel = channel
        self.stats = SinkStats()
        try:
            self._bus = can.Bus(interface=interface, channel=channel)
        except (can.CanError, OSError, ValueError) as e:
            raise TransportError(f"cannot open CAN bus {interface}:{channel}: {e}") from e

    def describe(self) -> str:
        """Banner text."""
        return f"{self.interface} {self.channel}"

    def send(self, arbitration_id: int, data: bytes, t_ns: int | None = None) -> bool:
        """Send one standard-id frame; a bus error is counted as a drop. (``t_ns`` is not
        carried: a SocketCAN frame has no device time; the kernel stamps its reception.)"""
        msg = can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)
        try:
            self._bus.send(msg, timeout=0.5)
        except can.CanError:
            self.stats.dropped += 1
            return False
        self.stats.sent += 1
        self.stats.bytes_sent += len(data)
        return True

    def close(self) -> None:
        """Shut the bus down."""
        self._bus.shutdown()
