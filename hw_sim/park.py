"""A trunks-and-poles park for long-route SLAM: a world, a drive and its sensor data in
the SLAM dataset format (:mod:`navdata.slamcsv`), pure and seeded.

The kind of data of a utility vehicle driving loops in a park (ACFR's Victoria Park
kind): wheel-encoder and steering odometry at 40 Hz, tree-trunk detections (range,
bearing, diameter) at 5 Hz, non-RTK GPS with gaps.

- **World**: trunks (radius log-normal, median 0.15 m) and poles (0.04-0.08 m) placed by
  a Poisson process thinned to a minimum spacing, in a band beside a closed smooth loop
  (a periodic cubic spline through jittered points of an ellipse); none on the road.
- **Drive**: pure pursuit along the loop (``laps`` times, every lap offset sideways by
  ``lap_offset_m``), speed limited by lateral acceleration; the true motion is
  Eq. 1 integrated exactly (:mod:`hw_sim.vehicle`).
- **Odometry errors** (not the filter's model): encoder scale error and a Gauss-Markov
  slip, white speed noise; steering gain error, bias and white noise.
- **Detections**: trunks within ``max_range_m`` in the front half plane, not hidden
  behind a nearer trunk; detection probability falling with range; range/bearing noise
  growing with the radius, plus a per-trunk, view-dependent centre offset (trunks are not
  circles: errors correlated over a pass, as on real data); diameter with noise;
  spurious detections (Poisson per scan); covariance NOT written (the detector model's
  is the reader's business: ``diameter_m`` is given).
- **GPS** at 1 Hz: a Gauss-Markov bias plus white noise, gaps (``gps_gap_share`` of the
  time in 10-90 s pieces), rare multipath outliers.
- **Truth**: the laser pose at every scan (``truth.csv``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial import cKDTree

from hw_sim.scenario import EncoderSpec, SteeringSpec, load_sensor_block
from hw_sim.vehicle import DriveProfile, integrate
from navdata.slamcsv import NS_PER_S, Scan, SlamData
from protocol.kinematics import wheel_speed_mps
from protocol.pose2d import wrap_angles
from protocol.vehicle import VehicleGeometry, default_geometry


@dataclass(frozen=True)
class ParkParams:
    """A park, a drive and the sensors (units in the names)."""

    seed: int = 1
    loop_length_m: float = 2000.0
    laps: int = 1
    lap_offset_m: float = 3.0
    tree_density_per_m2: float = 1.0 / 110.0
    band_min_m: float = 3.5
    band_max_m: float = 40.0
    min_spacing_m: float = 1.5
    pole_share: float = 0.1
    cruise_speed_mps: float = 3.0
    max_lateral_accel_mps2: float = 1.0
    lookahead_m: float = 6.0
    odometry_rate_hz: float = 40.0
    scan_rate_hz: float = 5.0
    gps_rate_hz: float = 1.0
    encoder_scale_error: float = 0.01
    slip_std: float = 0.01
    slip_tau_s: float = 2.0
    speed_noise_mps: float = 0.02
    steer_gain_error: float = 0.02
    steer_bias_rad: float = math.radians(0.3)
    steer_noise_rad: float = math.radians(0.3)
    steer_quadratic_per_rad: float = 0.0
    steer_cubic_per_rad2: float = 0.0
    steer_drift_std_rad: float = 0.0
    steer_drift_tau_s: float = 4.0
    max_range_m: float = 30.0
    detect_probability: float = 0.92
    range_noise_m: float = 0.04
    range_noise_per_radius: float = 0.15
    bearing_noise_rad: float = math.radians(0.3)
    shape_offset_per_radius: float = 0.15
    spurious_per_scan: float = 0.5
    gps_std_m: float = 1.0
    gps_bias_std_m: float = 1.5
    gps_bias_tau_s: float = 60.0
    gps_gap_share: float = 0.25
    gps_outlier_share: float = 0.01


def odometry_errors(sensors: str) -> dict[str, float]:
    """The odometry errors of a sensor block (``hw_sim/sensors/<name>.toml``, e.g. the
    ``acfr_carpark_2001`` block ``natnav calibrate`` measured on the real vehicle) as
    :class:`ParkParams` fields: encoder scale error, slip, speed noise; steering gain,
    bias, quadratic and cubic terms, noise and drift.

    Raises:
        ScenarioError: no such block, or a bad one.
    """
    block = load_sensor_block(sensors)
    en = {**EncoderSpec().__dict__, **block.get("encoder", {})}
    st = {**SteeringSpec().__dict__, **block.get("steering", {})}
    return {
        "encoder_scale_error": float(en["scale_error"]) + float(en["slip_fraction"]),
        "slip_std": float(en["slip_std"]), "slip_tau_s": max(float(en["slip_tau_s"]), 1e-3),
        "speed_noise_mps": float(en["speed_noise_mps"]),
        "steer_gain_error": float(st["gain_error"]), "steer_bias_rad": float(st["bias_rad"]),
        "steer_quadratic_per_rad": float(st["quadratic_per_rad"]),
        "steer_cubic_per_rad2": float(st["cubic_per_rad2"]),
        "steer_noise_rad": float(st["noise_rad"]),
        "steer_drift_std_rad": float(st["drift_std_rad"]),
        "steer_drift_tau_s": float(st["drift_tau_s"]),
    }


@dataclass(frozen=True)
class Park:
    """A generated park: the dataset plus the world it came from."""

    data: SlamData
    trees_xy_m: np.ndarray
    trees_radius_m: np.ndarray
    route_length_m: float


def loop_path(p: ParkParams, rng: np.random.Generator, step_m: float = 0.5) -> np.ndarray:
    """(N, 2) closed smooth loop of about ``loop_length_m`` (first point not repeated)."""
    n_ctrl = 14
    ang = np.linspace(0.0, 2.0 * np.pi, n_ctrl, endpoint=False)
    rad = 1.0 + 0.18 * rng.standard_normal(n_ctrl)
    pts = np.column_stack([1.6 * rad * np.cos(ang), rad * np.sin(ang)])
    pts = np.vstack([pts, pts[:1]])
    u = np.linspace(0.0, 1.0, n_ctrl + 1)
    cs = CubicSpline(u, pts, bc_type="periodic")
    fine = cs(np.linspace(0.0, 1.0, 4000, endpoint=False))
    seg = np.hypot(*np.diff(np.vstack([fine, fine[:1]]), axis=0).T)
    scale = p.loop_length_m / seg.sum()
    fine = fine * scale
    cum = np.concatenate([[0.0], np.cumsum(seg * scale)])
    s = np.arange(0.0, cum[-1], step_m)
    closed = np.vstack([fine, fine[:1]])
    return np.column_stack([np.interp(s, cum, closed[:, 0]), np.interp(s, cum, closed[:, 1])])


def _offset(path: np.ndarray, d_m: float) -> np.ndarray:
    t = np.gradient(np.vstack([path[-1:], path, path[:1]]), axis=0)[1:-1]
    t /= np.hypot(t[:, 0], t[:, 1])[:, None]
    return path + d_m * np.column_stack([-t[:, 1], t[:, 0]])


def trees(p: ParkParams, path: np.ndarray, rng: np.random.Generator
          ) -> tuple[np.ndarray, np.ndarray]:
    """(T, 2) positions and (T,) radii of the trunks and poles beside ``path``."""
    lo, hi = path.min(axis=0) - p.band_max_m, path.max(axis=0) + p.band_max_m
    area = float(np.prod(hi - lo))
    n = rng.poisson(p.tree_density_per_m2 * area * 1.3)
    xy = lo + rng.random((n, 2)) * (hi - lo)
    dist, _ = cKDTree(path).query(xy)
    xy = xy[(dist >= p.band_min_m) & (dist <= p.band_max_m)]
    # thin to the minimum spacing (greedy, random order) and to the density
    keep: list[int] = []
    tree = cKDTree(xy)
    taken = np.zeros(len(xy), dtype=bool)
    for i in rng.permutation(len(xy)):
        if taken[i]:
            continue
        keep.append(int(i))
        taken[tree.query_ball_point(xy[i], p.min_spacing_m)] = True
    xy = xy[np.array(keep, dtype=np.int64)]
    band_area = float(np.sum(np.ones(len(path)))) * 0.5 * 2 * (p.band_max_m - p.band_min_m)
    want = int(p.tree_density_per_m2 * band_area)
    if len(xy) > want:
        xy = xy[rng.choice(len(xy), want, replace=False)]
    radius = np.clip(0.15 * np.exp(0.4 * rng.standard_normal(len(xy))), 0.06, 0.6)
    poles = rng.random(len(xy)) < p.pole_share
    radius[poles] = rng.uniform(0.04, 0.08, int(poles.sum()))
    return xy, radius


def pure_pursuit(p: ParkParams, route: np.ndarray, geom: VehicleGeometry,
                 dt_s: float = 0.02) -> DriveProfile:
    """Speed and steering knots that follow ``route`` (rear axle) with pure pursuit."""
    L = geom.wheelbase_m
    seg = np.hypot(*np.diff(route, axis=0).T)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    heading = np.arctan2(route[1, 1] - route[0, 1], route[1, 0] - route[0, 0])
    x, y, phi = float(route[0, 0]), float(route[0, 1]), float(heading)
    tree = cKDTree(route)
    t, v_cmd, steer = [0.0], [0.0], [0.0]
    i_near, v = 0, 0.0
    while cum[i_near] < cum[-1] - p.lookahead_m:
        _, near = tree.query([x, y], k=8)
        cands = [int(j) for j in np.atleast_1d(near) if i_near - 20 <= j <= i_near + 40]
        i_near = max(cands) if cands else i_near + 1
        s_target = cum[i_near] + p.lookahead_m
        j = int(np.searchsorted(cum, s_target))
        j = min(j, len(route) - 1)
        dx, dy = route[j, 0] - x, route[j, 1] - y
        alpha = math.atan2(dy, dx) - phi
        alpha = math.atan2(math.sin(alpha), math.cos(alpha))
        ld = max(math.hypot(dx, dy), 1e-3)
        g = math.atan2(2.0 * L * math.sin(alpha), ld)
        g = max(min(g, 0.5), -0.5)
        kappa = abs(math.tan(g)) / L
        v_max = min(p.cruise_speed_mps, math.sqrt(p.max_lateral_accel_mps2 / max(kappa, 1e-6)))
        v = min(v + 1.0 * dt_s, v_max) if v < v_max else max(v - 1.5 * dt_s, v_max)
        w = v * math.tan(g) / L
        x += v * math.cos(phi) * dt_s
        y += v * math.sin(phi) * dt_s
        phi += w * dt_s
        t.append(t[-1] + dt_s)
        v_cmd.append(v)
        steer.append(g)
    # stop smoothly
    for _ in range(int(v / (1.5 * dt_s)) + 1):
        v = max(v - 1.5 * dt_s, 0.0)
        t.append(t[-1] + dt_s)
        v_cmd.append(v)
        steer.append(steer[-1])
    return DriveProfile(np.array(t), np.array(v_cmd), np.array(steer))


def _gauss_markov(rng: np.random.Generator, n: int, dt_s: float, std: float, tau_s: float
                  ) -> np.ndarray:
    a = math.exp(-dt_s / tau_s)
    w = rng.standard_normal(n) * std * math.sqrt(1.0 - a * a)
    out = np.empty(n)
    acc = rng.standard_normal() * std
    for i in range(n):
        acc = a * acc + w[i]
        out[i] = acc
    return out


def generate(p: ParkParams | None = None, geom: VehicleGeometry | None = None) -> Park:
    """A park, a drive through it and the dataset its sensors give."""
    p = p or ParkParams()
    geom = geom or default_geometry()
    rng = np.random.default_rng(p.seed)
    path = loop_path(p, rng)
    xy_t, rad_t = trees(p, path, rng)
    route = np.vstack([_offset(path, k * p.lap_offset_m) for k in range(p.laps)]
                      + [path[:40]])
    drive = pure_pursuit(p, route, geom)
    start = (float(route[0, 0]), float(route[0, 1]),
             math.atan2(route[1, 1] - route[0, 1], route[1, 0] - route[0, 0]))
    # start pose given for the rear axle path: move to the laser point
    c, s = math.cos(start[2]), math.sin(start[2])
    laser0 = (start[0] + geom.laser_ahead_m * c - geom.laser_left_m * s,
              start[1] + geom.laser_ahead_m * s + geom.laser_left_m * c, start[2])
    traj = integrate(drive, geom, laser0)
    T = drive.duration_s
    # odometry
    t_o = np.arange(0.0, T, 1.0 / p.odometry_rate_hz)
    v_true, g_true = drive.inputs_at(t_o)
    slip = _gauss_markov(rng, len(t_o), 1.0 / p.odometry_rate_hz, p.slip_std, p.slip_tau_s)
    ve = wheel_speed_mps(v_true, g_true, geom) * (1.0 + p.encoder_scale_error + slip)
    ve = ve + p.speed_noise_mps * rng.standard_normal(len(t_o)) * (np.abs(v_true) > 0.01)
    g_meas = (g_true * (1.0 + p.steer_gain_error) + p.steer_bias_rad
              + p.steer_quadratic_per_rad * g_true**2 + p.steer_cubic_per_rad2 * g_true**3
              + p.steer_noise_rad * rng.standard_normal(len(t_o)))
    if p.steer_drift_std_rad > 0.0:  # (no draw without: the default parks stay as they were)
        g_meas = g_meas + _gauss_markov(rng, len(t_o), 1.0 / p.odometry_rate_hz,
                                        p.steer_drift_std_rad, p.steer_drift_tau_s)
    # scans
    t_s = np.arange(0.5, T, 1.0 / p.scan_rate_hz)
    poses = traj.laser_at(t_s)
    kd = cKDTree(xy_t)
    phase = rng.uniform(0.0, 2.0 * np.pi, (len(xy_t), 2))
    scans: list[Scan] = []
    for k, (t, pose) in enumerate(zip(t_s, poses, strict=True)):
        scans.append(_scan(p, rng, int(round(t * NS_PER_S)), pose, xy_t, rad_t, kd, phase))
        del k
    # gps
    t_g = np.arange(0.0, T, 1.0 / p.gps_rate_hz)
    true_g = traj.laser_at(t_g)[:, :2]
    bias = np.column_stack([_gauss_markov(rng, len(t_g), 1.0 / p.gps_rate_hz, p.gps_bias_std_m,
                                          p.gps_bias_tau_s) for _ in range(2)])
    gxy = true_g + bias + p.gps_std_m * rng.standard_normal((len(t_g), 2))
    out = rng.random(len(t_g)) < p.gps_outlier_share
    gxy[out] += rng.uniform(8.0, 20.0, (int(out.sum()), 1)) * _unit(rng, int(out.sum()))
    have = np.ones(len(t_g), dtype=bool)
    covered = 0.0
    while covered < p.gps_gap_share * T:
        length = rng.uniform(10.0, 90.0)
        t0 = rng.uniform(0.0, T)
        have &= ~((t_g >= t0) & (t_g < t0 + length))
        covered += length
    std = math.hypot(p.gps_std_m, p.gps_bias_std_m)
    data = SlamData(
        np.round(t_o * NS_PER_S).astype(np.int64), ve, g_meas, False, scans,
        np.round(t_g[have] * NS_PER_S).astype(np.int64), gxy[have],
        np.full(int(have.sum()), std),
        np.round(t_s * NS_PER_S).astype(np.int64), poses,
        {"description": f"simulated park (hw_sim.park, seed {p.seed}): "
                        f"{p.laps} x {p.loop_length_m:.0f} m loop, {len(xy_t)} trunks/poles",
         "vehicle_profile": "acfr_ute",
         "initial_pose": [round(laser0[0], 4), round(laser0[1], 4),
                          round(math.degrees(laser0[2]), 5)],
         # the start is the truth's (to its rounding): the SLAM frame has no error of
         # its own (a floor for the solver, m, m, deg)
         "initial_std": [0.001, 0.001, 0.01]},
    )
    length = float(np.sum(np.hypot(*np.diff(route, axis=0).T)))
    return Park(data, xy_t, rad_t, length)


def _unit(rng: np.random.Generator, n: int) -> np.ndarray:
    a = rng.uniform(0.0, 2.0 * np.pi, n)
    return np.column_stack([np.cos(a), np.sin(a)])


def _scan(p: ParkParams, rng: np.random.Generator, stamp_ns: int, pose: np.ndarray,
          xy_t: np.ndarray, rad_t: np.ndarray, kd: cKDTree, phase: np.ndarray) -> Scan:
    idx = np.array(kd.query_ball_point(pose[:2], p.max_range_m + 1.0), dtype=np.int64)
    rngs = np.zeros(0)
    brgs = np.zeros(0)
    dias = np.zeros(0)
    if idx.size:
        d = xy_t[idx] - pose[:2]
        dist = np.hypot(d[:, 0], d[:, 1])
        brg = wrap_angles(np.arctan2(d[:, 1], d[:, 0]) - pose[2])
        rad = rad_t[idx]
        ok = (dist > rad + 0.5) & (dist <= p.max_range_m) & (np.abs(brg) <= 0.5 * np.pi)
        idx, dist, brg, rad = idx[ok], dist[ok], brg[ok], rad[ok]
        order = np.argsort(dist)
        idx, dist, brg, rad = idx[order], dist[order], brg[order], rad[order]
        half = np.arcsin(np.minimum(rad / dist, 1.0))
        visible = np.ones(len(idx), dtype=bool)
        for i in range(len(idx)):
            near = slice(0, i)
            if i and np.any(np.abs(wrap_angles(brg[near] - brg[i])) < half[near] + 0.3 * half[i]):
                visible[i] = False
        pd = p.detect_probability * (1.0 - 0.5 * (dist / p.max_range_m) ** 4)
        det = visible & (rng.random(len(idx)) < pd)
        idx, dist, brg, rad = idx[det], dist[det], brg[det], rad[det]
        # the centre a detector finds moves with the view (trunks are not circles)
        view = np.arctan2(pose[1] - xy_t[idx, 1], pose[0] - xy_t[idx, 0])
        off = p.shape_offset_per_radius * rad[:, None] * np.column_stack(
            [np.cos(2.0 * view + phase[idx, 0]), np.sin(view + phase[idx, 1])])
        c = xy_t[idx] + off - pose[:2]
        dist = np.hypot(c[:, 0], c[:, 1])
        brg = wrap_angles(np.arctan2(c[:, 1], c[:, 0]) - pose[2])
        sr = np.hypot(p.range_noise_m, p.range_noise_per_radius * rad)
        rngs = dist + sr * rng.standard_normal(len(idx))
        brgs = wrap_angles(brg + p.bearing_noise_rad * rng.standard_normal(len(idx)))
        dias = np.maximum(2.0 * rad * (1.0 + 0.1 * rng.standard_normal(len(idx)))
                          + dist * math.radians(0.5) * rng.standard_normal(len(idx)), 0.02)
    n_sp = rng.poisson(p.spurious_per_scan)
    if n_sp:
        rngs = np.concatenate([rngs, rng.uniform(2.0, p.max_range_m, n_sp)])
        brgs = np.concatenate([brgs, rng.uniform(-0.5 * np.pi, 0.5 * np.pi, n_sp)])
        dias = np.concatenate([dias, rng.uniform(0.05, 0.5, n_sp)])
    m = len(rngs)
    return Scan(stamp_ns, rngs, brgs, np.full((m, 2, 2), np.nan), dias)
