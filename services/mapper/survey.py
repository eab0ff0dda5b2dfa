"""Survey: locate a logged run with its RTK GPS and odometry, and map from located runs.

The paper builds the map "from a run with ground truth, then used without it": the
reference trajectory here is that ground truth (its "EKF fusing DGPS, LVDT and
encoder"), for the map builder (:func:`map_from_runs`, ``natnav map build``) and for the
scorers (``natnav eval``, the demo on real data), which also take their initial pose
from it. The track-only parts of the ground truth (heading, side-slip) are in
:mod:`navdata.groundtruth`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from navdata.acfr import AcfrRun
from navdata.groundtruth import track_heading
from protocol.kinematics import axle_speed_mps, motion_jacobians
from protocol.pose2d import wrap_angle
from protocol.vehicle import VehicleGeometry
from services.extractor.features import ScanFeatures
from services.localizer.ekf import position_update
from services.localizer.model import ProcessNoise
from services.mapper.build import BuildParams, PosedScan
from services.mapper.merge import map_from_posed_runs
from services.mapper.store import Landmarks

NS_PER_S = 1e9
#: Floor of the GPS position std used in the reference filter (m).
GPS_STD_FLOOR_M = 0.02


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


def located_scans(run: AcfrRun, feats: Sequence[ScanFeatures], geom: VehicleGeometry | None,
                  poses: np.ndarray | None = None) -> list[PosedScan]:
    """The run's scans at their reference (GPS + odometry) poses, or at ``poses`` (S, 3)
    (a scan whose pose is not finite is left out), with the raw scan for the visibility
    test; ``geom`` is needed only for the reference poses."""
    if poses is None:
        if geom is None:
            raise ValueError("located_scans needs the vehicle geometry or the poses")
        poses = reference_poses(run, geom, run.laser.stamp_ns)
    return [PosedScan(int(run.laser.stamp_ns[k]), poses[k], np.asarray(f.range_m, dtype=float),
                      np.asarray(f.bearing_rad, dtype=float), np.asarray(f.kind, dtype=np.int64),
                      run.laser.range_m[k], run.laser.bearing_rad)
            for k, f in enumerate(feats) if np.isfinite(poses[k]).all()]


def map_from_runs(
    runs: list[tuple[AcfrRun, list[ScanFeatures]]], geom: VehicleGeometry,
    params: BuildParams | None = None,
) -> Landmarks:
    """Map from the features of runs located by their GPS (reference poses): each run
    mapped alone, aligned to the first and fused (:mod:`services.mapper.merge`), with
    every landmark's in-view / seen counts and existence probability."""
    return map_from_posed_runs([located_scans(run, feats, geom) for run, feats in runs], params,
                               names=[f"run {run.number}" for run, _ in runs])
