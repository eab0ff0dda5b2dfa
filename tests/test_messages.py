"""Golden bytes, round trips and typed rejections for protocol.messages."""

from __future__ import annotations

import struct

import msgpack
import numpy as np
import pytest

from protocol import errors
from protocol import messages as m
from tests.message_samples import assert_same, header, sample_messages


def test_every_message_type_has_a_sample() -> None:
    assert set(sample_messages()) == set(m.MESSAGE_TYPES)


@pytest.mark.parametrize("kind", sorted(m.MESSAGE_TYPES))
def test_round_trip(kind: str) -> None:
    msg = sample_messages()[kind]
    data = m.encode(msg)
    back = m.decode(data)
    assert_same(msg, back)
    assert m.decode(data, type(msg)).KIND == kind
    # re-encoding the decoded message gives the same bytes
    assert m.encode(back) == data


def test_golden_bytes_ack() -> None:
    msg = m.Ack(m.Header(stamp_ns=1, seq=2, source="a", valid=True), ok=True, message="x")
    expected = (
        b"\x85"  # fixmap, 5 entries
        b"\xa1v\x01"  # "v": 1
        b"\xa1k\xa3ack"  # "k": "ack"
        b"\xa1h\x94\x01\x02\xa1a\xc3"  # "h": [1, 2, "a", true]
        b"\xa2ok\xc3"  # "ok": true
        b"\xa7message\xa1x"  # "message": "x"
    )
    assert m.encode(msg) == expected
    assert m.decode(expected) == msg


def test_golden_bytes_scan_ranges_are_packed_float32_le() -> None:
    ranges = np.array([1.5, np.nan, 30.25], np.float32)
    msg = m.LaserScan(header(), -1.0, 0.5, 50.0, ranges, np.array([0, 1, 2], np.uint8))
    data = m.encode(msg)
    raw = msgpack.unpackb(data, raw=False)
    assert raw["ranges_m"] == struct.pack("<f", 1.5) + struct.pack("<f", float("nan")) + struct.pack("<f", 30.25)
    assert raw["intensity"] == b"\x00\x01\x02"
    assert raw["v"] == m.SCHEMA_VERSION and raw["k"] == "scan"
    # the bin8 header for the 12-byte range array is in the stream verbatim
    assert b"\xc4\x0c" + raw["ranges_m"] in data


def _mutate(msg_kind: str, **changes: object) -> bytes:
    raw = msgpack.unpackb(m.encode(sample_messages()[msg_kind]), raw=False)
    raw.update(changes)
    return msgpack.packb(raw, use_bin_type=True)


@pytest.mark.parametrize(
    ("data", "error"),
    [
        (b"", errors.DecodeError),
        (b"\xc1", errors.DecodeError),
        (msgpack.packb([1, 2, 3]), errors.SchemaError),
        (_mutate("pose", v=2), errors.VersionError),
        (_mutate("pose", v="1"), errors.VersionError),
        (_mutate("pose", k="nope"), errors.SchemaError),
        (_mutate("pose", extra=1), errors.SchemaError),
        (_mutate("pose", x_m="1.0"), errors.SchemaError),
        (_mutate("pose", x_m=float("nan")), errors.NonFiniteError),
        (_mutate("pose", y_m=float("inf")), errors.NonFiniteError),
        (_mutate("pose", status="sleeping"), errors.SchemaError),
        (_mutate("pose", cov=b"\x00" * 8 * 8), errors.ArraySizeError),
        (_mutate("pose", cov=np.full((3, 3), np.nan).tobytes()), errors.NonFiniteError),
        (_mutate("pose", h=[1, 2, "x"]), errors.SchemaError),
        (_mutate("pose", h=[-1, 2, "x", True]), errors.SchemaError),
        (_mutate("pose", matched=True), errors.SchemaError),
        (_mutate("scan", ranges_m=b"\x00" * 7), errors.ArraySizeError),
        (_mutate("scan", ranges_m=np.array([np.inf] * 361, np.float32).tobytes()), errors.NonFiniteError),
        (_mutate("scan", intensity=b"\x00" * 360), errors.ArraySizeError),
        (_mutate("scan", angle_increment_rad=0.0), errors.SchemaError),
        (_mutate("scan", ranges_m=[1.0, 2.0]), errors.SchemaError),
        (_mutate("landmarks", kind=b"\x00"), errors.ArraySizeError),
        (_mutate("map_query", radius_m=-1.0), errors.SchemaError),
        (_mutate("health", drops={"x": -1}), errors.SchemaError),
        (_mutate("health", rates_in=[1.0]), errors.SchemaError),
    ],
)
def test_rejections_are_typed(data: bytes, error: type[Exception]) -> None:
    with pytest.raises(error):
        m.decode(data)


def test_decode_expect_other_type() -> None:
    with pytest.raises(errors.SchemaError):
        m.decode(m.encode(sample_messages()["pose"]), m.LaserScan)


def test_missing_field_is_named() -> None:
    raw = msgpack.unpackb(m.encode(sample_messages()["odometry"]), raw=False)
    del raw["steer_rad"]
    with pytest.raises(errors.SchemaError, match="steer_rad"):
        m.decode(msgpack.packb(raw, use_bin_type=True))


@pytest.mark.parametrize(
    "bad",
    [
        lambda: m.Pose(header(), 1.0, 2.0, float("nan"), np.eye(3)),
        lambda: m.Pose(header(), 1.0, 2.0, 0.0, np.eye(2)),
        lambda: m.Pose(header(), 1.0, 2.0, 0.0, np.eye(3), status="bad"),
        lambda: m.LaserScan(header(), 0.0, 0.1, 50.0, np.array([np.inf], np.float32), np.zeros(1, np.uint8)),
        lambda: m.LaserScan(header(), 0.0, 0.1, 50.0, np.ones(3, np.float32), np.zeros(2, np.uint8)),
        lambda: m.Odometry(m.Header(-5, 0, "x"), 1.0, 0.0),
        lambda: m.Odometry(header(), "fast", 0.0),  # type: ignore[arg-type]
    ],
)
def test_encode_is_strict(bad: object) -> None:
    with pytest.raises(errors.EncodeError):
        m.encode(bad())  # type: ignore[operator]


def test_decoded_arrays_are_read_only_views() -> None:
    back = m.decode(m.encode(sample_messages()["scan"]), m.LaserScan)
    assert back.ranges_m.dtype == np.float32 and back.ranges_m.shape == (361,)
    with pytest.raises(ValueError):
        back.ranges_m[0] = 1.0
