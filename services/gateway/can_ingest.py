"""CAN ingest core: vehicle frames in, :class:`~protocol.messages.Odometry` out. Pure.

Each received frame goes through :class:`protocol.can.CanParser` (DBC id, DLC,
CRC-8 checksum, rolling counter, validity with hysteresis). A good ``SteeringLvdt``
frame updates the latest steering; a good ``WheelEncoder`` frame emits one
:class:`Odometry` once a steering value is known, so odometry comes at the encoder
frame rate (40 Hz on the ACFR ute) with the encoder frame's time stamps. Raw counts
become m/s and rad through the vehicle profile.

``header.valid`` is True only while both frames are valid under the parser's
hysteresis and the steering value is at most ``steer_max_age_ns`` older than the
encoder frame.

Drop reasons (one count per dropped frame): ``unknown_id``, ``bad_dlc``,
``bad_checksum``, ``stale_counter`` (a repeated or skipped rolling counter),
``bad_frame`` (an extended-id or remote frame, or one cantools cannot decode).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from protocol.can import CanParser, Hysteresis, ParsedFrame
from protocol.errors import (
    ChecksumError,
    CounterError,
    DlcError,
    ProtocolError,
    UnknownFrameError,
)
from protocol.messages import Header, Odometry
from protocol.vehicle import VehicleProfile
from services.gateway.ingest import IngestResult, best_stamp_ns

#: DBC name of the wheel encoder frame.
ENCODER_FRAME = "WheelEncoder"
#: DBC name of the steering LVDT frame.
STEERING_FRAME = "SteeringLvdt"
#: Default largest age of the steering value behind a valid odometry message, ns
#: (10 frame periods at 40 Hz).
STEER_MAX_AGE_NS = 250_000_000
#: Drop reasons this core reports, in the order of the checks.
DROP_REASONS = ("bad_frame", "unknown_id", "bad_dlc", "bad_checksum", "stale_counter")

_REASON_OF: tuple[tuple[type[ProtocolError], str], ...] = (
    (UnknownFrameError, "unknown_id"),
    (DlcError, "bad_dlc"),
    (ChecksumError, "bad_checksum"),
    (CounterError, "stale_counter"),
)


@dataclass(frozen=True)
class _Steering:
    raw_counts: int
    steer_rad: float
    stamp_ns: int


class CanIngest:
    """Turns the vehicle's CAN frames into odometry messages.

    Args:
        profile: vehicle profile (calibration of raw counts).
        dbc_path: DBC file; default the ACFR ute's ``protocol/can/vehicle.dbc``.
        hysteresis: frame validity hysteresis (default :class:`Hysteresis()`).
        steer_max_age_ns: largest steering age for a valid odometry message, ns.
        source: ``header.source`` of the messages.

    Attributes:
        frames_in: frames fed so far.
        frames_ok: frames that passed every check.
        odometry_out: odometry messages produced.
        drops: reason -> cumulative count of dropped frames.
    """

    def __init__(
        self,
        profile: VehicleProfile,
        *,
        dbc_path: str | Path | None = None,
        hysteresis: Hysteresis | None = None,
        steer_max_age_ns: int = STEER_MAX_AGE_NS,
        source: str = "gateway",
    ) -> None:
        if steer_max_age_ns <= 0:
            raise ValueError(f"steer_max_age_ns must be > 0, got {steer_max_age_ns}")
        self.profile = profile
        self.parser = CanParser(dbc_path, counter_hysteresis=hysteresis)
        for name in (ENCODER_FRAME, STEERING_FRAME):
            if name not in self.parser.frame_names():
                raise ValueError(f"the DBC has no {name} frame")
        self.steer_max_age_ns = steer_max_age_ns
        self.source = source
        self._ticks_mask = (1 << profile.ticks_bits) - 1
        self._steering: _Steering | None = None
        self.frames_in = 0
        self.frames_ok = 0
        self.odometry_out = 0
        self.drops: dict[str, int] = dict.fromkeys(DROP_REASONS, 0)

    def frame_ids(self) -> list[int]:
        """Sorted arbitration ids of the vehicle's frames (for kernel filters)."""
        return sorted(self.parser.frame_ids())

    def can_filters(self) -> list[dict[str, int | bool]]:
        """python-can ``can_filters`` passing exactly the vehicle's standard-id frames."""
        return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in self.frame_ids()]

    def valid(self) -> bool:
        """True while both frames are valid under the hysteresis rule."""
        return self.parser.is_valid(ENCODER_FRAME) and self.parser.is_valid(STEERING_FRAME)

    def feed(
        self,
        arbitration_id: int,
        data: bytes | bytearray,
        hw_stamp_ns: int | None,
        rx_stamp_ns: int,
        *,
        is_extended_id: bool = False,
        is_remote_frame: bool = False,
    ) -> IngestResult[Odometry]:
        """Process one received frame.

        Args:
            arbitration_id: CAN id.
            data: payload, 0..64 bytes.
            hw_stamp_ns: interface (hardware or kernel) receive time, ns, or None.
            rx_stamp_ns: host receive time, ns.
            is_extended_id: a 29-bit id frame (never one of the vehicle's).
            is_remote_frame: a remote frame (carries no data).

        Returns:
            zero or one :class:`Odometry`, and the drop (if any) with its error text.
            Never raises for any frame content.
        """
        self.frames_in += 1
        out: IngestResult[Odometry] = IngestResult()
        if is_extended_id or is_remote_frame:
            kind = "extended-id" if is_extended_id else "remote"
            self._drop(out, "bad_frame", f"{kind} frame 0x{arbitration_id:X}")
            return out
        stamp_ns = best_stamp_ns(hw_stamp_ns, rx_stamp_ns)
        try:
            frame = self.parser.parse(arbitration_id, data, stamp_ns)
        except ProtocolError as e:
            reason = next((r for cls, r in _REASON_OF if isinstance(e, cls)), "bad_frame")
            self._drop(out, reason, str(e))
            return out
        self.frames_ok += 1
        if frame.name == STEERING_FRAME:
            raw = frame.values["steer_raw_counts"]
            self._steering = _Steering(raw, self.profile.steer_rad(raw), stamp_ns)
        elif frame.name == ENCODER_FRAME:
            odom = self._odometry(frame, stamp_ns, hw_stamp_ns, rx_stamp_ns)
            if odom is not None:
                out.messages.append(odom)
                self.odometry_out += 1
        return out

    def _drop(self, out: IngestResult[Odometry], reason: str, error: str) -> None:
        self.drops[reason] = self.drops.get(reason, 0) + 1
        out.drop(reason, error)

    def _odometry(
        self, frame: ParsedFrame, stamp_ns: int, hw_stamp_ns: int | None, rx_stamp_ns: int
    ) -> Odometry | None:
        steering = self._steering
        if steering is None:
            return None
        speed_raw = frame.values["speed_raw_counts"]
        fresh = abs(stamp_ns - steering.stamp_ns) <= self.steer_max_age_ns
        return Odometry(
            Header(stamp_ns=stamp_ns, seq=0, source=self.source, valid=self.valid() and fresh),
            wheel_speed_mps=self.profile.wheel_speed_mps(speed_raw),
            steer_rad=steering.steer_rad,
            encoder_ticks=frame.values["encoder_ticks"] & self._ticks_mask,
            speed_raw_counts=speed_raw,
            steer_raw_counts=steering.raw_counts,
            rx_stamp_ns=rx_stamp_ns,
            hw_stamp_ns=hw_stamp_ns,
        )
