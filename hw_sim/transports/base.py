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

    def send(self, arbitration_id: int, data: bytes, t_ns: int | None = None) -> bool:
        """Put one classic standard-id frame on the bus; False when dropped.

        ``t_ns``: the frame's device time (simulated time of its sample, ns), which an
        adapter that stamps frames (slcan with timestamps on) serves; None = its own clock.
        """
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

    def send(self, data: bytes, t_ns: int | None = None) -> bool:
        """Write one telegram; False when dropped. ``t_ns``: its device time (the
        simulated time it is sent, ns), which a sink with a stamped carriage carries."""
        ...

    def delay_ns(self, n_bytes: int) -> int:
        """Time from the end of a sweep to the moment a telegram of ``n_bytes`` is
        written whole (the scanner's output delay, plus the bytes at the line's baud on
        a serial sink), ns: the player sends each telegram that much after its sweep."""
        ...

    def describe(self) -> str:
        """Where the telegrams can be read."""
        ...

    def close(self) -> None:
        """Release the port / socket."""
        ...
