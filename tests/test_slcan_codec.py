"""The slcan line codec (protocol/can/slcan.py): golden lines, round trips, bad lines."""

from __future__ import annotations

import contextlib

import pytest
from hypothesis import given
from hypothesis import strategies as st

from protocol.can.slcan import SlcanFrame, decode_frame, encode_frame


def test_golden_lines() -> None:
    assert encode_frame(0x110, bytes([1, 2, 0xAB])) == b"t1103" b"0102AB\r"
    # 61,234 ms wraps to 1,234 = 0x04D2
    assert encode_frame(0x110, b"\x01", timestamp_ms=61_234) == b"t1101" b"01" b"04D2\r"
    assert encode_frame(0x1ABCDEF, b"", extended=True) == b"T01ABCDEF0\r"
    assert decode_frame(b"t1103" b"0102AB\r") == SlcanFrame(0x110, bytes([1, 2, 0xAB]))
    assert decode_frame("t1101" "01" "EA5F") == SlcanFrame(0x110, b"\x01", timestamp_ms=0xEA5F)
    assert decode_frame(b"r1208\r") == SlcanFrame(0x120, b"", remote=True)
    assert decode_frame(b"r1208" b"0010\r") == SlcanFrame(0x120, b"", remote=True, timestamp_ms=16)


@given(st.integers(0, 0x7FF), st.binary(max_size=8), st.none() | st.integers(0, 59_999),
       st.booleans())
def test_round_trip(fid: int, data: bytes, ts: int | None, extended: bool) -> None:
    f = decode_frame(encode_frame(fid, data, extended=extended, timestamp_ms=ts))
    assert (f.arbitration_id, f.data, f.extended, f.timestamp_ms) == (fid, data, extended, ts)


@pytest.mark.parametrize("line", [b"", b"z\r", b"t11", b"t1109" b"00\r", b"t1102" b"0102A\r",
                                  b"t1102" b"01 2\r", b"t1102" b"0102ABC\r", b"tXYZ0\r"])
def test_bad_lines_raise_value_error(line: bytes) -> None:
    with pytest.raises(ValueError):
        decode_frame(line)


@given(st.binary(max_size=40))
def test_any_bytes_decode_or_raise_value_error(raw: bytes) -> None:
    with contextlib.suppress(ValueError):  # UnicodeDecodeError is a ValueError
        decode_frame(raw)
