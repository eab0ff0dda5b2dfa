"""CAN frame parser: verifies DLC, checksum and rolling counter, decodes raw signals.

Pure: no bus access and no clock (a receive stamp may be passed in). Validity per frame
follows opendbc's ``MessageState`` idea with explicit hysteresis: a frame becomes valid
after ``valid_after`` consecutive good frames and invalid after ``invalid_after``
consecutive bad ones (bad DLC, checksum or counter).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from protocol.can.checksum import frame_checksum
from protocol.can.dbc import CHECKSUM_SIGNAL, COUNTER_SIGNAL, FrameSpec, load_frames
from protocol.errors import (
    ChecksumError,
    CounterError,
    DecodeError,
    DlcError,
    UnknownFrameError,
)


def ticks_delta(new_ticks: int, old_ticks: int, *, bits: int = 16) -> int:
    """Return the signed difference ``new - old`` of a wrapping ``bits``-bit counter.

    The result lies in ``[-2**(bits-1), 2**(bits-1))``; e.g. ``ticks_delta(0, 65535)``
    is 1.
    """
    span = 1 << bits
    half = span >> 1
    return ((new_ticks - old_ticks + half) % span) - half


@dataclass(frozen=True)
class Hysteresis:
    """Consecutive frame counts that flip a frame's validity.

    Attributes:
        valid_after: good frames in a row before an invalid frame becomes valid (>= 1).
        invalid_after: bad frames in a row before a valid frame becomes invalid (>= 1).
    """

    valid_after: int = 3
    invalid_after: int = 2

    def __post_init__(self) -> None:
        if self.valid_after < 1 or self.invalid_after < 1:
            raise ValueError("hysteresis counts must be >= 1")


@dataclass(frozen=True)
class ParsedFrame:
    """One verified frame.

    Attributes:
        name: DBC frame name.
        values: raw data signals (integer counts), without counter and checksum.
        counter: the frame's rolling counter (0..15).
    """

    name: str
    values: dict[str, int]
    counter: int


@dataclass
class CanParserStats:
    """Counts of parsed frames and of errors by kind since the parser was made."""

    frames_ok: int = 0
    unknown_id: int = 0
    dlc_errors: int = 0
    checksum_errors: int = 0
    counter_errors: int = 0

    def errors_by_kind(self) -> dict[str, int]:
        """Return error counts keyed ``unknown_id``, ``dlc``, ``checksum``, ``counter``."""
        return {
            "unknown_id": self.unknown_id,
            "dlc": self.dlc_errors,
            "checksum": self.checksum_errors,
            "counter": self.counter_errors,
        }


@dataclass
class _FrameState:
    last_counter: int | None = None
    good_streak: int = 0
    bad_streak: int = 0
    valid: bool = False
    last_good_stamp_ns: int | None = None
    counts: dict[str, int] = field(default_factory=dict)


class CanParser:
    """Parses and checks the frames of one vehicle DBC.

    Args:
        dbc_path: DBC file; default the ACFR ute's.
        counter_hysteresis: when a frame's validity flips (see :class:`Hysteresis`).

    The first frame of each name sets its counter; each later frame must carry
    ``(last + 1) % 16``. A repeated or skipped counter raises :class:`CounterError` and
    re-synchronises on the received value, so one lost frame costs one error.
    """

    def __init__(
        self,
        dbc_path: str | Path | None = None,
        *,
        counter_hysteresis: Hysteresis | None = None,
    ) -> None:
        frames = load_frames(dbc_path)
        self._by_id: dict[int, FrameSpec] = {f.frame_id: f for f in frames}
        self._by_name: dict[str, FrameSpec] = {f.name: f for f in frames}
        self._state: dict[str, _FrameState] = {f.name: _FrameState() for f in frames}
        self.hysteresis = counter_hysteresis if counter_hysteresis is not None else Hysteresis()
        self.stats = CanParserStats()

    def frame_ids(self) -> set[int]:
        """Return the arbitration ids of the vehicle's frames (for kernel filters)."""
        return set(self._by_id)

    def frame_names(self) -> set[str]:
        """Return the DBC frame names."""
        return set(self._by_name)

    def frame(self, frame_name: str) -> FrameSpec:
        """Return the spec of a frame (KeyError for an unknown name)."""
        return self._by_name[frame_name]

    def is_valid(self, frame_name: str) -> bool:
        """Return True while the frame is valid under the hysteresis rule."""
        return self._state[frame_name].valid

    def last_good_stamp_ns(self, frame_name: str) -> int | None:
        """Return the ``stamp_ns`` passed with the frame's last good parse, if any."""
        return self._state[frame_name].last_good_stamp_ns

    def _bad(self, state: _FrameState) -> None:
        state.good_streak = 0
        state.bad_streak += 1
        if state.bad_streak >= self.hysteresis.invalid_after:
            state.valid = False

    def _good(self, state: _FrameState, stamp_ns: int | None) -> None:
        state.bad_streak = 0
        state.good_streak += 1
        if state.good_streak >= self.hysteresis.valid_after:
            state.valid = True
        if stamp_ns is not None:
            state.last_good_stamp_ns = stamp_ns

    def parse(
        self,
        arbitration_id: int,
        data: bytes | bytearray | memoryview,
        stamp_ns: int | None = None,
    ) -> ParsedFrame:
        """Verify and decode one frame.

        Args:
            arbitration_id: CAN id of the received frame.
            data: payload bytes.
            stamp_ns: optional receive stamp, kept for :meth:`last_good_stamp_ns`.

        Raises:
            UnknownFrameError: the id is not in the DBC.
            DlcError: ``len(data)`` differs from the DBC length.
            ChecksumError: the checksum byte does not match.
            CounterError: the counter repeated or skipped values.
        """
        spec = self._by_id.get(arbitration_id)
        if spec is None:
            self.stats.unknown_id += 1
            raise UnknownFrameError(f"unknown CAN id 0x{arbitration_id:X}")
        state = self._state[spec.name]
        if len(data) != spec.dlc:
            self.stats.dlc_errors += 1
            self._bad(state)
            raise DlcError(f"{spec.name}: DLC {len(data)}, expected {spec.dlc}")
        expected_sum = frame_checksum(spec.frame_id, data, spec.checksum_byte)
        if data[spec.checksum_byte] != expected_sum:
            self.stats.checksum_errors += 1
            self._bad(state)
            raise ChecksumError(
                f"{spec.name}: checksum 0x{data[spec.checksum_byte]:02X}, "
                f"expected 0x{expected_sum:02X}"
            )
        try:
            raw = spec.message.decode(bytes(data), decode_choices=False, scaling=False)
        except Exception as e:  # cantools decode of a right-sized frame; defensive
            self.stats.dlc_errors += 1
            self._bad(state)
            raise DecodeError(f"{spec.name}: {e}") from e
        counter = int(raw[COUNTER_SIGNAL])
        last = state.last_counter
        state.last_counter = counter
        if last is not None and counter != (last + 1) % spec.counter_modulo:
            self.stats.counter_errors += 1
            self._bad(state)
            kind = "repeated" if counter == last else "skipped"
            raise CounterError(f"{spec.name}: counter {counter} after {last} ({kind})")
        self.stats.frames_ok += 1
        self._good(state, stamp_ns)
        values = {
            k: int(v) for k, v in raw.items() if k not in (COUNTER_SIGNAL, CHECKSUM_SIGNAL)
        }
        return ParsedFrame(name=spec.name, values=values, counter=counter)
