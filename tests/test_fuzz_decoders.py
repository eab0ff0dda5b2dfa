"""Bad input for every decoder: random bytes and mutated valid inputs.

The only allowed outcomes are a valid result or a typed :class:`ProtocolError`; any other
exception (or a hang, caught by pytest-timeout) fails. Decoders covered: CAN frames
(``CanParser.parse``), LMS telegrams (``decode_telegram``), LMS byte streams
(``LmsStreamParser.feed``) and msgpack messages (``protocol.messages.decode``).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocol import messages as m
from protocol.can import STEERING_LVDT_ID, WHEEL_ENCODER_ID, CanPacker, CanParser, ParsedFrame
from protocol.errors import ChecksumError, ProtocolError
from protocol.lms import (
    MAX_TELEGRAM_BYTES,
    LmsStreamParser,
    LmsTelegram,
    crc16,
    decode_telegram,
    encode_measured_values,
)

FUZZ = settings(max_examples=150, deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def _outcome(fn: Callable[[], Any], ok_type: type | tuple[type, ...]) -> Any:
    """Run ``fn``; return its result (checked type) or the ProtocolError it raised."""
    try:
        result = fn()
    except ProtocolError as e:
        return e
    assert isinstance(result, ok_type), type(result)
    return result


@st.composite
def mutated(draw: st.DrawFn, data: bytes) -> bytes:
    """Apply 1-4 random edits (bit flip, byte set, insert, delete, truncate, extend)."""
    buf = bytearray(data)
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["flip", "set", "insert", "delete", "truncate", "extend"]))
        if op in ("flip", "set", "delete") and not buf:
            op = "insert"
        if op == "flip":
            i = draw(st.integers(0, len(buf) - 1))
            buf[i] ^= 1 << draw(st.integers(0, 7))
        elif op == "set":
            buf[draw(st.integers(0, len(buf) - 1))] = draw(st.integers(0, 255))
        elif op == "insert":
            buf.insert(draw(st.integers(0, len(buf))), draw(st.integers(0, 255)))
        elif op == "delete":
            del buf[draw(st.integers(0, len(buf) - 1))]
        elif op == "truncate":
            del buf[draw(st.integers(0, len(buf))):]
        else:
            buf += draw(st.binary(max_size=20))
    return bytes(buf)


# ---------------------------------------------------------------- CAN

can_ids = st.one_of(st.sampled_from([WHEEL_ENCODER_ID, STEERING_LVDT_ID]),
                    st.integers(0, 0x7FF), st.integers(0x800, 0x1FFFFFFF))


@FUZZ
@given(frames=st.lists(st.tuples(can_ids, st.binary(max_size=16)), min_size=1, max_size=20))
def test_can_parser_random_frames(frames: list[tuple[int, bytes]]) -> None:
    parser = CanParser()
    for fid, data in frames:
        _outcome(functools.partial(parser.parse, fid, data), ParsedFrame)
    assert parser.stats.frames_ok + sum(parser.stats.errors_by_kind().values()) == len(frames)


@st.composite
def valid_can_frame(draw: st.DrawFn) -> tuple[int, bytes]:
    packer = CanPacker()
    if draw(st.booleans()):
        return packer.pack("WheelEncoder", {
            "encoder_ticks": draw(st.integers(0, 0xFFFF)),
            "speed_raw_counts": draw(st.integers(-0x8000, 0x7FFF)),
        }, counter=draw(st.integers(0, 15)))
    return packer.pack("SteeringLvdt", {"steer_raw_counts": draw(st.integers(0, 4095))},
                       counter=draw(st.integers(0, 15)))


@FUZZ
@given(frame=valid_can_frame(), data=st.data())
def test_can_parser_mutated_frames(frame: tuple[int, bytes], data: st.DataObject) -> None:
    fid, good = frame
    assert isinstance(CanParser().parse(fid, good), ParsedFrame)
    bad = data.draw(mutated(good))
    new_id = data.draw(st.one_of(st.just(fid), can_ids))
    _outcome(lambda: CanParser().parse(new_id, bad), ParsedFrame)


@FUZZ
@given(frame=valid_can_frame(), bit=st.integers(0, 63))
def test_can_single_bit_flip_always_caught(frame: tuple[int, bytes], bit: int) -> None:
    fid, good = frame
    bad = bytearray(good)
    bad[bit // 8] ^= 1 << (bit % 8)
    with pytest.raises(ChecksumError):
        CanParser().parse(fid, bytes(bad))


# ---------------------------------------------------------------- LMS telegrams

words_st = st.lists(st.integers(0, 0xFFFF), max_size=60).map(
    lambda w: np.array(w, dtype=np.uint16))


@st.composite
def valid_telegram(draw: st.DrawFn) -> bytes:
    return encode_measured_values(
        draw(words_st), address=draw(st.integers(0, 255)), status=draw(st.integers(0, 255)),
        unit_mm=draw(st.booleans()), partial_scan=draw(st.booleans()),
        partial_scan_index=draw(st.integers(0, 3)))


@st.composite
def crc_valid_junk(draw: st.DrawFn) -> bytes:
    """STX, random address/LEN/command/body, and a correct CRC: reaches the body checks."""
    body = draw(st.binary(min_size=2, max_size=40))
    length = draw(st.one_of(st.just(len(body)), st.integers(0, 0xFFFF)))
    head = bytes([0x02, draw(st.integers(0, 255)), length & 0xFF, length >> 8])
    if draw(st.booleans()):
        body = bytes([0xB0]) + body[1:]
    c = crc16(head + body)
    return head + body + bytes([c & 0xFF, c >> 8])


@FUZZ
@given(data=st.one_of(st.binary(max_size=900), crc_valid_junk()))
def test_decode_telegram_random(data: bytes) -> None:
    _outcome(lambda: decode_telegram(data), LmsTelegram)


@FUZZ
@given(good=valid_telegram(), data=st.data())
def test_decode_telegram_mutated(good: bytes, data: st.DataObject) -> None:
    tel = decode_telegram(good)
    assert encode_measured_values(
        tel.words, address=tel.address, status=tel.status, unit_mm=tel.unit == 1,
        partial_scan=tel.partial_scan, partial_scan_index=tel.partial_scan_index) == good
    bad = data.draw(mutated(good))
    _outcome(lambda: decode_telegram(bad), LmsTelegram)


# ---------------------------------------------------------------- LMS streams

@st.composite
def stream_pieces(draw: st.DrawFn) -> list[tuple[str, bytes]]:
    kinds = st.sampled_from(["good", "garbage", "mutated", "junk"])
    out: list[tuple[str, bytes]] = []
    for kind in draw(st.lists(kinds, max_size=12)):
        if kind == "good":
            out.append((kind, draw(valid_telegram())))
        elif kind == "garbage":
            out.append((kind, draw(st.binary(max_size=300))))
        elif kind == "mutated":
            out.append((kind, draw(mutated(draw(valid_telegram())))))
        else:
            out.append((kind, draw(crc_valid_junk())))
    return out


@settings(FUZZ, derandomize=True)
@given(pieces=stream_pieces(), cuts=st.lists(st.integers(0, 5000), max_size=12))
def test_stream_parser_never_raises_and_is_chunking_independent(
    pieces: list[tuple[str, bytes]], cuts: list[int]
) -> None:
    stream = b"".join(p for _, p in pieces)
    whole = LmsStreamParser(require_host_bit=False)
    out_whole = whole.feed(stream)
    chunked = LmsStreamParser(require_host_bit=False)
    out_chunked: list[LmsTelegram] = []
    prev = 0
    for c in sorted({min(c, len(stream)) for c in cuts}) + [len(stream)]:
        out_chunked += chunked.feed(stream[prev:c])
        prev = c
        assert chunked.pending_bytes < MAX_TELEGRAM_BYTES
    assert [t.words.tolist() for t in out_whole] == [t.words.tolist() for t in out_chunked]
    assert whole.stats == chunked.stats
    s = whole.stats
    assert s.telegram_bytes + s.other_bytes + s.garbage_bytes + whole.pending_bytes == len(stream)
    # every intact telegram is delivered, in order, once enough later bytes have come to
    # settle any false candidate in front of it (a false candidate cannot swallow it
    # unless it passes a CRC-16 by chance; the examples are derandomised)
    out_whole += whole.feed(bytes(MAX_TELEGRAM_BYTES))
    assert whole.pending_bytes == 0
    delivered = iter(t.words.tolist() for t in out_whole)
    intact = [decode_telegram(p).words.tolist() for k, p in pieces if k == "good"]
    assert all(w in delivered for w in intact)


@FUZZ
@given(chunks=st.lists(st.binary(max_size=2000), max_size=10))
def test_stream_parser_random_chunks(chunks: list[bytes]) -> None:
    p = LmsStreamParser()
    for c in chunks:
        for tel in p.feed(c):
            assert isinstance(tel, LmsTelegram)
        assert p.pending_bytes < MAX_TELEGRAM_BYTES
    assert p.stats.bytes_in == sum(map(len, chunks))


# ---------------------------------------------------------------- msgpack messages


def _h() -> m.Header:
    return m.Header(stamp_ns=123_456_789, seq=7, source="fuzz", valid=True)


def _landmarks(n: int) -> m.Landmarks:
    f = np.linspace(0.5, 5.0, n, dtype=np.float32)
    return m.Landmarks(
        _h(), scan_seq=3, x_m=f, y_m=-f, range_m=f, bearing_rad=f / 10,
        cov_xy=np.tile(np.eye(2, dtype=np.float32) * 0.01, (n, 1, 1)), sigma=f, kappa=f,
        segment_id=np.arange(n, dtype=np.int32), persistence=np.ones(n, np.int32),
        kind=np.zeros(n, np.uint8), processing_s=0.002, scan_rx_stamp_ns=5)


SAMPLES: dict[str, Callable[[], m.Message]] = {
    "odometry": lambda: m.Odometry(_h(), wheel_speed_mps=1.5, steer_rad=-0.1,
                                   encoder_ticks=65535, speed_raw_counts=-3,
                                   steer_raw_counts=2022, rx_stamp_ns=9, hw_stamp_ns=None),
    "scan": lambda: m.LaserScan(
        _h(), angle_min_rad=-np.pi / 2, angle_increment_rad=np.pi / 360, range_max_m=80.0,
        ranges_m=np.where(np.arange(361) % 5 == 0, np.nan, 3.0).astype(np.float32),
        intensity=(np.arange(361) % 3).astype(np.uint8), scan_rate_hz=4.67,
        rx_stamp_ns=11, hw_stamp_ns=12),
    "landmarks": lambda: _landmarks(4),
    "scale_space": lambda: m.ScaleSpace(
        _h(), scan_seq=1, segment_id=np.zeros(5, np.int32),
        s=np.arange(5, dtype=np.float32), sigma=np.ones(5, np.float32),
        kappa=np.ones(5, np.float32)),
    "pose": lambda: m.Pose(_h(), x_m=1.0, y_m=2.0, phi_rad=0.3, cov=np.eye(3) * 0.1,
                           status="tracking", updated=True, nis=float("nan"), matched=2,
                           rejected=1, input_rx_stamp_ns=4),
    "ground_truth": lambda: m.GroundTruth(_h(), x_m=1.0, y_m=2.0, phi_rad=float("nan"),
                                          sigma_m=0.01),
    "health": lambda: m.Health(_h(), service="gateway", instance="g1", status="ok",
                               uptime_s=3.5, rates_in={"can": 40.0}, rates_out={"odom": 40.0},
                               counts={"frames": 10}, drops={"checksum": 1},
                               metrics={"lat": float("nan")}, last_error="none"),
    "map_query": lambda: m.MapQuery(_h(), centre_x_m=1.0, centre_y_m=2.0, radius_m=30.0,
                                    whole=False),
    "map_reply": lambda: m.MapReply(
        _h(), map_version=2, ids=np.arange(3, dtype=np.int64), x_m=np.ones(3),
        y_m=np.zeros(3), cov_xy=np.tile(np.eye(2), (3, 1, 1)), kind=np.ones(3, np.uint8),
        sightings=np.full(3, 4, np.int32), exist_prob=np.full(3, 0.5, np.float32)),
    "landmark_offer": lambda: m.LandmarkOffer(
        _h(), session="s1", map_version=2, track_ids=np.arange(3, dtype=np.int64),
        x_m=np.ones(3), y_m=np.zeros(3), cov_xy=np.tile(np.eye(2), (3, 1, 1)),
        kind=np.ones(3, np.uint8), sightings=np.full(3, 4, np.int32),
        passes=np.full(3, 1, np.int32), first_seen_ns=np.zeros(3, np.uint64),
        last_seen_ns=np.ones(3, np.uint64)),
    "set_pose": lambda: m.SetPose(_h(), x_m=0.0, y_m=0.0, phi_rad=1.0, cov=np.eye(3)),
    "ack": lambda: m.Ack(_h(), ok=True, message="done"),
}


def _sample(kind: str) -> m.Message:
    if kind not in SAMPLES:
        pytest.fail(f"add a sample of message kind {kind!r} to SAMPLES")
    return SAMPLES[kind]()


def test_every_message_kind_has_a_valid_sample() -> None:
    assert set(SAMPLES) >= set(m.MESSAGE_TYPES), set(m.MESSAGE_TYPES) - set(SAMPLES)
    for kind, cls in m.MESSAGE_TYPES.items():
        msg = _sample(kind)
        assert type(m.decode(m.encode(msg))) is cls


kinds = st.sampled_from(sorted(m.MESSAGE_TYPES))
wire_values = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(-(2**63), 2**64 - 1), st.floats(),
              st.text(max_size=8), st.binary(max_size=40)),
    lambda children: st.one_of(st.lists(children, max_size=4),
                               st.dictionaries(st.text(max_size=4), children, max_size=4)),
    max_leaves=8)


@FUZZ
@given(data=st.binary(max_size=600))
def test_message_decode_random_bytes(data: bytes) -> None:
    _outcome(lambda: m.decode(data), m.Message)


@FUZZ
@given(kind=kinds, data=st.data())
def test_message_decode_mutated_bytes(kind: str, data: st.DataObject) -> None:
    good = m.encode(_sample(kind))
    bad = data.draw(mutated(good))
    _outcome(lambda: m.decode(bad), m.Message)


@FUZZ
@given(kind=kinds, data=st.data(), value=wire_values)
def test_message_decode_mutated_fields(kind: str, data: st.DataObject, value: Any) -> None:
    obj = msgpack.unpackb(m.encode(_sample(kind)), raw=False)
    key = data.draw(st.sampled_from([*sorted(obj), "unexpected"]))
    op = data.draw(st.sampled_from(["replace", "delete", "header_item"]))
    if op == "delete" and key in obj:
        del obj[key]
    elif op == "header_item":
        obj["h"][data.draw(st.integers(0, 3))] = value
    else:
        obj[key] = value
    bad = msgpack.packb(obj, use_bin_type=True)
    _outcome(lambda: m.decode(bad), m.Message)
