"""Ground truth of the laser pose from RTK GPS, for scoring on the ACFR runs.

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

Two references are built from that, for two scorers:

- :func:`reference_poses` (``natnav eval``, the map builder): the paper's "EKF fusing DGPS,
  LVDT and encoder", with :func:`track_heading` (central differences, validity mask,
  reversing from the signed wheel speed) for its initial heading;
- :func:`scan_poses` (the extractor's repeatability, :mod:`services.extractor.evaluate`):
  the GPS track interpolated to the scan times, with :func:`heading_from_track`
  (Savitzky-Golay velocity, forward motion, interpolated across stops).
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
from scipy.signal import savgol_filter

from protocol.kinematics import axle_speed_mps, motion_jacobians, slip_angle_rad
from protocol.pose2d import wrap_angle, wrap_angles
from protocol.vehicle import VehicleGeometry, default_geometry
from services.evaluation.acfr import AcfrRun
from services.localizer.ekf import position_update
from services.localizer.model import ProcessNoise

FloatArray = npt.NDArray[np.float64]

NS_PER_S = 1e9
#: Floor of the GPS position std used in the reference filter (m).
GPS_STD_FLOOR_M = 0.02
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


def reference_poses(
    run: AcfrRun, geom: VehicleGeometry, query_ns: np.ndarray,
    noise: ProcessNoise | None = None, smooth: bool = True,
) -> np.ndarray:
    """Laser-point poses ``[x_m, y_m, phi_rad]`` at ``query_ns`` (Q,) from GPS + odometry.

    An EKF (Eq. 2 prediction, GPS position updates) started at the first GPS fix with
    the first valid track heading, over every odometry, GPS and query stamp in order;
    with ``smooth`` a Rauch-Tung-Striebel backward pass then uses the fixes after each
    query too (no lag of the heading behind the track).

    Returns:
        (Q, 3) poses.
    """
    noise = noise or ProcessNoise(speed_std_mps=0.05, speed_scale_std=0.03,
                                  steer_std_rad=math.radians(3.0))
    _, hdg, valid = track_heading(run, geom)
    phi0 = float(hdg[np.argmax(valid)]) if valid.any() else 0.0
    x = np.array([run.gps.xy_m[0, 0], run.gps.xy_m[0, 1], phi0])
    P = np.diag([0.02**2, 0.02**2, math.radians(3.0) ** 2])
    # events: 0 = odometry, 1 = gps, 2 = query (processed in stamp order)
    query_ns = np.asarray(query_ns)
    ev_t = np.concatenate([run.ute.stamp_ns, run.gps.stamp_ns, query_ns])
    ev_k = np.concatenate([
        np.zeros(len(run.ute.stamp_ns), dtype=int), np.ones(len(run.gps.stamp_ns), dtype=int),
        np.full(len(query_ns), 2, dtype=int),
    ])
    ev_i = np.concatenate([
        np.arange(len(run.ute.stamp_ns)), np.arange(len(run.gps.stamp_ns)),
        np.arange(len(query_ns)),
    ])
    order = np.lexsort((ev_k, ev_t))
    n = len(order)
    xs_f = np.zeros((n, 3))  # filtered state after event j
    Ps_f = np.zeros((n, 3, 3))
    xs_p = np.zeros((n, 3))  # predicted state at event j (before its update)
    Ps_p = np.zeros((n, 3, 3))
    Fs = np.tile(np.eye(3), (n, 1, 1))  # transition from event j-1 to j
    t_filter = int(ev_t[order[0]])
    u = (0.0, 0.0)
    for step, j in enumerate(order):
        t = int(ev_t[j])
        dt = (t - t_filter) / NS_PER_S
        if dt > 0.0:
            x_new, F, G = motion_jacobians(x, u[0], u[1], dt, geom)
            P = F @ P @ F.T + G @ noise.q(u[0], dt) @ G.T
            x = x_new
            Fs[step] = F
            t_filter = t
        xs_p[step], Ps_p[step] = x, P
        kind, i = int(ev_k[j]), int(ev_i[j])
        if kind == 0:
            steer = float(run.ute.steer_rad[i])
            u = (axle_speed_mps(float(run.ute.speed_mps[i]), steer, geom), steer)
        elif kind == 1:
            sd = max(float(run.gps.sigma_m[i]), GPS_STD_FLOOR_M)
            res = position_update(x, P, run.gps.xy_m[i], np.eye(2) * sd * sd)
            x, P = res.x, res.P
        xs_f[step], Ps_f[step] = x, P
    xs = xs_f.copy()
    if smooth:
        for step in range(n - 2, -1, -1):
            C = Ps_f[step] @ Fs[step + 1].T @ np.linalg.inv(Ps_p[step + 1])
            d = xs[step + 1] - xs_p[step + 1]
            d[2] = wrap_angle(float(d[2]))
            xs[step] = xs_f[step] + C @ d
            xs[step, 2] = wrap_angle(float(xs[step, 2]))
    out = np.zeros((len(query_ns), 3))
    is_q = ev_k[order] == 2
    out[ev_i[order][is_q]] = xs[is_q]
    return out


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
