"""Planar pose algebra (pure): angle wrapping, relative poses, local points to world.

A pose is ``[x_m, y_m, phi_rad]`` in a parent frame (world or odometry): position of
the frame origin and its heading, CCW from the parent's x axis. Local points are in
that frame (x ahead, y left). The one home of these helpers: services, hw_sim, tools
and tests import them from here.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

TWO_PI = 2.0 * math.pi

Pose = tuple[float, float, float]


def wrap_angle(angle_rad: float) -> float:
    """Wrap an angle to [-pi, pi), rad."""
    return (angle_rad + math.pi) % TWO_PI - math.pi


def wrap_angles(angle_rad: npt.ArrayLike) -> np.ndarray:
    """Wrap an array of angles to [-pi, pi) (any shape, float64), rad."""
    return np.asarray((np.asarray(angle_rad) + math.pi) % TWO_PI - math.pi, dtype=float)


def relative(pose_prev: Sequence[float] | np.ndarray, pose_now: Sequence[float] | np.ndarray) -> Pose:
    """``(dx_m, dy_m, dphi_rad)``: ``pose_now`` expressed in the frame of ``pose_prev``.

    Both are (3,) poses in one parent frame; ``dphi`` is the plain difference (not
    wrapped, so an unwrapped odometry heading keeps its turns).
    """
    dx, dy = pose_now[0] - pose_prev[0], pose_now[1] - pose_prev[1]
    c, s = math.cos(pose_prev[2]), math.sin(pose_prev[2])
    return (float(c * dx + s * dy), float(-s * dx + c * dy), float(pose_now[2] - pose_prev[2]))


def to_world(pose: Sequence[float] | np.ndarray, xy_local: np.ndarray) -> np.ndarray:
    """(K, 2) parent-frame points from (K, 2) points of the frame at ``pose`` (3,)."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    p = np.asarray(xy_local, dtype=float).reshape(-1, 2)
    return np.column_stack((pose[0] + c * p[:, 0] - s * p[:, 1], pose[1] + s * p[:, 0] + c * p[:, 1]))


def to_local(pose: Sequence[float] | np.ndarray, xy_world: np.ndarray) -> np.ndarray:
    """(K, 2) points of the frame at ``pose`` (3,) from (K, 2) parent-frame points
    (inverse of :func:`to_world`)."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    p = np.asarray(xy_world, dtype=float).reshape(-1, 2)
    dx, dy = p[:, 0] - pose[0], p[:, 1] - pose[1]
    return np.column_stack((c * dx + s * dy, -s * dx + c * dy))


def polar_to_world(
    pose: Sequence[float] | np.ndarray, range_m: npt.ArrayLike, bearing_rad: npt.ArrayLike
) -> np.ndarray:
    """(M, 2) parent-frame points of (M,) range/bearing observations from the frame at
    ``pose`` (3,) (bearing CCW from the frame's x axis)."""
    a = pose[2] + np.asarray(bearing_rad, dtype=float)
    r = np.asarray(range_m, dtype=float)
    return np.stack([pose[0] + r * np.cos(a), pose[1] + r * np.sin(a)], axis=1)


def range_bearing_covariance(x_m: np.ndarray, y_m: np.ndarray, cov_xy: np.ndarray) -> np.ndarray:
    """(M, 2, 2) range/bearing covariance of points at (x_m, y_m) (M,) with Cartesian
    covariance ``cov_xy`` (M, 2, 2), same frame: ``J C J^T`` with ``J = d(r, b) / d(x, y)``."""
    x = np.asarray(x_m, dtype=float)
    y = np.asarray(y_m, dtype=float)
    r2 = np.maximum(x * x + y * y, 1e-9)
    r = np.sqrt(r2)
    J = np.zeros((len(x), 2, 2))
    J[:, 0, 0], J[:, 0, 1] = x / r, y / r
    J[:, 1, 0], J[:, 1, 1] = -y / r2, x / r2
    return np.asarray(np.einsum("mij,mjk,mlk->mil", J, np.asarray(cov_xy, dtype=float), J))
