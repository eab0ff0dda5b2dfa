"""Kinematics of the vehicle: the paper's Eq. 1 (rear axle), Eq. 2 (laser) and B.1 (pure).

The one home of the vehicle model; the EKF, the extractor's motion compensation, the
map builder, the ground truth and hw_sim all call it. Notation (body frame at the
rear-axle centre, x ahead, y left; :class:`protocol.vehicle.VehicleGeometry`):
``L`` wheelbase, ``a``/``b`` laser ahead/left, ``y_e`` body y of the encoder wheel
(``+H`` left, ``-H`` right), ``gamma`` steer (positive left), ``vc`` rear-axle centre
speed, ``phi`` heading (CCW from the parent x axis)::

    Eq. 1 (rear axle):    x' = vc cos phi,  y' = vc sin phi,  phi' = vc tan(gamma) / L
    Eq. 2 (laser point):  x' = vc cos phi - (vc/L) tan(gamma) (a sin phi + b cos phi)
                          y' = vc sin phi + (vc/L) tan(gamma) (a cos phi - b sin phi)
    encoder wheel:        ve = vc (1 - y_e tan(gamma) / L)

Two discretisations: the exact arc (inputs held over the step: the vehicle turns on a
circle; used by hw_sim and the extractor) and the Euler step of Eq. 2 with its
Jacobians ``F`` (state) and ``G`` (control noise ``[dV, dgamma]``) used by the EKF.
Conversions take floats or arrays (elementwise, numpy broadcasting); the steps say
their shapes. Geometry is always the last argument.
"""

from __future__ import annotations

import math
from typing import overload

import numpy as np

from protocol.pose2d import wrap_angle
from protocol.vehicle import Num, VehicleGeometry

STATE_DIM = 3


@overload
def _tan(x: float) -> float: ...
@overload
def _tan(x: np.ndarray) -> np.ndarray: ...
def _tan(x: float | np.ndarray) -> float | np.ndarray:
    return math.tan(x) if isinstance(x, (int, float)) else np.tan(x)


# ---- speeds ---------------------------------------------------------------------------


def encoder_ratio(steer_rad: Num, geom: VehicleGeometry) -> Num:
    """``ve / vc = 1 - y_e tan(gamma) / L``: encoder wheel speed per rear-axle speed."""
    return 1.0 - _tan(steer_rad) * (geom.encoder_left_m / geom.wheelbase_m)


def axle_speed_mps(wheel_speed_mps: Num, steer_rad: Num, geom: VehicleGeometry) -> Num:
    """Rear-axle centre speed ``vc = ve / (1 - y_e tan(gamma) / L)`` from the encoder wheel.

    On a left turn the left wheel is on the inside (slower than the axle centre), the
    right wheel on the outside.
    """
    return wheel_speed_mps / encoder_ratio(steer_rad, geom)


def wheel_speed_mps(axle_speed_mps: Num, steer_rad: Num, geom: VehicleGeometry) -> Num:
    """Encoder wheel speed from the rear-axle centre speed (inverse of :func:`axle_speed_mps`)."""
    return axle_speed_mps * encoder_ratio(steer_rad, geom)


def yaw_rate_rps(axle_speed_mps: Num, steer_rad: Num, geom: VehicleGeometry) -> Num:
    """Heading rate ``phi' = vc tan(gamma) / L``, rad/s."""
    return axle_speed_mps * _tan(steer_rad) / geom.wheelbase_m


def slip_angle_rad(steer_rad: Num, geom: VehicleGeometry) -> Num:
    """Angle from the heading ``phi`` to the laser point's velocity, driving forward:
    ``atan2(a tan(gamma) / L, 1 - b tan(gamma) / L)`` (GPS track = phi + slip).

    (Eq. 2 rotated by ``-phi``: the laser moves ``vc (1 - b tan(gamma) / L)`` ahead and
    ``vc a tan(gamma) / L`` left.)
    """
    t = _tan(steer_rad) / geom.wheelbase_m
    if isinstance(t, float):
        return math.atan2(geom.laser_ahead_m * t, 1.0 - geom.laser_left_m * t)
    return np.arctan2(geom.laser_ahead_m * t, 1.0 - geom.laser_left_m * t)


# ---- frames ---------------------------------------------------------------------------


def laser_from_rear(rear: np.ndarray, geom: VehicleGeometry) -> np.ndarray:
    """(N, 3) laser pose ``[x_m, y_m, phi_rad]`` from (N, 3) (or (3,)) rear-axle pose."""
    r = np.atleast_2d(rear)
    c, s = np.cos(r[:, 2]), np.sin(r[:, 2])
    x = r[:, 0] + geom.laser_ahead_m * c - geom.laser_left_m * s
    y = r[:, 1] + geom.laser_ahead_m * s + geom.laser_left_m * c
    return np.column_stack([x, y, r[:, 2]])


def rear_from_laser(laser: np.ndarray, geom: VehicleGeometry) -> np.ndarray:
    """(N, 3) rear-axle pose from (N, 3) (or (3,)) laser pose (inverse of :func:`laser_from_rear`)."""
    p = np.atleast_2d(laser)
    c, s = np.cos(p[:, 2]), np.sin(p[:, 2])
    x = p[:, 0] - geom.laser_ahead_m * c + geom.laser_left_m * s
    y = p[:, 1] - geom.laser_ahead_m * s - geom.laser_left_m * c
    return np.column_stack([x, y, p[:, 2]])


# ---- exact arcs -----------------------------------------------------------------------


def arc_increments(
    axle_speed_mps: np.ndarray, steer_rad: np.ndarray, dt_s: np.ndarray | float,
    geom: VehicleGeometry,
) -> tuple[np.ndarray, np.ndarray]:
    """Chord and heading change of the rear axle over steps with constant inputs.

    Args:
        axle_speed_mps, steer_rad, dt_s: (N,) inputs and step lengths (broadcast).

    Returns:
        ``(chord_m (N,), dphi_rad (N,))``: the axle moves ``chord`` along the midpoint
        heading ``phi + dphi / 2`` (signed: negative when reversing).
    """
    dphi = yaw_rate_rps(np.asarray(axle_speed_mps, dtype=np.float64), steer_rad, geom) * dt_s
    chord = axle_speed_mps * dt_s * np.sinc(dphi / (2.0 * np.pi))  # sinc(x) = sin(pi x)/(pi x)
    return chord, dphi


def rear_arc_step(
    rear: np.ndarray, axle_speed_mps: np.ndarray, steer_rad: np.ndarray, dt_s: np.ndarray,
    geom: VehicleGeometry,
) -> np.ndarray:
    """Exact rear-axle motion (Eq. 1 integrated) over ``dt`` at constant speed and steer.

    Args:
        rear: (N, 3) rear-axle ``[x_m, y_m, phi_rad]``.
        axle_speed_mps, steer_rad, dt_s: (N,) inputs and step lengths.

    Returns:
        (N, 3) pose after the step (heading not wrapped).
    """
    chord, dphi = arc_increments(axle_speed_mps, steer_rad, dt_s, geom)
    mid = rear[:, 2] + 0.5 * dphi
    return np.column_stack(
        [rear[:, 0] + chord * np.cos(mid), rear[:, 1] + chord * np.sin(mid), rear[:, 2] + dphi]
    )


def laser_arc_step(
    laser: tuple[float, float, float], axle_speed_mps: float, steer_rad: float, dt_s: float,
    geom: VehicleGeometry,
) -> tuple[float, float, float]:
    """Exact motion of the laser point over ``dt`` at constant speed and steer (scalar).

    The body turns by ``dphi`` about the instantaneous centre; the laser, rigidly
    mounted at ``(a, b)``, follows. Same result as ``laser_from_rear(rear_arc_step(
    rear_from_laser(...)))`` without the arrays (one odometry sample at a time).

    Returns:
        ``(x_m, y_m, phi_rad)`` after the step (heading not wrapped).
    """
    x, y, phi = laser
    half = 0.5 * axle_speed_mps * math.tan(steer_rad) / geom.wheelbase_m * dt_s
    sh = math.sin(half)
    chord = axle_speed_mps * dt_s * (sh / half if half != 0.0 else 1.0)
    cm, sm = math.cos(phi + half), math.sin(phi + half)
    k = 2.0 * sh  # cos(phi1) - cos(phi0) = -k sm, sin(phi1) - sin(phi0) = k cm
    a, b = geom.laser_ahead_m, geom.laser_left_m
    return (
        x + chord * cm - k * (a * sm + b * cm),
        y + chord * sm + k * (a * cm - b * sm),
        phi + 2.0 * half,
    )


# ---- Euler step of Eq. 2 and its Jacobians (the EKF) ----------------------------------


def laser_euler_step(
    x: np.ndarray, axle_speed_mps: float, steer_rad: float, dt_s: float, geom: VehicleGeometry
) -> np.ndarray:
    """Eq. 2, one Euler step of the laser-point pose ``x`` (3,); heading wrapped. (3,)"""
    return motion_jacobians(x, axle_speed_mps, steer_rad, dt_s, geom)[0]


def motion_jacobians(
    x: np.ndarray, v_mps: float, steer_rad: float, dt_s: float, geom: VehicleGeometry
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eq. 2 / B.1: the predicted state and Jacobians for one Euler step.

    Args:
        x: (3,) laser-point pose ``[x_m, y_m, phi_rad]``.
        v_mps: rear-axle centre speed (m/s).
        steer_rad: steering angle, positive left.
        dt_s: step (s).
        geom: vehicle geometry (L, a, b).

    Returns:
        ``(x_pred (3,), F (3, 3), G (3, 2))`` with ``F`` the Jacobian with respect to
        the state and ``G`` with respect to the control noise ``[dV, dgamma]``.
    """
    L = geom.wheelbase_m
    a = geom.laser_ahead_m
    b = geom.laser_left_m
    phi = float(x[2])
    c, s = math.cos(phi), math.sin(phi)
    tg = math.tan(steer_rad)
    sec2 = 1.0 + tg * tg
    kx = a * s + b * c
    ky = a * c - b * s
    w = v_mps * tg / L
    x_pred = np.array(
        [
            x[0] + dt_s * (v_mps * c - w * kx),
            x[1] + dt_s * (v_mps * s + w * ky),
            wrap_angle(phi + dt_s * w),
        ]
    )
    F = np.eye(STATE_DIM)
    # d kx / d phi = ky, d ky / d phi = -kx
    F[0, 2] = -dt_s * (v_mps * s + w * ky)
    F[1, 2] = dt_s * (v_mps * c - w * kx)
    G = np.array(
        [
            [dt_s * (c - tg / L * kx), -dt_s * v_mps * sec2 / L * kx],
            [dt_s * (s + tg / L * ky), dt_s * v_mps * sec2 / L * ky],
            [dt_s * tg / L, dt_s * v_mps * sec2 / L],
        ]
    )
    return x_pred, F, G
