"""Ground-truth laser pose from the RTK GPS track (pure; used to evaluate the extractor).

The GPS antenna sits on the laser, so the GPS track is the track of the laser point.
That point does not move along the vehicle heading phi: with the ute kinematics of the
data README (laser a ahead of the rear axle, b left of the centreline, wheelbase L,
steer gamma, rear-axle speed vc),

    x' = vc cos phi - (vc/L) tan(gamma) (a sin phi + b cos phi)
    y' = vc sin phi + (vc/L) tan(gamma) (a cos phi - b sin phi).

Rotating by -phi gives the velocity in the vehicle frame: forward vc (1 - b tan(gamma)/L),
left vc a tan(gamma)/L. So the direction of motion of the laser point is
phi + beta with beta = atan2(a tan(gamma)/L, 1 - b tan(gamma)/L) (forward motion), and
phi = track direction - beta.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
from scipy.signal import savgol_filter

FloatArray = npt.NDArray[np.float64]

#: ACFR ute geometry (data README): wheelbase, laser offsets (m).
WHEELBASE_M = 2.83
LASER_A_M = 3.78
LASER_B_M = 0.50
#: below this GPS speed the track direction is not used (m/s).
MIN_SPEED_MPS = 0.3


def laser_slip_rad(steer_rad: npt.ArrayLike, a_m: float = LASER_A_M, b_m: float = LASER_B_M, wheelbase_m: float = WHEELBASE_M) -> FloatArray:
    """beta: angle from the vehicle heading to the laser point's velocity (rad), forward motion."""
    t = np.tan(np.asarray(steer_rad, dtype=np.float64))
    return np.asarray(np.arctan2(a_m * t / wheelbase_m, 1.0 - b_m * t / wheelbase_m))


def heading_from_track(
    t_s: FloatArray,
    x_m: FloatArray,
    y_m: FloatArray,
    steer_rad: FloatArray,
    *,
    window: int = 7,
    reverse: npt.NDArray[np.bool_] | None = None,
) -> FloatArray:
    """Vehicle heading phi (K,) (rad, unwrapped) at the GPS fixes.

    Velocity by a Savitzky-Golay derivative (quadratic, ``window`` fixes; the fixes are
    at a near-constant rate), direction corrected for the laser point's slip
    :func:`laser_slip_rad`. Where the speed is below ``MIN_SPEED_MPS`` the heading is
    interpolated from the moving fixes around. ``reverse`` flags fixes driven backwards.
    """
    dt = float(np.median(np.diff(t_s)))
    vx = savgol_filter(x_m, window, 2, deriv=1, delta=dt)
    vy = savgol_filter(y_m, window, 2, deriv=1, delta=dt)
    speed = np.hypot(vx, vy)
    direction = np.arctan2(vy, vx)
    if reverse is not None:
        direction = np.where(reverse, direction + math.pi, direction)
    phi = direction - laser_slip_rad(steer_rad) * np.where(reverse if reverse is not None else False, -1.0, 1.0)
    moving = speed >= MIN_SPEED_MPS
    if not moving.any():
        return np.zeros_like(t_s)
    ph = np.unwrap(phi[moving])
    return np.asarray(np.interp(t_s, t_s[moving], ph))


def pose_at(t_query_s: FloatArray, t_s: FloatArray, x_m: FloatArray, y_m: FloatArray, phi_rad: FloatArray) -> FloatArray:
    """Laser pose (Q, 3) = [x_m, y_m, phi_rad] at ``t_query_s`` by linear interpolation."""
    return np.column_stack(
        (np.interp(t_query_s, t_s, x_m), np.interp(t_query_s, t_s, y_m), np.interp(t_query_s, t_s, phi_rad))
    )


def relative_motion(pose_prev: FloatArray, pose_now: FloatArray) -> tuple[float, float, float]:
    """(dx_m, dy_m, dphi_rad): the current laser pose expressed in the previous laser frame."""
    dx, dy = pose_now[0] - pose_prev[0], pose_now[1] - pose_prev[1]
    c, s = math.cos(pose_prev[2]), math.sin(pose_prev[2])
    return (c * dx + s * dy, -s * dx + c * dy, float(pose_now[2] - pose_prev[2]))
