"""Ground truth of the laser pose from the RTK GPS track of a logged run.

The GPS antenna is at the laser, so a fix observes the state's position directly and the
GPS track is the track of the laser point. That point does not move along the vehicle
heading phi: with the ute kinematics of the data README (laser a ahead of the rear axle,
b left of the centreline, wheelbase L, steer gamma, rear-axle speed vc),

    x' = vc cos phi - (vc/L) tan(gamma) (a sin phi + b cos phi)
    y' = vc sin phi + (vc/L) tan(gamma) (a cos phi - b sin phi).

Rotating by -phi gives the velocity in the vehicle frame: forward vc (1 - b tan(gamma)/L),
left vc a tan(gamma)/L. So the laser point moves along phi + beta with the side-slip
beta = atan2(a tan(gamma)/L, 1 - b tan(gamma)/L) (:func:`laser_slip_rad`) when driving
forward, and phi = track - beta (minus pi while reversing).

What is here is read off the track alone (no filter):

- :func:`track_heading` (central differences, validity mask, reversing from the signed
  wheel speed): the heading reference of the scorers and the initial heading of the
  GPS + odometry reference filter (:func:`services.mapper.survey.reference_poses`);
- :func:`scan_poses` (the extractor's repeatability, :mod:`services.extractor.evaluate`):
  the GPS track interpolated to the scan times, with :func:`heading_from_track`
  (Savitzky-Golay velocity, forward motion, interpolated across stops).
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
from scipy.signal import savgol_filter

from navdata.acfr import AcfrRun
from protocol.kinematics import slip_angle_rad
from protocol.pose2d import wrap_angles
from protocol.vehicle import VehicleGeometry, default_geometry

FloatArray = npt.NDArray[np.float64]

NS_PER_S = 1e9
#: Below this GPS speed :func:`heading_from_track` does not use the track direction (m/s).
SMOOTH_MIN_SPEED_MPS = 0.3


def laser_slip_rad(steer_rad: npt.ArrayLike, geom: VehicleGeometry | None = None) -> FloatArray:
    """Side-slip beta (rad), same shape as ``steer_rad``: angle from the vehicle heading to
    the laser point's velocity, forward motion (:func:`protocol.kinematics.slip_angle_rad`;
    ``geom`` default: :func:`protocol.vehicle.default_geometry`)."""
    steer = np.asarray(steer_rad, dtype=np.float64)
    return np.asarray(slip_angle_rad(steer, geom or default_geometry()), dtype=np.float64)


def track_heading(
    run: AcfrRun, geom: VehicleGeometry, min_speed_mps: float = 0.5
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Heading of the laser point from the GPS track, side-slip corrected.

    Returns:
        ``(stamp_ns (K,), heading_rad (K,), valid (K,) bool)`` at the GPS fixes;
        invalid where the GPS speed is below ``min_speed_mps`` or at the ends.
    """
    t = run.gps.stamp_ns.astype(float) / NS_PER_S
    xy = run.gps.xy_m
    k = len(t)
    heading = np.zeros(k)
    valid = np.zeros(k, dtype=bool)
    if k < 3:
        return run.gps.stamp_ns, heading, valid
    v = (xy[2:] - xy[:-2]) / (t[2:] - t[:-2])[:, None]
    speed = np.hypot(v[:, 0], v[:, 1])
    steer = np.interp(t[1:-1], run.ute.stamp_ns / NS_PER_S, run.ute.steer_rad)
    slip = laser_slip_rad(steer, geom)
    wheel = np.interp(t[1:-1], run.ute.stamp_ns / NS_PER_S, run.ute.speed_mps)
    reverse = np.where(wheel < 0.0, math.pi, 0.0)  # the track points backwards
    heading[1:-1] = wrap_angles(np.arctan2(v[:, 1], v[:, 0]) - slip - reverse)
    valid[1:-1] = speed >= min_speed_mps
    return run.gps.stamp_ns, heading, valid


def heading_from_track(
    t_s: FloatArray, x_m: FloatArray, y_m: FloatArray, steer_rad: FloatArray,
    *, window: int = 7, geom: VehicleGeometry | None = None,
) -> FloatArray:
    """Vehicle heading phi (K,) (rad, unwrapped) at the GPS fixes ``t_s`` (K,) s, with
    ``x_m``, ``y_m`` (K,) the fixes and ``steer_rad`` (K,) the steer at each fix.

    Velocity by a Savitzky-Golay derivative (quadratic, ``window`` fixes; the fixes are
    at a near-constant rate), direction corrected for the side-slip
    :func:`laser_slip_rad` (forward motion). Where the speed is below
    ``SMOOTH_MIN_SPEED_MPS`` the heading is interpolated from the moving fixes around.
    """
    dt = float(np.median(np.diff(t_s)))
    vx = savgol_filter(x_m, window, 2, deriv=1, delta=dt)
    vy = savgol_filter(y_m, window, 2, deriv=1, delta=dt)
    speed = np.hypot(vx, vy)
    phi = np.arctan2(vy, vx) - laser_slip_rad(steer_rad, geom)
    moving = speed >= SMOOTH_MIN_SPEED_MPS
    if not moving.any():
        return np.zeros_like(t_s)
    ph = np.unwrap(phi[moving])
    return np.asarray(np.interp(t_s, t_s[moving], ph))


def pose_at(t_query_s: FloatArray, t_s: FloatArray, x_m: FloatArray, y_m: FloatArray, phi_rad: FloatArray) -> FloatArray:
    """Laser pose (Q, 3) = [x_m, y_m, phi_rad] at ``t_query_s`` (Q,) by linear interpolation
    of the samples at ``t_s`` (K,)."""
    return np.column_stack(
        (np.interp(t_query_s, t_s, x_m), np.interp(t_query_s, t_s, y_m), np.interp(t_query_s, t_s, phi_rad))
    )


def scan_poses(run: AcfrRun, geom: VehicleGeometry | None = None) -> tuple[FloatArray, FloatArray]:
    """GPS laser pose at every scan by interpolating the track (no filter).

    Times are seconds from the first GPS fix; the steer is interpolated to the fixes.

    Returns:
        ``(t_s (K,), pose (K, 3))``: scan times (s) and poses [x_east_m, y_north_m, phi_rad]
        with phi from :func:`heading_from_track`.
    """
    t0_ns = int(run.gps.stamp_ns[0])
    tg = (run.gps.stamp_ns - t0_ns) / NS_PER_S
    tu = (run.ute.stamp_ns - t0_ns) / NS_PER_S
    steer = np.interp(tg, tu, run.ute.steer_rad)
    x, y = run.gps.xy_m[:, 0].copy(), run.gps.xy_m[:, 1].copy()
    phi = heading_from_track(tg, x, y, steer, geom=geom)
    ts = np.asarray((run.laser.stamp_ns - t0_ns) / NS_PER_S, dtype=np.float64)
    return ts, pose_at(ts, tg, x, y, phi)
