"""Pure EKF functions of the localizer: the paper's Eq. 2, Eq. 3 and Appendix B.

Notation: ``x`` state (3,) ``[x_m, y_m, phi_rad]`` of the laser point, ``P`` (3, 3),
``F`` / ``G`` Jacobians of the motion with respect to the state / control noise,
``Q`` (2, 2) control covariance, ``z`` (2,) ``[range_m, bearing_rad]``, ``H`` (2, 3),
``R`` (2, 2), ``y`` innovation, ``S`` innovation covariance, ``K`` gain.
Every angle difference is wrapped to [-pi, pi). The motion model (Eq. 2 and its
Jacobians) is :func:`protocol.kinematics.motion_jacobians`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.special import chdtri  # chi-square quantile; scipy.stats costs ~1 s to import

from protocol.kinematics import motion_jacobians
from protocol.pose2d import wrap_angle, wrap_angles
from protocol.vehicle import VehicleGeometry
from services.localizer.model import OBS_DIM, PHI_RAD, STATE_DIM


def gate_threshold(probability: float, dof: int = OBS_DIM) -> float:
    """Chi-square NIS gate for ``dof`` degrees of freedom at ``probability`` (0..1)."""
    if not 0.0 < probability < 1.0:
        raise ValueError(f"gate probability must be in (0, 1), got {probability}")
    return float(chdtri(dof, 1.0 - probability))


def predict(
    x: np.ndarray,
    P: np.ndarray,
    v_axle_mps: float,
    steer_rad: float,
    dt_s: float,
    geom: VehicleGeometry,
    Q: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """One prediction step: ``x' = f(x, u)``, ``P' = F P F^T + G Q G^T``.

    Args:
        x: (3,) state; P: (3, 3) covariance.
        v_axle_mps: rear-axle centre speed (use
            :func:`protocol.kinematics.axle_speed_mps` for an encoder wheel).
        steer_rad: steering angle (rad, positive left).
        dt_s: step length (s), >= 0.
        geom: vehicle geometry.
        Q: (2, 2) control noise ``diag(sigma_V**2, sigma_gamma**2)``.

    Returns:
        ``(x_pred (3,), P_pred (3, 3))``.
    """
    x_pred, F, G = motion_jacobians(x, v_axle_mps, steer_rad, dt_s, geom)
    P_pred = F @ P @ F.T + G @ Q @ G.T
    return x_pred, 0.5 * (P_pred + P_pred.T)


def observe(x: np.ndarray, landmark_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 3 / B.2: predicted range/bearing of a landmark and its Jacobian.

    Args:
        x: (3,) laser-point pose.
        landmark_xy: (2,) landmark position (m, world).

    Returns:
        ``(z_pred (2,) [range_m, bearing_rad], H (2, 3))``; the Jacobian with respect
        to the landmark position is ``-H[:, :2]``.
    """
    dx = float(landmark_xy[0] - x[0])
    dy = float(landmark_xy[1] - x[1])
    d2 = dx * dx + dy * dy
    d = math.sqrt(d2)
    z_pred = np.array([d, wrap_angle(math.atan2(dy, dx) - float(x[PHI_RAD]))])
    H = np.array([[-dx / d, -dy / d, 0.0], [dy / d2, -dx / d2, -1.0]])
    return z_pred, H


def observe_many(x: np.ndarray, landmarks_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised :func:`observe` for (M, 2) landmarks: ``(z_pred (M, 2), H (M, 2, 3))``."""
    dx = landmarks_xy[:, 0] - x[0]
    dy = landmarks_xy[:, 1] - x[1]
    d2 = np.maximum(dx * dx + dy * dy, 1e-12)
    d = np.sqrt(d2)
    z = np.stack([d, wrap_angles(np.arctan2(dy, dx) - x[PHI_RAD])], axis=1)
    H = np.zeros((landmarks_xy.shape[0], 2, 3))
    H[:, 0, 0] = -dx / d
    H[:, 0, 1] = -dy / d
    H[:, 1, 0] = dy / d2
    H[:, 1, 1] = -dx / d2
    H[:, 1, 2] = -1.0
    return z, H


def innovation(z: np.ndarray, z_pred: np.ndarray) -> np.ndarray:
    """Range/bearing innovation ``y = z - z_pred`` with the bearing wrapped; (2,)."""
    return np.array([z[0] - z_pred[0], wrap_angle(float(z[1] - z_pred[1]))])


def nis(y: np.ndarray, S: np.ndarray) -> float:
    """Normalised innovation squared ``y^T S^-1 y``."""
    return float(y @ np.linalg.solve(S, y))


@dataclass(frozen=True)
class UpdateResult:
    """Result of one Joseph-form update: new ``x`` (n,), ``P`` (n, n), and the NIS."""

    x: np.ndarray
    P: np.ndarray
    nis: float


def update(
    x: np.ndarray,
    P: np.ndarray,
    y: np.ndarray,
    H: np.ndarray,
    R: np.ndarray,
    angle_index: int = PHI_RAD,
) -> UpdateResult:
    """Joseph-form EKF update (B.3) for an innovation ``y`` (m,) already wrapped.

    ``K = P H^T S^-1``, ``x' = x + K y`` (heading wrapped),
    ``P' = (I - K H) P (I - K H)^T + K R K^T``.

    Args:
        x: (n,) state; P: (n, n); y: (m,) innovation; H: (m, n); R: (m, m).
        angle_index: index of the heading in ``x`` (wrapped after the update).
    """
    PHt = P @ H.T
    S = H @ PHt + R
    S_inv = inv2(S) if S.shape == (2, 2) else np.linalg.inv(S)
    K = PHt @ S_inv
    x_new = x + K @ y
    x_new[angle_index] = wrap_angle(float(x_new[angle_index]))
    IKH = np.eye(x.shape[0]) - K @ H
    P_new = IKH @ P @ IKH.T + K @ R @ K.T
    return UpdateResult(x_new, 0.5 * (P_new + P_new.T), float(y @ S_inv @ y))


def inv2(S: np.ndarray) -> np.ndarray:
    """Inverse of a (2, 2) matrix in closed form (raises LinAlgError when singular)."""
    a, b, c, d = float(S[0, 0]), float(S[0, 1]), float(S[1, 0]), float(S[1, 1])
    det = a * d - b * c
    if det == 0.0 or not math.isfinite(det):
        raise np.linalg.LinAlgError("singular 2x2 matrix")
    return np.array([[d, -b], [-c, a]]) / det


def position_update(x: np.ndarray, P: np.ndarray, xy_m: np.ndarray, R: np.ndarray) -> UpdateResult:
    """Joseph-form update with a direct position fix of the laser point (e.g. GPS).

    Args:
        x: (3,) state; P: (3, 3); xy_m: (2,) measured position; R: (2, 2).
    """
    H = np.zeros((2, STATE_DIM))
    H[0, 0] = 1.0
    H[1, 1] = 1.0
    y = np.asarray(xy_m, dtype=float) - x[:2]
    return update(x, P, y, H, R)


def is_healthy(x: np.ndarray, P: np.ndarray, max_std: float = 1e4) -> bool:
    """True when ``x`` and ``P`` are finite and ``P`` has a sane, non-negative diagonal."""
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(P))):
        return False
    d = np.diag(P)
    return bool(np.all(d >= 0.0) and np.all(d <= max_std**2))
