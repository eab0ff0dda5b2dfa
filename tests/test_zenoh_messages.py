"""Two Zenoh sessions on loopback exchange every message type of protocol.messages."""

from __future__ import annotations

import queue
from collections.abc import Callable, Iterator

import numpy as np
import pytest
import zenoh

from protocol import messages as m
from protocol.errors import DecodeError
from protocol.messages import MESSAGE_TYPES, Header, Message, decode, encode
from protocol.streams import STREAMS, key_for
from services.runtime.render import message_dict
from services.runtime.session import open_session

RNG = np.random.default_rng(7)


def _h(source: str = "test") -> Header:
    return Header(stamp_ns=1_700_000_000_123_456_789, seq=41, source=source, valid=True)


def _cov3() -> np.ndarray:
    a = RNG.normal(size=(3, 3))
    return a @ a.T + np.eye(3) * 0.01


def _sample(cls: type[Message]) -> Message:
    """A valid, non-trivial instance of every message type."""
    n = 361
    k = 7
    if cls is m.Odometry:
        return m.Odometry(_h("gateway"), wheel_speed_mps=2.5, steer_rad=-0.1, encoder_ticks=65535,
                          speed_raw_counts=-12, steer_raw_counts=2048, rx_stamp_ns=17,
                          hw_stamp_ns=None)
    if cls is m.LaserScan:
        ranges = RNG.uniform(0.5, 80.0, n).astype(np.float32)
        ranges[[3, 100]] = np.nan
        return m.LaserScan(_h("gateway"), angle_min_rad=-np.pi / 2, angle_increment_rad=np.pi / 360,
                           range_max_m=81.9, ranges_m=ranges,
                           intensity=RNG.integers(0, 8, n).astype(np.uint8), scan_rate_hz=37.5,
                           rx_stamp_ns=5, hw_stamp_ns=6)
    if cls is m.Landmarks:
        f = lambda: RNG.normal(size=k).astype(np.float32)  # noqa: E731
        return m.Landmarks(_h("extractor"), scan_seq=9, x_m=f(), y_m=f(), range_m=np.abs(f()),
                           bearing_rad=f(), cov_xy=np.tile(np.eye(2, dtype=np.float32) * 0.01, (k, 1, 1)),
                           sigma=np.abs(f()), kappa=np.abs(f()),
                           segment_id=np.arange(k, dtype=np.int32),
                           persistence=np.full(k, 3, np.int32),
                           kind=np.array([0, 1] * 3 + [0], np.uint8), processing_s=0.002,
                           scan_rx_stamp_ns=99)
    if cls is m.ScaleSpace:
        return m.ScaleSpace(_h("extractor"), scan_seq=3, segment_id=np.arange(k, dtype=np.int32),
                            s=RNG.uniform(size=k).astype(np.float32),
                            sigma=RNG.uniform(size=k).astype(np.float32),
                            kappa=RNG.uniform(size=k).astype(np.float32))
    if cls is m.Pose:
        return m.Pose(_h("localizer"), x_m=12.5, y_m=-3.25, phi_rad=1.0, cov=_cov3(),
                      status="tracking", updated=True, nis=1.5, matched=4, rejected=1,
                      input_rx_stamp_ns=123)
    if cls is m.GroundTruth:
        return m.GroundTruth(_h("hw_sim"), x_m=1.0, y_m=2.0, phi_rad=float("nan"), sigma_m=0.02)
    if cls is m.Health:
        return m.Health(_h("gateway"), service="gateway", instance="host-1-0", status="degraded",
                        uptime_s=12.5, rates_in={"scan": 37.4}, rates_out={"odometry": 40.0},
                        counts={"frames": 1000}, drops={"crc": 3}, metrics={"lat_ms": 0.4, "x": float("nan")},
                        last_error="crc: bad telegram")
    if cls is m.MapQuery:
        return m.MapQuery(_h("localizer"), centre_x_m=5.0, centre_y_m=6.0, radius_m=30.0, whole=False)
    if cls is m.MapReply:
        return m.MapReply(_h("mapper"), map_version=2, ids=np.arange(k, dtype=np.int64),
                          x_m=RNG.normal(size=k), y_m=RNG.normal(size=k),
                          cov_xy=np.tile(np.eye(2) * 0.04, (k, 1, 1)),
                          kind=np.zeros(k, np.uint8), sightings=np.full(k, 5, np.int32),
                          exist_prob=np.full(k, 0.75, np.float32))
    if cls is m.LandmarkOffer:
        return m.LandmarkOffer(_h("localizer"), session="localizer-a", map_version=2,
                               track_ids=np.arange(k, dtype=np.int64), x_m=RNG.normal(size=k),
                               y_m=RNG.normal(size=k), cov_xy=np.tile(np.eye(2) * 0.04, (k, 1, 1)),
                               kind=np.ones(k, np.uint8), sightings=np.full(k, 5, np.int32),
                               passes=np.full(k, 1, np.int32),
                               first_seen_ns=np.arange(k, dtype=np.uint64),
                               last_seen_ns=np.arange(k, dtype=np.uint64) + 10)
    if cls is m.SetPose:
        return m.SetPose(_h("cli"), x_m=0.0, y_m=1.0, phi_rad=0.5, cov=np.diag([1.0, 1.0, 0.1]))
    if cls is m.Ack:
        return m.Ack(_h("localizer"), ok=True, message="pose set")
    raise AssertionError(f"no sample for {cls.__name__}: add one to this test")


def _key(cls: type[Message]) -> str:
    """The registry key carrying ``cls`` (or a test key for request/reply-only kinds)."""
    for s in STREAMS.values():
        if s.payload == cls.KIND and "{service}" not in s.key and s.kind.value == "pub":
            return key_for(s.name, "ute1")
    return f"natnav/ute1/test/{cls.KIND}"


@pytest.fixture
def pair(free_port: Callable[[], int]) -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    """A listening and a connecting peer session on a free loopback port."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    a = open_session(listen=[ep])
    try:
        b = open_session(connect=[ep])
    except BaseException:
        a.close()
        raise
    try:
        yield a, b
    finally:
        b.close()
        a.close()


def _wait_connected(pub_session: zenoh.Session, sub_session: zenoh.Session, key: str,
                    inbox: queue.Queue[bytes]) -> None:
    """Publish probes until the subscriber sees one (the link may take a moment)."""
    for _ in range(100):
        pub_session.put(key, b"probe")
        try:
            if inbox.get(timeout=0.05) == b"probe":
                break
        except queue.Empty:
            continue
    else:
        raise AssertionError("sessions never connected")
    while not inbox.empty():
        inbox.get_nowait()


def test_every_message_type_crosses_two_sessions(pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    a, b = pair
    inbox: queue.Queue[bytes] = queue.Queue()
    sub = b.declare_subscriber("natnav/ute1/**", lambda s: inbox.put(s.payload.to_bytes()))
    try:
        _wait_connected(a, b, "natnav/ute1/probe", inbox)
        assert set(MESSAGE_TYPES) == {cls.KIND for cls in MESSAGE_TYPES.values()}
        for cls in MESSAGE_TYPES.values():
            sent = _sample(cls)
            a.put(_key(cls), encode(sent))
            got = decode(inbox.get(timeout=5.0), cls)
            assert type(got) is cls
            assert got.header == sent.header
            assert message_dict(got) == message_dict(sent), cls.KIND
    finally:
        sub.undeclare()


def test_garbage_on_the_wire_is_a_typed_error(pair: tuple[zenoh.Session, zenoh.Session]) -> None:
    a, b = pair
    inbox: queue.Queue[bytes] = queue.Queue()
    sub = b.declare_subscriber("natnav/ute1/**", lambda s: inbox.put(s.payload.to_bytes()))
    try:
        _wait_connected(a, b, "natnav/ute1/probe", inbox)
        a.put("natnav/ute1/pose", b"\x93\x01\x02")
        with pytest.raises(DecodeError):
            decode(inbox.get(timeout=5.0), m.Pose)
    finally:
        sub.undeclare()
