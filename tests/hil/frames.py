"""Vehicle frames for the HIL suite, and a paced sender that counts at the bus end.

:class:`FrameSource` packs the ute's two frames alternately (encoder, steering) with
:class:`protocol.can.CanPacker`, from a deterministic truth drive quantised by hw_sim's
sensor models, and keeps both the raw values and the truth: what the gateway's
odometry is compared with.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from hw_sim.scenario import EncoderSpec, SteeringSpec
from hw_sim.sensors import encoder_ticks, steering_counts
from protocol.can import CanPacker
from protocol.vehicle import load_profile

#: Drive of the truth: speed 2 to 4.5 m/s and steering -12 to +4 degrees, as in the
#: paper's trial (Fig. 7), varying slowly so every raw count range is exercised.
SPEED_MID_MPS, SPEED_AMP_MPS, SPEED_PERIOD_PAIRS = 3.25, 1.25, 400
STEER_MID_DEG, STEER_AMP_DEG, STEER_PERIOD_PAIRS = -4.0, 8.0, 300
#: Longest drive a source can give, in frame pairs (10 s at 8,000 frames/s).
MAX_PAIRS = 40_000


@dataclass(frozen=True)
class Frame:
    """One packed frame, the raw values it carries, and the truth behind them.

    Attributes:
        arbitration_id: CAN id.
        data: payload (DLC bytes).
        name: DBC frame name.
        values: raw data signals (without counter and checksum).
        pair: index of the 25 ms sample (encoder and steering frame share it).
        speed_mps: true speed of the encoder wheel in that sample, m/s.
        steer_rad: true steering angle in that sample, rad (positive left).
    """

    arbitration_id: int
    data: bytes
    name: str
    values: dict[str, int]
    pair: int
    speed_mps: float
    steer_rad: float


class FrameSource:
    """Deterministic ute frames (encoder then steering per 25 ms sample) from a truth drive.

    The raw counts come from hw_sim's own sensor models (``hw_sim.sensors``) with the
    noise off, so a frame's values are the truth quantised exactly as hw_sim does it.

    Args:
        max_pairs: length of the precomputed drive, in samples.
    """

    def __init__(self, max_pairs: int = MAX_PAIRS) -> None:
        self.profile = load_profile("acfr_ute")
        dt_s = self.profile.sample_period_s
        k = np.arange(max_pairs)
        self.speed_mps = SPEED_MID_MPS + SPEED_AMP_MPS * np.sin(2 * np.pi * k / SPEED_PERIOD_PAIRS)
        self.steer_rad = np.radians(
            STEER_MID_DEG + STEER_AMP_DEG * np.sin(2 * np.pi * k / STEER_PERIOD_PAIRS)
        )
        rng = np.random.default_rng(0)  # unused: both noise models are switched off
        ticks, speed_raw = encoder_ticks(
            self.speed_mps * dt_s, EncoderSpec(speed_noise_mps=0.0), self.profile, dt_s, rng
        )
        steer_raw = steering_counts(self.steer_rad, SteeringSpec(noise_rad=0.0), self.profile, rng)
        self._ticks, self._speed_raw, self._steer_raw = ticks, speed_raw, steer_raw
        self._packer = CanPacker()
        self._i = 0

    def next(self) -> Frame:
        """Pack the next frame (advances that frame's rolling counter)."""
        i = self._i
        self._i += 1
        pair = i // 2
        if pair >= len(self._ticks):
            raise IndexError(f"FrameSource drive has only {len(self._ticks)} samples")
        if i % 2 == 0:
            values = {
                "encoder_ticks": int(self._ticks[pair]) & 0xFFFF,
                "speed_raw_counts": int(self._speed_raw[pair]),
            }
            name = "WheelEncoder"
        else:
            values = {"steer_raw_counts": int(self._steer_raw[pair])}
            name = "SteeringLvdt"
        arbitration_id, data = self._packer.pack(name, values)
        return Frame(
            arbitration_id, data, name, values, pair,
            float(self.speed_mps[pair]), float(self.steer_rad[pair]),
        )  # fmt: skip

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


def send_paced(
    link: Sink, frames: list[tuple[int, bytes]], rate_hz: float, group: int = 1
) -> SendResult:
    """Send ``frames`` on a fixed schedule of ``rate_hz`` frames/s on average.

    Frames go in groups of ``group`` sent back to back, group ``g`` at ``g * group /
    rate_hz`` s: ``group=2`` is the vehicle's pattern (encoder and steering of one
    sample together). When the sender falls behind it sends at once until it is back
    on schedule (no frame is skipped), so the achieved rate says whether it kept up.
    """
    period_s = group / rate_hz
    start = time.perf_counter()
    sent = refused = 0
    for k, (arbitration_id, data) in enumerate(frames):
        if k % group == 0:
            delay_s = start + (k // group) * period_s - time.perf_counter()
            if delay_s > 0.0005:
                time.sleep(delay_s)
        if link.send(arbitration_id, data):
            sent += 1
        else:
            refused += 1
    return SendResult(sent, refused, time.perf_counter() - start)
