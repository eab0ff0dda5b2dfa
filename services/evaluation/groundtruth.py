"""Reference poses from RTK GPS: the paper's "EKF fusing DGPS, LVDT and encoder".

The GPS antenna is at the laser, so a fix observes the state's position directly.
The heading reference for scoring is the GPS track angle corrected for the laser
point's side-slip (data README): ``phi = track - atan2(a tan g / L, 1 - b tan g / L)``
(minus pi while reversing: the encoder speed is signed).
"""

from __future__ import annotations

import math

import numpy as np

from services.evaluation.acfr import AcfrRun
from services.localizer.ekf import motion_jacobians, position_update, wrap_angle, wrap_angles
from services.localizer.model import ProcessNoise, VehicleGeometry

NS_PER_S = 1e9
#: Floor of the GPS position std used in the reference filter (m).
GPS_STD_FLOOR_M = 0.02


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
    slip = np.array([geom.slip_angle_rad(float(g)) for g in steer])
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
            u = (geom.axle_speed_mps(float(run.ute.speed_mps[i]), steer), steer)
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
