"""CAN frame packer: raw signal values to (arbitration id, payload) with counter and checksum.

Pure: no bus access. The simulated vehicle (hw_sim) packs frames with it; the gateway
parses them with :class:`protocol.can.parser.CanParser`.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from protocol.can.checksum import frame_checksum
from protocol.can.dbc import CHECKSUM_SIGNAL, COUNTER_SIGNAL, FrameSpec, load_frames
from protocol.errors import EncodeError


class CanPacker:
    """Packs DBC frames, keeping one rolling counter per frame.

    The first frame of each name gets counter 0, then 1, 2, ... 15, 0, ...

    Args:
        dbc_path: DBC file; default the ACFR ute's ``protocol/can/vehicle.dbc``.
    """

    def __init__(self, dbc_path: str | Path | None = None) -> None:
        self._frames: dict[str, FrameSpec] = {f.name: f for f in load_frames(dbc_path)}
        self._next_counter: dict[str, int] = dict.fromkeys(self._frames, 0)

    def frame(self, frame_name: str) -> FrameSpec:
        """Return the spec of a frame; raise :class:`EncodeError` for an unknown name."""
        try:
            return self._frames[frame_name]
        except KeyError:
            raise EncodeError(f"unknown CAN frame {frame_name!r}") from None

    def pack(
        self, frame_name: str, values: Mapping[str, int], *, counter: int | None = None
    ) -> tuple[int, bytes]:
        """Pack one frame.

        Args:
            frame_name: DBC frame name (``"WheelEncoder"``, ``"SteeringLvdt"``).
            values: every data signal of the frame, as raw integer counts; counter and
                checksum must not be given here.
            counter: override the rolling counter (tests of stale counters); the
                frame's own counter then continues from this value.

        Returns:
            ``(arbitration_id, data)`` with ``len(data) == dlc``.

        Raises:
            EncodeError: unknown frame, missing/extra signal, non-integer value or a
                value outside the signal's range.
        """
        spec = self.frame(frame_name)
        given = set(values)
        expected = set(spec.signals)
        if given != expected:
            missing = sorted(expected - given)
            extra = sorted(given - expected)
            raise EncodeError(f"{frame_name}: missing signals {missing}, unexpected {extra}")
        raw: dict[str, int] = {}
        for name, v in values.items():
            if isinstance(v, bool) or not isinstance(v, int):
                raise EncodeError(f"{frame_name}.{name}: raw value must be int, got {v!r}")
            raw[name] = v
        n = self._next_counter[frame_name] if counter is None else counter
        if not 0 <= n < spec.counter_modulo:
            raise EncodeError(f"{frame_name}: counter {n} outside 0..{spec.counter_modulo - 1}")
        raw[COUNTER_SIGNAL] = n
        raw[CHECKSUM_SIGNAL] = 0
        try:
            data = bytearray(spec.message.encode(raw, scaling=False, strict=True))
        except Exception as e:  # cantools raises EncodeError/ValueError/KeyError variants
            raise EncodeError(f"{frame_name}: {e}") from e
        data[spec.checksum_byte] = frame_checksum(spec.frame_id, data, spec.checksum_byte)
        self._next_counter[frame_name] = (n + 1) % spec.counter_modulo
        return spec.frame_id, bytes(data)

    def encode_wheel_encoder(self, encoder_ticks: int, speed_raw_counts: int) -> tuple[int, bytes]:
        """Pack a ``WheelEncoder`` frame.

        Args:
            encoder_ticks: cumulative tick count, any int; reduced mod 2^16 (so the
                ACFR log's signed ``counts_raw`` can be given as is).
            speed_raw_counts: ticks in the last 25 ms sample, -32768..32767.
        """
        ticks = encoder_ticks & 0xFFFF
        return self.pack(
            "WheelEncoder", {"encoder_ticks": ticks, "speed_raw_counts": speed_raw_counts}
        )

    def encode_steering(self, steer_raw_counts: int) -> tuple[int, bytes]:
        """Pack a ``SteeringLvdt`` frame from raw 12-bit A/D counts."""
        return self.pack("SteeringLvdt", {"steer_raw_counts": steer_raw_counts})
