"""One valid, non-trivial instance of every message type (shared by codec tests)."""

from __future__ import annotations

import numpy as np

from protocol import messages as m


def header(seq: int = 7) -> m.Header:
    return m.Header(stamp_ns=1_700_000_000_123_456_789, seq=seq, source="test", valid=True)


def sample_messages() -> dict[str, m.Message]:
    """Kind -> a valid message of that kind, with arrays of realistic sizes."""
    rng = np.random.default_rng(42)
    ranges = (rng.random(361) * 40 + 0.5).astype(np.float32)
    ranges[[0, 5, 100]] = np.nan
    n = 5
    cov2 = np.tile(np.array([[0.01, 0.001], [0.001, 0.02]]), (n, 1, 1))
    p3 = np.diag([0.04, 0.05, 0.001])
    out: list[m.Message] = [
        m.Odometry(header(), wheel_speed_mps=3.2, steer_rad=-0.1, encoder_ticks=65535,
                   speed_raw_counts=162, steer_raw_counts=1800, rx_stamp_ns=12, hw_stamp_ns=11),
        m.LaserScan(header(), angle_min_rad=-np.pi / 2, angle_increment_rad=np.pi / 360,
                    range_max_m=50.0, ranges_m=ranges, intensity=(rng.random(361) * 4).astype(np.uint8),
                    scan_rate_hz=37.5, rx_stamp_ns=99, hw_stamp_ns=None),
        m.Landmarks(header(), scan_seq=7, x_m=rng.random(n).astype(np.float32),
                    y_m=rng.random(n).astype(np.float32), range_m=rng.random(n).astype(np.float32),
                    bearing_rad=rng.random(n).astype(np.float32), cov_xy=cov2.astype(np.float32),
                    sigma=np.full(n, 0.3, np.float32), kappa=np.full(n, 4.0, np.float32),
                    segment_id=np.arange(n, dtype=np.int32), persistence=np.full(n, 3, np.int32),
                    kind=np.array([0, 0, 1, 0, 1], np.uint8), processing_s=0.0004, scan_rx_stamp_ns=5),
        m.ScaleSpace(header(), scan_seq=7, segment_id=np.array([0, 0, 1], np.int32),
                     s=np.array([0.1, 0.5, 0.2], np.float32), sigma=np.array([0.1, 0.2, 0.1], np.float32),
                     kappa=np.array([1.0, 2.0, 3.0], np.float32)),
        m.Pose(header(), x_m=-2.2, y_m=-0.65, phi_rad=1.5, cov=p3, status="tracking", updated=True,
               nis=1.3, matched=4, rejected=1, input_rx_stamp_ns=42),
        m.GroundTruth(header(), x_m=1.0, y_m=2.0, phi_rad=float("nan"), sigma_m=0.015),
        m.Health(header(), service="gateway", instance="gateway-1234", status="degraded", uptime_s=12.5,
                 rates_in={"can": 80.0}, rates_out={"odometry": 40.0, "scan": 5.0},
                 counts={"frames_in": 1000}, drops={"bad_checksum": 3}, metrics={"p99_ms": 1.5},
                 last_error="CAN bus-off"),
        m.MapQuery(header(), centre_x_m=10.0, centre_y_m=-3.0, radius_m=30.0, whole=False),
        m.MapReply(header(), map_version=3, ids=np.arange(n, dtype=np.int64), x_m=rng.random(n) * 50,
                   y_m=rng.random(n) * 50, cov_xy=cov2, kind=np.zeros(n, np.uint8),
                   sightings=np.full(n, 12, np.int32),
                   exist_prob=rng.random(n).astype(np.float32)),
        m.LandmarkOffer(header(), session="localizer-1-1700000000", map_version=3,
                        track_ids=np.arange(100, 100 + n, dtype=np.int64),
                        x_m=rng.random(n) * 50, y_m=rng.random(n) * 50, cov_xy=cov2,
                        kind=np.ones(n, np.uint8), sightings=np.full(n, 7, np.int32),
                        passes=np.full(n, 2, np.int32),
                        first_seen_ns=np.full(n, 10**9, np.uint64),
                        last_seen_ns=np.full(n, 2 * 10**9, np.uint64)),
        m.SetPose(header(), x_m=-2.2, y_m=-0.65, phi_rad=1.57, cov=p3),
        m.Ack(header(), ok=True, message="pose set"),
    ]
    return {msg.KIND: msg for msg in out}


def assert_same(a: m.Message, b: m.Message) -> None:
    """Assert two messages are equal field by field (arrays compared with NaN = NaN)."""
    assert type(a) is type(b)
    assert a.header == b.header
    for name in m._FIELD_NAMES[type(a)]:
        va, vb = getattr(a, name), getattr(b, name)
        if isinstance(va, np.ndarray) or isinstance(vb, np.ndarray):
            np.testing.assert_array_equal(np.asarray(va), np.asarray(vb), err_msg=name)
        elif isinstance(va, float) and np.isnan(va):
            assert isinstance(vb, float) and np.isnan(vb), name
        else:
            assert va == vb, name
