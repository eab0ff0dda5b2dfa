"""Shapes shared by every sink."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol


@dataclass
class SinkStats:
    """Counts of a sink: ``sent`` delivered, ``dropped`` refused (closed, full, error)."""

    sent: int = 0
    dropped: int = 0
    bytes_sent: int = 0


class CanSink(Protocol):
    """Where simulated CAN frames go."""

    stats: SinkStats

    def send(self, arbitration_id: int, data: bytes) -> bool:
        """Put one classic standard-id frame on the bus; False when dropped."""
        ...

    def describe(self) -> str:
        """Where the frames can be received (for the CLI banner)."""
        ...

    def close(self) -> None:
        """Release the bus / pty."""
        ...


class ByteSink(Protocol):
    """Where laser telegrams go (serial pty, UDP)."""

    stats: SinkStats

    def send(self, data: bytes) -> bool:
        """Write one telegram; False when dropped."""
        ...

    def describe(self) -> str:
        """Where the telegrams can be read."""
        ...

    def close(self) -> None:
        """Release the port / socket."""
        ...
