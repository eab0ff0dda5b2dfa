"""Pure EKF functions against hand-computed values (Eq. 2, Eq. 3, B.1-B.3)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.kinematics import axle_speed_mps, motion_jacobians
from protocol.pose2d import wrap_angle
from protocol.vehicle import load_profile
from services.localizer.association import associate, nis_matrix
from services.localizer.ekf import (
    gate_threshold,
    innovation,
    observe,
    position_update,
    predict,
    update,
)
from services.localizer.model import ProcessNoise

UTE = load_profile("acfr_ute").geometry



def test_axle_speed_from_rear_left_encoder() -> None:
    g = UTE
    steer = math.radians(20.0)
    # vc = ve / (1 - tan(g) H / L)
    expected = 2.0 / (1.0 - math.tan(steer) * 0.76 / 2.83)
    assert axle_speed_mps(2.0, steer, g) == pytest.approx(expected)
    assert axle_speed_mps(2.0, 0.0, g) == pytest.approx(2.0)
    assert axle_speed_mps(2.0, steer, g) > 2.0  # the left wheel is on the inside of a left turn


def test_predict_straight_line_by_hand() -> None:
    x, P = predict(np.array([1.0, 2.0, 0.0]), np.zeros((3, 3)), 2.0, 0.0, 0.5, UTE,
                   np.zeros((2, 2)))
    np.testing.assert_allclose(x, [2.0, 2.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(P, np.zeros((3, 3)), atol=1e-15)


def test_predict_turning_by_hand() -> None:
    # tan(gamma) = 0.283, L = 2.83 -> phi' = v tan(g) / L = 0.2 rad/s at v = 2 m/s
    # heading 0: kx = a sin + b cos = b = 0.5, ky = a cos - b sin = a = 3.78
    steer = math.atan(0.283)
    x, F, G = motion_jacobians(np.array([1.0, 2.0, 0.0]), 2.0, steer, 0.5, UTE)
    np.testing.assert_allclose(x, [1.0 + 0.5 * (2.0 - 0.2 * 0.5), 2.0 + 0.5 * 0.2 * 3.78, 0.1],
                               atol=1e-12)
    # F[0,2] = -T (V sin + w ky), F[1,2] = T (V cos - w kx)
    np.testing.assert_allclose(F, [[1, 0, -0.5 * 0.2 * 3.78], [0, 1, 0.5 * (2.0 - 0.2 * 0.5)],
                                   [0, 0, 1]], atol=1e-12)
    sec2 = 1.0 + 0.283**2
    G_hand = [
        [0.5 * (1.0 - 0.1 * 0.5), -0.5 * 2.0 * sec2 / 2.83 * 0.5],
        [0.5 * (0.0 + 0.1 * 3.78), 0.5 * 2.0 * sec2 / 2.83 * 3.78],
        [0.5 * 0.1, 0.5 * 2.0 * sec2 / 2.83],
    ]
    np.testing.assert_allclose(G, G_hand, atol=1e-12)
    Q = np.diag([0.1**2, 0.02**2])
    _, P = predict(np.array([1.0, 2.0, 0.0]), np.zeros((3, 3)), 2.0, steer, 0.5, UTE, Q)
    np.testing.assert_allclose(P, np.array(G_hand) @ Q @ np.array(G_hand).T, atol=1e-15)


@settings(max_examples=60, deadline=None)
@given(
    phi=st.floats(-math.pi, math.pi),
    v=st.floats(-3.0, 5.0),
    steer=st.floats(-0.6, 0.6),
)
def test_motion_jacobians_match_finite_differences(phi: float, v: float, steer: float) -> None:
    g = UTE
    x0 = np.array([3.0, -1.0, phi])
    dt = 0.05
    _, F, G = motion_jacobians(x0, v, steer, dt, g)
    eps = 1e-6
    for j in range(3):
        d = np.zeros(3)
        d[j] = eps
        fp = motion_jacobians(x0 + d, v, steer, dt, g)[0]
        fm = motion_jacobians(x0 - d, v, steer, dt, g)[0]
        diff = fp - fm
        diff[2] = wrap_angle(diff[2])
        np.testing.assert_allclose(diff / (2 * eps), F[:, j], atol=1e-6)
    for j, (dv, dg) in enumerate(((eps, 0.0), (0.0, eps))):
        fp = motion_jacobians(x0, v + dv, steer + dg, dt, g)[0]
        fm = motion_jacobians(x0, v - dv, steer - dg, dt, g)[0]
        diff = fp - fm
        diff[2] = wrap_angle(diff[2])
        np.testing.assert_allclose(diff / (2 * eps), G[:, j], atol=1e-6)


def test_observe_by_hand() -> None:
    z, H = observe(np.array([0.0, 0.0, 0.0]), np.array([3.0, 4.0]))
    np.testing.assert_allclose(z, [5.0, math.atan2(4.0, 3.0)])
    np.testing.assert_allclose(H, [[-0.6, -0.8, 0.0], [4 / 25, -3 / 25, -1.0]])
    z, _ = observe(np.array([1.0, 1.0, math.pi / 2]), np.array([1.0, 3.0]))
    np.testing.assert_allclose(z, [2.0, 0.0], atol=1e-12)


def test_observe_jacobian_matches_finite_differences() -> None:
    x0 = np.array([1.0, -2.0, 2.5])
    lm = np.array([-4.0, 3.0])
    _, H = observe(x0, lm)
    eps = 1e-6
    for j in range(3):
        d = np.zeros(3)
        d[j] = eps
        zp, zm = observe(x0 + d, lm)[0], observe(x0 - d, lm)[0]
        np.testing.assert_allclose(innovation(zp, zm) / (2 * eps), H[:, j], atol=1e-6)


def test_joseph_update_by_hand() -> None:
    # landmark at (1, 0) seen from the origin: H = [[-1, 0, 0], [0, -1, -1]]
    x = np.zeros(3)
    P = np.eye(3)
    z_pred, H = observe(x, np.array([1.0, 0.0]))
    y = innovation(np.array([1.5, 0.0]), z_pred)
    res = update(x, P, y, H, np.eye(2))
    # S = diag(2, 3), K = H^T S^-1, x = K y = [-0.25, 0, 0]
    np.testing.assert_allclose(res.x, [-0.25, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(res.P, [[0.5, 0, 0], [0, 2 / 3, -1 / 3], [0, -1 / 3, 2 / 3]],
                               atol=1e-12)
    assert res.nis == pytest.approx(0.125)


def test_update_wraps_heading_and_bearing() -> None:
    x = np.array([0.0, 0.0, math.pi - 0.01])
    lm = np.array([-10.0, -0.2])  # just behind the +-pi seam
    z_pred, H = observe(x, lm)
    z = np.array([z_pred[0], wrap_angle(z_pred[1] + 0.03)])
    y = innovation(z, z_pred)
    assert y[1] == pytest.approx(0.03, abs=1e-9)
    res = update(x, np.diag([0.01, 0.01, 0.1]), y, H, np.diag([0.01, 1e-4]))
    assert -math.pi <= res.x[2] < math.pi
    # bearing read 0.03 rad more to the left -> heading estimate turns right, across pi
    assert wrap_angle(res.x[2] - x[2]) < 0.0


def test_position_update_pulls_to_fix() -> None:
    res = position_update(np.zeros(3), np.eye(3), np.array([1.0, 0.0]), np.eye(2))
    np.testing.assert_allclose(res.x, [0.5, 0.0, 0.0])


def test_gate_threshold_is_chi2_2dof() -> None:
    assert gate_threshold(0.99) == pytest.approx(-2 * math.log(0.01))
    assert gate_threshold(0.95) == pytest.approx(5.991, abs=1e-3)
    with pytest.raises(ValueError):
        gate_threshold(1.0)


def test_process_noise_is_rate_invariant() -> None:
    n = ProcessNoise(speed_std_mps=0.1, speed_scale_std=0.0, steer_std_rad=0.01)
    x = np.array([0.0, 0.0, 0.3])
    P1 = np.zeros((3, 3))
    P2 = np.zeros((3, 3))
    x1, x2 = x.copy(), x.copy()
    for _ in range(40):
        x1, P1 = predict(x1, P1, 2.0, 0.1, 0.025, UTE, n.q(2.0, 0.025))
    for _ in range(80):
        x2, P2 = predict(x2, P2, 2.0, 0.1, 0.0125, UTE, n.q(2.0, 0.0125))
    np.testing.assert_allclose(P1, P2, rtol=0.05, atol=1e-8)


def test_association_ambiguity_and_conflicts() -> None:
    x = np.zeros(3)
    P = np.diag([0.01, 0.01, 1e-4])
    R = np.tile(np.diag([0.05**2, 0.01**2]), (3, 1, 1))
    lms = np.array([[10.0, 0.0], [10.0, 0.05], [10.0, 5.0]])
    z = np.array([observe(x, lms[0])[0],  # gates with both close landmarks: ambiguous
                  observe(x, lms[2])[0],  # unique match
                  observe(x, lms[2] + [0.02, 0.0])[0]])  # also wants landmark 2: conflict
    a = associate(nis_matrix(x, P, z, R, lms), gate_threshold(0.99))
    assert a.ambiguous == [0]
    assert [(m, n) for m, n, _ in a.pairs] == [(1, 2)]
    assert a.conflicts == [2]
    far = np.array([[0.0, 20.0]])
    b = associate(nis_matrix(x, P, z[1:2], R[1:2], far), gate_threshold(0.99))
    assert b.unmatched == [0] and not b.pairs
