"""What the ingest cores return, and the time-stamp rule they share."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Generic, TypeVar

T = TypeVar("T")


def best_stamp_ns(hw_stamp_ns: int | None, rx_stamp_ns: int) -> int:
    """Return the best available time of a measurement, ns.

    The hardware (or kernel) timestamp when the interface gives one, else the host
    receive time.
    """
    return rx_stamp_ns if hw_stamp_ns is None else hw_stamp_ns


@dataclass
class IngestResult(Generic[T]):
    """Outcome of feeding one input (a CAN frame, a byte chunk, a datagram) to a core.

    Attributes:
        messages: messages produced, in input order (often zero or one).
        drops: reason -> number of inputs dropped for it by this call.
        last_error: text of the last error met in this call, "" if none.
    """

    messages: list[T] = field(default_factory=list)
    drops: dict[str, int] = field(default_factory=dict)
    last_error: str = ""

    def drop(self, reason: str, error: str, n: int = 1) -> None:
        """Record ``n`` drops for ``reason`` with the error text ``error``."""
        if n <= 0:
            return
        self.drops[reason] = self.drops.get(reason, 0) + n
        self.last_error = error
