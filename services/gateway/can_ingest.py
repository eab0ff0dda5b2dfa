"""CAN ingest core: vehicle frames in, :class:`~protocol.messages.Odometry` out. Pure.

Each received frame goes through :class:`protocol.can.CanParser` (DBC id, DLC,
CRC-8 checksum, rolling counter, validity with hysteresis). Every good ``WheelEncoder``
frame gives one :class:`Odometry` (so odometry comes at the encoder frame rate, 40 Hz
on the ACFR ute) with the encoder frame's time stamps, and the steering of the same
logger sample: the vehicle sends both frames of a sample back to back, in either
order. The pairing rule:

- a steering frame received since the last pairing and at most ``pair_window_ns``
  from the encoder frame belongs to its sample: the odometry is emitted at once;
- otherwise the encoder frame waits for the next steering frame (emitted when it comes
  within ``pair_window_ns``); if the next encoder frame comes first, the waiting one is
  emitted with the latest steering (one sample old).

No odometry is emitted before the first steering value. Raw counts become m/s and rad
through the vehicle profile.

``header.valid`` is True only while both frames are valid under the parser's
hysteresis and the steering value is at most ``steer_max_age_ns`` older than the
encoder frame.

Drop reasons (one count per dropped frame): ``unknown_id``, ``bad_dlc``,
``bad_checksum``, ``stale_counter`` (the rolling counter repeated: an old frame),
``bad_frame`` (an extended-id or remote frame, or one cantools cannot decode). A
counter that skipped ahead means frames were lost on the bus before an intact one: the
frame is used, the gap is reported as ``lost_frames`` (one per missing frame), and the
parser's hysteresis counts it as a bad frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from protocol.can import CanParser, Hysteresis, ParsedFrame
from protocol.can.dbc import CHECKSUM_SIGNAL, COUNTER_SIGNAL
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
#: Default largest time between the encoder and steering frames of one sample, ns
#: (less than half the 25 ms frame period).
PAIR_WINDOW_NS = 10_000_000
#: Drop reasons this core reports, in the order of the checks.
DROP_REASONS = ("bad_frame", "unknown_id", "bad_dlc", "bad_checksum", "stale_counter")

_REASON_OF: tuple[tuple[type[ProtocolError], str], ...] = (
    (UnknownFrameError, "unknown_id"),
    (DlcError, "bad_dlc"),
    (ChecksumError, "bad_checksum"),
)


@dataclass(frozen=True)
class _Steering:
    raw_counts: int
    steer_rad: float
    stamp_ns: int


@dataclass(frozen=True)
class _Encoder:
    ticks: int
    speed_raw: int
    stamp_ns: int
    hw_stamp_ns: int | None
    rx_stamp_ns: int


class CanIngest:
    """Turns the vehicle's CAN frames into odometry messages.

    Args:
        profile: vehicle profile (calibration of raw counts).
        dbc_path: DBC file; default the ACFR ute's ``protocol/can/vehicle.dbc``.
        hysteresis: frame validity hysteresis (default :class:`Hysteresis()`).
        steer_max_age_ns: largest steering age for a valid odometry message, ns.
        pair_window_ns: largest time between the two frames of one sample, ns.
        source: ``header.source`` of the messages.

    Attributes:
        frames_in: frames fed so far.
        frames_ok: frames that passed every check.
        odometry_out: odometry messages produced.
        lost_frames: frames missing on the bus, from counter gaps.
        drops: reason -> cumulative count of dropped frames.
    """

    def __init__(
        self,
        profile: VehicleProfile,
        *,
        dbc_path: str | Path | None = None,
        hysteresis: Hysteresis | None = None,
        steer_max_age_ns: int = STEER_MAX_AGE_NS,
        pair_window_ns: int = PAIR_WINDOW_NS,
        source: str = "gateway",
    ) -> None:
        if steer_max_age_ns <= 0:
            raise ValueError(f"steer_max_age_ns must be > 0, got {steer_max_age_ns}")
        if pair_window_ns < 0:
            raise ValueError(f"pair_window_ns must be >= 0, got {pair_window_ns}")
        self.pair_window_ns = pair_window_ns
        self.profile = profile
        self.parser = CanParser(dbc_path, counter_hysteresis=hysteresis)
        for name in (ENCODER_FRAME, STEERING_FRAME):
            if name not in self.parser.frame_names():
                raise ValueError(f"the DBC has no {name} frame")
        self.steer_max_age_ns = steer_max_age_ns
        self.source = source
        self._ticks_mask = (1 << profile.ticks_bits) - 1
        self._specs = {self.parser.frame(n).frame_id: self.parser.frame(n)
                       for n in self.parser.frame_names()}
        self._last_counter: dict[str, int] = {}
        self.lost_frames = 0
        self._steering: _Steering | None = None
        self._steering_unpaired = False
        self._pending: _Encoder | None = None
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
        except CounterError as e:
            skipped = self._skipped_frame(arbitration_id, data)
            if skipped is None:
                self._drop(out, "stale_counter", str(e))
                return out
            frame, lost = skipped
            self.lost_frames += lost
            out.drop("lost_frames", f"{e}: {lost} frame(s) lost before this one", lost)
        except ProtocolError as e:
            reason = next((r for cls, r in _REASON_OF if isinstance(e, cls)), "bad_frame")
            self._drop(out, reason, str(e))
            return out
        self._last_counter[frame.name] = frame.counter
        self.frames_ok += 1
        if frame.name == STEERING_FRAME:
            raw = frame.values["steer_raw_counts"]
            self._steering = _Steering(raw, self.profile.steer_rad(raw), stamp_ns)
            self._steering_unpaired = True
            pending = self._pending
            if pending is not None and abs(stamp_ns - pending.stamp_ns) <= self.pair_window_ns:
                self._pending = None
                self._steering_unpaired = False
                self._emit(out, pending)
        elif frame.name == ENCODER_FRAME:
            enc = self._encoder(frame, stamp_ns, hw_stamp_ns, rx_stamp_ns)
            if self._pending is not None:  # its steering never came: use the latest
                self._emit(out, self._pending)
                self._pending = None
            steering = self._steering
            if (steering is not None and self._steering_unpaired
                    and abs(stamp_ns - steering.stamp_ns) <= self.pair_window_ns):
                self._steering_unpaired = False
                self._emit(out, enc)
            else:
                self._pending = enc
        return out

    def _skipped_frame(
        self, arbitration_id: int, data: bytes | bytearray
    ) -> tuple[ParsedFrame, int] | None:
        """After a CounterError: the frame and the number of frames lost before it when
        its counter skipped ahead; None when it repeated (a stale frame).

        The parser checked DLC and checksum before the counter, so a frame whose
        counter skipped is intact: frames were lost on the bus before it.
        """
        spec = self._specs[arbitration_id]
        try:
            raw = spec.message.decode(bytes(data), decode_choices=False, scaling=False)
        except Exception:  # noqa: BLE001 - cannot happen after a good DLC and checksum
            return None
        counter = int(raw[COUNTER_SIGNAL])
        last = self._last_counter.get(spec.name)
        if last is None or counter == last:
            return None
        lost = (counter - last - 1) % spec.counter_modulo
        values = {k: int(v) for k, v in raw.items() if k not in (COUNTER_SIGNAL, CHECKSUM_SIGNAL)}
        return ParsedFrame(spec.name, values, counter), lost

    def flush(self) -> IngestResult[Odometry]:
        """Emit a waiting encoder sample with the latest steering (e.g. at shutdown)."""
        out: IngestResult[Odometry] = IngestResult()
        if self._pending is not None:
            self._emit(out, self._pending)
            self._pending = None
        return out

    def _encoder(
        self, frame: ParsedFrame, stamp_ns: int, hw_stamp_ns: int | None, rx_stamp_ns: int
    ) -> _Encoder:
        return _Encoder(
            ticks=frame.values["encoder_ticks"] & self._ticks_mask,
            speed_raw=frame.values["speed_raw_counts"],
            stamp_ns=stamp_ns,
            hw_stamp_ns=hw_stamp_ns,
            rx_stamp_ns=rx_stamp_ns,
        )

    def _emit(self, out: IngestResult[Odometry], enc: _Encoder) -> None:
        steering = self._steering
        if steering is None:
            return  # no steering value yet: nothing to publish
        fresh = abs(enc.stamp_ns - steering.stamp_ns) <= self.steer_max_age_ns
        out.messages.append(Odometry(
            Header(stamp_ns=enc.stamp_ns, seq=0, source=self.source,
                   valid=self.valid() and fresh),
            wheel_speed_mps=self.profile.wheel_speed_mps(enc.speed_raw),
            steer_rad=steering.steer_rad,
            encoder_ticks=enc.ticks,
            speed_raw_counts=enc.speed_raw,
            steer_raw_counts=steering.raw_counts,
            rx_stamp_ns=enc.rx_stamp_ns,
            hw_stamp_ns=enc.hw_stamp_ns,
        ))
        self.odometry_out += 1

    def _drop(self, out: IngestResult[Odometry], reason: str, error: str) -> None:
        self.drops[reason] = self.drops.get(reason, 0) + 1
        out.drop(reason, error)
