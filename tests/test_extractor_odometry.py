"""Dead reckoning of the laser frame between scans (extractor's odometry integrator)."""

from __future__ import annotations

import math

import pytest

from protocol.pose2d import relative
from protocol.vehicle import load_profile
from services.extractor.odometry import OdometryIntegrator

UTE = load_profile("acfr_ute").geometry


def test_constant_steer_keeps_the_rear_axle_on_its_circle() -> None:
    g = UTE
    steer, ve = 0.3, 2.0
    odo = OdometryIntegrator(g)
    for i in range(400):  # 10 s at 40 Hz
        assert odo.add(i * 25_000_000, ve, steer)
    radius = g.wheelbase_m / math.tan(steer)
    centre = (-g.laser_ahead_m, -g.laser_left_m + radius)  # axle starts at (-a, -b), heading 0
    for t_ns in range(0, 400 * 25_000_000, 500_000_000):
        pose = odo.pose_at(t_ns)
        assert pose is not None
        x, y, phi = pose
        ax = x - (math.cos(phi) * g.laser_ahead_m - math.sin(phi) * g.laser_left_m)
        ay = y - (math.sin(phi) * g.laser_ahead_m + math.cos(phi) * g.laser_left_m)
        assert math.hypot(ax - centre[0], ay - centre[1]) == pytest.approx(radius, abs=0.01)
    # heading rate from the rear-axle speed of the encoder wheel
    vc = ve / (1 - math.tan(steer) * g.encoder_offset_m / g.wheelbase_m)
    end = odo.pose_at(399 * 25_000_000)
    assert end is not None
    assert end[2] == pytest.approx(vc * math.tan(steer) / g.wheelbase_m * 399 * 0.025, rel=1e-9)


def test_straight_line_relative_motion_and_gaps() -> None:
    odo = OdometryIntegrator()
    for i in range(41):
        odo.add(i * 25_000_000, 4.0, 0.0)
    p0, p1 = odo.pose_at(0), odo.pose_at(500_000_000)
    assert p0 is not None and p1 is not None
    dx, dy, dphi = relative(p0, p1)
    assert (dx, dy, dphi) == pytest.approx((2.0, 0.0, 0.0))
    assert odo.pose_at(-1) is None  # before the first sample
    assert odo.pose_at(1_000_000_000 + 600_000_000) is None  # too long after the last
    assert not odo.add(10, 1.0, 0.0)  # out of order
    assert not odo.add(2_000_000_000, math.nan, 0.0)
    odo.add(3_000_000_000, 4.0, 0.0)  # a 2 s gap is not integrated
    assert odo.gaps == 1
