"""The one vehicle model: protocol.kinematics (Eq. 1, Eq. 2, B.1) and protocol.pose2d."""

from __future__ import annotations

import dataclasses
import math
import tomllib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol import kinematics as kin
from protocol.paths import PROTOCOL_DIR
from protocol.pose2d import polar_to_world, relative, to_local, to_world, wrap_angle, wrap_angles
from protocol.vehicle import (
    VehicleGeometry,
    VehicleProfileError,
    load_profile,
    profile_from_dict,
)
from services.extractor.odometry import OdometryIntegrator
from services.localizer.core import Localizer, LocalizerConfig
from services.localizer.types import OdometryInput

PROFILE_FILE = PROTOCOL_DIR / "vehicles" / "acfr_ute.toml"
UTE = load_profile("acfr_ute").geometry
#: A second, made-up vehicle: encoder on the right, other wheelbase, laser right of centre.
RIGHT = VehicleGeometry(wheelbase_m=2.5, encoder_side="right", encoder_offset_m=0.6,
                        laser_ahead_m=2.9, laser_left_m=-0.3)

speeds = st.floats(-4.0, 6.0)
steers = st.floats(-0.6, 0.6)
geoms = st.sampled_from([UTE, RIGHT])


# ---------------------------------------------------------------- encoder wheel


@given(v=speeds, steer=steers, geom=geoms)
def test_encoder_conversion_round_trips_on_either_side(v: float, steer: float,
                                                       geom: VehicleGeometry) -> None:
    ve = kin.wheel_speed_mps(v, steer, geom)
    assert kin.axle_speed_mps(ve, steer, geom) == pytest.approx(v, rel=1e-12, abs=1e-12)
    # the two rear wheels straddle the axle centre symmetrically: their mean is vc
    other = dataclasses.replace(
        geom, encoder_side="left" if geom.encoder_side == "right" else "right")
    assert 0.5 * (ve + kin.wheel_speed_mps(v, steer, other)) == pytest.approx(v, abs=1e-12)


def test_encoder_side_sets_which_wheel_is_inside_the_turn() -> None:
    left_turn = 0.3
    assert UTE.encoder_left_m == 0.76 and RIGHT.encoder_left_m == -0.6
    # turning left the left wheel is inside (slower than the axle), the right outside
    assert kin.wheel_speed_mps(2.0, left_turn, UTE) < 2.0
    assert kin.wheel_speed_mps(2.0, left_turn, RIGHT) > 2.0
    assert kin.wheel_speed_mps(2.0, left_turn, RIGHT) == pytest.approx(
        2.0 * (1 + math.tan(left_turn) * 0.6 / 2.5))


def test_conversions_take_floats_and_arrays_alike() -> None:
    steer = np.linspace(-0.5, 0.5, 7)
    v = np.linspace(-1.0, 5.0, 7)
    for geom in (UTE, RIGHT):
        arr = kin.axle_speed_mps(v, steer, geom)
        one = [kin.axle_speed_mps(float(a), float(b), geom) for a, b in zip(v, steer, strict=True)]
        np.testing.assert_allclose(arr, one, rtol=1e-15)
        slip = kin.slip_angle_rad(steer, geom)
        np.testing.assert_allclose(slip, [kin.slip_angle_rad(float(g), geom) for g in steer],
                                   rtol=1e-15)
    assert isinstance(kin.axle_speed_mps(1.0, 0.1, UTE), float)


# ---------------------------------------------------------------- steps


@given(v=speeds, steer=steers, phi=st.floats(-math.pi, math.pi), geom=geoms)
def test_scalar_laser_arc_equals_the_rear_axle_arc_moved_to_the_laser(
    v: float, steer: float, phi: float, geom: VehicleGeometry
) -> None:
    laser = (1.5, -2.0, phi)
    dt = 0.4
    got = kin.laser_arc_step(laser, v, steer, dt, geom)
    rear = kin.rear_from_laser(np.array(laser), geom)
    want = kin.laser_from_rear(
        kin.rear_arc_step(rear, np.array([v]), np.array([steer]), np.array([dt]), geom), geom)[0]
    np.testing.assert_allclose(got, want, atol=1e-12)


def test_laser_from_rear_and_back_is_the_identity() -> None:
    rng = np.random.default_rng(3)
    poses = np.column_stack([rng.uniform(-50, 50, (20, 2)), rng.uniform(-4, 4, 20)])
    for geom in (UTE, RIGHT):
        back = kin.rear_from_laser(kin.laser_from_rear(poses, geom), geom)
        np.testing.assert_allclose(back, poses, atol=1e-12)
        d = kin.laser_from_rear(poses, geom)[:, :2] - poses[:, :2]
        np.testing.assert_allclose(np.hypot(d[:, 0], d[:, 1]),
                                   math.hypot(geom.laser_ahead_m, geom.laser_left_m), rtol=1e-12)


@pytest.mark.parametrize("geom", [UTE, RIGHT], ids=["ute", "right"])
def test_euler_steps_converge_to_the_exact_arc(geom: VehicleGeometry) -> None:
    """Euler is first order: n steps over 1 s are off by ~c/n from the exact arc, and
    doubling n halves the error (a wrong Eq. 2 would converge to another pose)."""
    v, steer, t = 4.0, 0.35, 1.0
    x0 = (2.0, 1.0, 0.7)
    exact = np.array(kin.laser_arc_step(x0, v, steer, t, geom))
    errors = []
    for n in (50, 100, 200, 400):
        x = np.array(x0)
        for _ in range(n):
            x = kin.laser_euler_step(x, v, steer, t / n, geom)
        d = x - exact
        d[2] = wrap_angle(float(d[2]))
        errors.append(float(np.linalg.norm(d)))
    ratios = [errors[i] / errors[i + 1] for i in range(3)]
    limit = {"acfr_ute": (0.022, 0.0027), "right": (0.026, 0.0033)}  # measured, m
    first, last = limit["acfr_ute" if geom is UTE else "right"]
    assert errors[0] < 2 * first and errors[-1] < 2 * last
    np.testing.assert_allclose(ratios, 2.0, atol=1e-5)  # measured 2.0000028 at n = 50
    # one exact arc equals many small ones (the arc is exact for held inputs)
    x = x0
    for _ in range(10):
        x = kin.laser_arc_step(x, v, steer, t / 10, geom)
    np.testing.assert_allclose(x, exact, atol=1e-12)


def _numeric_jacobian(f, x0: np.ndarray, eps: float = 1e-6) -> np.ndarray:  # type: ignore[no-untyped-def]
    cols = []
    for j in range(len(x0)):
        d = np.zeros(len(x0))
        d[j] = eps
        diff = f(x0 + d) - f(x0 - d)
        diff[2] = wrap_angle(float(diff[2]))
        cols.append(diff / (2 * eps))
    return np.column_stack(cols)


@settings(max_examples=60)
@given(v=speeds, steer=steers, phi=st.floats(-math.pi, math.pi), geom=geoms)
def test_jacobians_match_finite_differences(v: float, steer: float, phi: float,
                                            geom: VehicleGeometry) -> None:
    x0 = np.array([0.5, -0.3, phi])
    dt = 0.1
    x_pred, F, G = kin.motion_jacobians(x0, v, steer, dt, geom)
    np.testing.assert_array_equal(x_pred, kin.laser_euler_step(x0, v, steer, dt, geom))
    F_num = _numeric_jacobian(lambda x: kin.laser_euler_step(x, v, steer, dt, geom), x0)
    G_num = _numeric_jacobian(lambda u: kin.laser_euler_step(x0, u[0], u[1], dt, geom),
                              np.array([v, steer]))
    # central differences, eps 1e-6: worst |analytic - numeric| measured 6.5e-10 over
    # 20000 random draws (rounding of f / eps); 2x that
    np.testing.assert_allclose(F, F_num, rtol=0, atol=1.3e-9)
    np.testing.assert_allclose(G, G_num, rtol=0, atol=1.3e-9)


# ---------------------------------------------------------------- consumers use the side


def test_extractor_and_localizer_convert_the_encoder_of_either_side() -> None:
    """A right-encoder vehicle fed its right-wheel speeds moves as the same vehicle with a
    left encoder fed its left-wheel speeds: both cores use the profile's side."""
    as_left = dataclasses.replace(RIGHT, encoder_side="left")
    v, steer = 3.0, 0.25
    odo_r, odo_l = OdometryIntegrator(RIGHT), OdometryIntegrator(as_left)
    for i in range(81):
        t = i * 25_000_000
        odo_r.add(t, kin.wheel_speed_mps(v, steer, RIGHT), steer)
        odo_l.add(t, kin.wheel_speed_mps(v, steer, as_left), steer)
    end_r, end_l = odo_r.pose_at(80 * 25_000_000), odo_l.pose_at(80 * 25_000_000)
    assert end_r is not None and end_l is not None
    np.testing.assert_allclose(end_r, end_l, atol=1e-12)
    assert end_r[2] == pytest.approx(kin.yaw_rate_rps(v, steer, RIGHT) * 2.0, rel=1e-12)
    for geom in (RIGHT, as_left):
        loc = Localizer(LocalizerConfig(geometry=geom, reorder_window_s=0.0))
        ve = kin.wheel_speed_mps(v, steer, geom)
        loc.handle(0, "odometry", OdometryInput(0, ve, steer))
        e = loc.handle(0, "odometry", OdometryInput(25_000_000, ve, steer))[-1]
        assert e.pose[2] == pytest.approx(0.025 * kin.yaw_rate_rps(v, steer, geom), rel=1e-9)


# ---------------------------------------------------------------- profile format


def _doc() -> dict:
    return tomllib.loads(PROFILE_FILE.read_text())


@pytest.mark.parametrize(
    ("value", "match"),
    [
        (None, "geometry.encoder_side: missing key"),
        ("front", "geometry.encoder_side: must be one of 'left', 'right', got 'front'"),
        ("rear_left", "geometry.encoder_side: must be one of"),
        (1, "geometry.encoder_side: expected a string"),
    ],
)
def test_profile_side_key_errors(value: object, match: str) -> None:
    doc = _doc()
    if value is None:
        del doc["geometry"]["encoder_side"]
    else:
        doc["geometry"]["encoder_side"] = value
    with pytest.raises(VehicleProfileError, match=match):
        profile_from_dict(doc)


def test_profile_says_the_side() -> None:
    doc = _doc()
    doc["geometry"]["encoder_side"] = "right"
    g = profile_from_dict(doc).geometry
    assert (g.encoder_side, g.encoder_left_m) == ("right", -0.76)
    assert UTE.encoder_side == "left"
    with pytest.raises(ValueError, match="encoder_side"):
        VehicleGeometry(2.0, "middle", 0.5, 1.0, 0.0)  # type: ignore[arg-type]


# ---------------------------------------------------------------- pose helpers


def test_pose_helpers_invert_each_other() -> None:
    rng = np.random.default_rng(7)
    pose = np.array([3.0, -2.0, 2.5])
    pts = rng.uniform(-10, 10, (15, 2))
    np.testing.assert_allclose(to_local(pose, to_world(pose, pts)), pts, atol=1e-12)
    r, b = np.hypot(pts[:, 0], pts[:, 1]), np.arctan2(pts[:, 1], pts[:, 0])
    np.testing.assert_allclose(polar_to_world(pose, r, b), to_world(pose, pts), atol=1e-12)
    other = (1.0, 4.0, -3.0)
    dx, dy, dphi = relative(pose, other)
    np.testing.assert_allclose(to_world(pose, np.array([[dx, dy]]))[0], other[:2], atol=1e-12)
    assert dphi == pytest.approx(other[2] - pose[2])
    a = np.array([-7.0, -math.pi, 0.0, math.pi, 9.5])
    np.testing.assert_allclose(np.cos(wrap_angles(a)), np.cos(a), atol=1e-12)
    assert wrap_angles(a).min() >= -math.pi and wrap_angles(a).max() < math.pi
    assert [wrap_angle(float(x)) for x in a] == pytest.approx(wrap_angles(a).tolist())
