"""Golden bytes, round trips and typed rejections for protocol.messages."""

from __future__ import annotations

import dataclasses
import re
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


# ---- the generated per-message codecs against the WIRE tables they are built from ----


def _reference_wire(msg: m.Message) -> dict[str, object]:
    """The wire map of ``msg`` built field by field from its WIRE table (the definition)."""
    h = msg.header
    out: dict[str, object] = {"v": m.SCHEMA_VERSION, "k": msg.KIND,
                              "h": [h.stamp_ns, h.seq, h.source, h.valid]}
    for name, codec in type(msg).WIRE.items():
        out[name] = codec.enc(getattr(msg, name))
    return out


@pytest.mark.parametrize("kind", sorted(m.MESSAGE_TYPES))
def test_generated_codecs_write_and_read_what_the_wire_tables_define(kind: str) -> None:
    msg = sample_messages()[kind]
    # byte-identical to the table-driven map in the dataclass's field order: the wire
    # format did not change when the codecs were generated (old readers still decode it)
    assert m.encode(msg) == msgpack.packb(_reference_wire(msg), use_bin_type=True)
    raw = msgpack.unpackb(msgpack.packb(_reference_wire(msg), use_bin_type=True), raw=False)
    back = m.decode(msgpack.packb(raw, use_bin_type=True))
    for name, codec in type(msg).WIRE.items():
        want = codec.dec(raw[name], name)
        got = getattr(back, name)
        if isinstance(want, np.ndarray):
            assert got.dtype == want.dtype and np.array_equal(got, want, equal_nan=True)
        else:
            assert got == want or (got != got and want != want), name


def test_golden_bytes_of_a_whole_scan() -> None:
    msg = m.LaserScan(m.Header(stamp_ns=5, seq=6, source="g", valid=False), angle_min_rad=-1.5,
                      angle_increment_rad=0.25, range_max_m=8.0,
                      ranges_m=np.array([1.0, np.nan], np.float32),
                      intensity=np.array([3, 0], np.uint8), scan_rate_hz=75.0,
                      rx_stamp_ns=7, hw_stamp_ns=None)
    expected = (
        b"\x8b"  # fixmap, 11 entries, in this order
        b"\xa1v\x01" b"\xa1k\xa4scan" b"\xa1h\x94\x05\x06\xa1g\xc2"
        b"\xadangle_min_rad\xcb" + struct.pack(">d", -1.5)
        + b"\xb3angle_increment_rad\xcb" + struct.pack(">d", 0.25)
        + b"\xabrange_max_m\xcb" + struct.pack(">d", 8.0)
        + b"\xa8ranges_m\xc4\x08" + struct.pack("<ff", 1.0, float("nan"))
        + b"\xa9intensity\xc4\x02\x03\x00"
        + b"\xacscan_rate_hz\xcb" + struct.pack(">d", 75.0)
        + b"\xabrx_stamp_ns\x07" + b"\xabhw_stamp_ns\xc0"
    )
    assert m.encode(msg) == expected
    back = m.decode(expected, m.LaserScan)
    assert back.header == msg.header and back.hw_stamp_ns is None and back.rx_stamp_ns == 7
    assert np.array_equal(back.ranges_m, msg.ranges_m, equal_nan=True)


def test_values_off_the_fast_path_are_converted_to_the_same_bytes() -> None:
    """numpy scalars, float64 or list ranges take the codecs' slow path: same wire bytes."""
    base = sample_messages()["scan"]
    assert isinstance(base, m.LaserScan)
    odd = m.LaserScan(
        m.Header(np.uint64(base.header.stamp_ns), np.int32(base.header.seq),  # type: ignore[arg-type]
                 base.header.source, np.bool_(True)),  # type: ignore[arg-type]
        angle_min_rad=np.float64(base.angle_min_rad), angle_increment_rad=base.angle_increment_rad,
        range_max_m=np.int64(50),  # type: ignore[arg-type]
        ranges_m=base.ranges_m.astype(np.float64), intensity=base.intensity.tolist(),  # type: ignore[arg-type]
        scan_rate_hz=base.scan_rate_hz, rx_stamp_ns=np.int64(base.rx_stamp_ns),  # type: ignore[arg-type]
        hw_stamp_ns=None)
    assert m.encode(odd) == m.encode(base)
    back = m.decode(m.encode(odd), m.LaserScan)
    assert type(back.angle_min_rad) is float and type(back.rx_stamp_ns) is int
    assert type(back.header.seq) is int


@pytest.mark.parametrize(
    ("change", "named"),
    [
        ({"angle_min_rad": float("nan")}, "scan.angle_min_rad"),
        ({"ranges_m": np.array([1.0, np.inf] + [1.0] * 359, np.float32)}, "scan.ranges_m"),
        ({"ranges_m": np.array(["a"] * 361)}, "scan.ranges_m"),
        ({"rx_stamp_ns": -1}, "scan.rx_stamp_ns"),
        ({"hw_stamp_ns": 1.5}, "scan.hw_stamp_ns"),
        ({"header": m.Header(-1, 0, "x")}, "scan.header"),
        ({"header": m.Header(0, 2**32, "x")}, "scan.header"),
        ({"intensity": np.zeros(3, np.uint8)}, "scan: arrays differ in length"),
        ({"intensity": 5}, "scan:"),
    ],
)
def test_encode_errors_name_the_field(change: dict[str, object], named: str) -> None:
    base = sample_messages()["scan"]
    bad = dataclasses.replace(base, **change)  # type: ignore[arg-type]
    with pytest.raises(errors.EncodeError, match=re.escape(named)):
        m.encode(bad)
