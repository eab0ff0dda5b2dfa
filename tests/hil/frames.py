"""Vehicle frames for the HIL suite, and a paced sender that counts at the bus end.

:class:`FrameSource` packs the ute's two frames alternately (encoder, steering) with
:class:`protocol.can.CanPacker`, from a deterministic drive (ticks advancing by the speed
count, steering sweeping the logged range), and keeps the raw values it packed: the
truth the receiver's decoded frames are compared with.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Protocol

from protocol.can import CanPacker

#: Logged range of the ute's steering LVDT, raw counts (data README).
STEER_MIN_COUNTS = 478
STEER_MAX_COUNTS = 3501


@dataclass(frozen=True)
class Frame:
    """One packed frame and the raw values it carries.

    Attributes:
        arbitration_id: CAN id.
        data: payload (DLC bytes).
        name: DBC frame name.
        values: raw data signals (without counter and checksum).
    """

    arbitration_id: int
    data: bytes
    name: str
    values: dict[str, int]


class FrameSource:
    """Endless, deterministic ute frames: encoder then steering, one pair per 25 ms."""

    def __init__(self) -> None:
        self._packer = CanPacker()
        self._i = 0
        self._ticks = 0

    def next(self) -> Frame:
        """Pack the next frame (advances that frame's rolling counter)."""
        i = self._i
        self._i += 1
        pair = i // 2
        if i % 2 == 0:
            speed_raw_counts = 40 + (pair * 7) % 190
            self._ticks = (self._ticks + speed_raw_counts) & 0xFFFF
            values = {"encoder_ticks": self._ticks, "speed_raw_counts": speed_raw_counts}
            name = "WheelEncoder"
        else:
            span = STEER_MAX_COUNTS - STEER_MIN_COUNTS
            values = {"steer_raw_counts": STEER_MIN_COUNTS + (pair * 37) % span}
            name = "SteeringLvdt"
        arbitration_id, data = self._packer.pack(name, values)
        return Frame(arbitration_id, data, name, values)

    def take(self, n: int) -> list[Frame]:
        """Pack the next ``n`` frames."""
        return [self.next() for _ in range(n)]


@dataclass(frozen=True)
class SendResult:
    """What a paced send achieved.

    Attributes:
        sent: frames the link accepted.
        refused: frames the link refused (link down).
        elapsed_s: wall time from the first to the last send, seconds.
    """

    sent: int
    refused: int
    elapsed_s: float

    @property
    def rate_hz(self) -> float:
        """Achieved send rate, frames/s."""
        return self.sent / self.elapsed_s if self.elapsed_s > 0 else float("inf")


class Sink(Protocol):
    """Anything with ``send(arbitration_id, data) -> bool`` (a :class:`CanLink`)."""

    def send(self, arbitration_id: int, data: bytes) -> bool:
        """Put one frame on the bus; False when refused."""
        ...


def send_paced(link: Sink, frames: list[tuple[int, bytes]], rate_hz: float) -> SendResult:
    """Send ``frames`` on a fixed schedule of ``rate_hz`` (frame k at ``k / rate_hz``).

    When the sender falls behind it sends at once until it is back on schedule
    (no frame is skipped), so the achieved rate says whether the machine kept up.
    """
    period_s = 1.0 / rate_hz
    start = time.perf_counter()
    sent = refused = 0
    for k, (arbitration_id, data) in enumerate(frames):
        delay_s = start + k * period_s - time.perf_counter()
        if delay_s > 0.0005:
            time.sleep(delay_s)
        if link.send(arbitration_id, data):
            sent += 1
        else:
            refused += 1
    return SendResult(sent, refused, time.perf_counter() - start)
