"""Laser calibration: range noise from planar fits, missing returns, mixed pixels, and
the laser's time offset against the GPS.

All functions take a :class:`SensorLogs` and return :class:`Estimate` values with a
bootstrap SE over blocks of scans.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.signal import savgol_filter
from scipy.special import chdtri

from protocol.kinematics import slip_angle_rad
from protocol.vehicle import VehicleGeometry
from services.calibration.logs import SensorLogs
from services.calibration.stats import NAN, Estimate, block_sums, ratio_with_se

#: Scans per bootstrap block.
SCAN_BLOCK = 25
#: Beams per planar window, and the ranges and incidence it is taken at.
PLANE_BEAMS = 9
PLANE_RANGE_M = (1.0, 20.0)
PLANE_MIN_COS = 0.3
#: Adjacent beams further apart than this are not on one surface, m.
PLANE_MAX_STEP_M = 0.2
#: A window is planar when its residual RMS is under this many times the median window's.
PLANE_GATE = 3.0
#: Neighbours of a missing return must agree within this for it to count as a dropout, m.
DROPOUT_AGREE_M = 0.2
DROPOUT_MAX_RANGE_M = 20.0
#: Range step that makes an edge (as hw_sim's ``mixed_pixel_jump_m``), and the step two
#: beams of one surface may differ by, m.
EDGE_JUMP_M = 0.5
SMOOTH_M = 0.1
#: Edges are only judged where a surface spans several beams (farther, one beam can be
#: a whole car end seen edge-on), m.
EDGE_MAX_RANGE_M = 15.0
#: Laser time offsets searched against the GPS, s.
TIME_SEARCH_S = 0.25
TIME_STEP_S = 0.005
#: Reflector returns used for the time offset: range limit, assignment radius, and the
#: truncation of a return's squared error.
REFLECTOR_RANGE_M = 25.0
REFLECTOR_ASSIGN_M = 1.0
REFLECTOR_TRUNC_M = 0.5
#: Minimum GPS speed for a track heading, m/s.
TRACK_MIN_SPEED_MPS = 0.5


def range_noise(logs: SensorLogs, n_boot: int, rng: np.random.Generator) -> Estimate:
    """Std of the range noise, m, from lines fitted to windows of :data:`PLANE_BEAMS`
    beams on one surface; quantisation (``q^2 / 12``) removed.

    Per window: total least squares line through the points; the residual of each beam
    is its range minus the range at which its ray meets the line, with 2 dof per window
    spent on the line, so a window's sum of squares is ``sigma^2 chi2(n - 2)``. The
    estimate uses the MEDIAN window (robust to the windows that straddle a corner or a
    curved panel): ``sigma^2 = median(ss) / median(chi2(n - 2))``; windows whose RMS is
    above :data:`PLANE_GATE` times the median window's are left out first.
    """
    r = logs.ranges_m
    k_scans, n = r.shape
    nw = n // PLANE_BEAMS
    if nw == 0 or k_scans == 0:
        return NAN
    rw = r[:, : nw * PLANE_BEAMS].reshape(k_scans, nw, PLANE_BEAMS)
    b = logs.bearings_rad[: nw * PLANE_BEAMS].reshape(nw, PLANE_BEAMS)
    with np.errstate(invalid="ignore"):
        ok = np.all(np.isfinite(rw), axis=2)
        ok &= np.all((rw >= PLANE_RANGE_M[0]) & (rw <= PLANE_RANGE_M[1]), axis=2)
        ok &= np.all(np.abs(np.diff(rw, axis=2)) < PLANE_MAX_STEP_M, axis=2)
    ks, ws = np.nonzero(ok)
    if len(ks) < 20:
        return NAN
    rr = rw[ks, ws]                      # (P, n)
    ux, uy = np.cos(b[ws]), np.sin(b[ws])
    px, py = rr * ux, rr * uy
    cx, cy = px.mean(axis=1, keepdims=True), py.mean(axis=1, keepdims=True)
    dx, dy = px - cx, py - cy
    sxx, syy, sxy = (dx * dx).sum(1), (dy * dy).sum(1), (dx * dy).sum(1)
    ang = 0.5 * np.arctan2(2 * sxy, sxx - syy)   # direction of the line
    nx, ny = -np.sin(ang)[:, None], np.cos(ang)[:, None]
    cos_inc = nx * ux + ny * uy
    good = np.all(np.abs(cos_inc) >= PLANE_MIN_COS, axis=1)
    r_line = (nx * cx + ny * cy) / cos_inc
    res = rr - r_line
    ss = (res * res).sum(axis=1)
    dof = PLANE_BEAMS - 2
    rms = np.sqrt(ss / dof)
    med = float(np.median(rms[good])) if good.any() else math.nan
    keep = good & (rms <= PLANE_GATE * med)
    if keep.sum() < 20:
        return NAN
    q2 = logs.range_quantum_m**2 / 12.0
    chi2_median = float(chdtri(dof, 0.5))
    scan_of = ks[keep]
    ss_k = ss[keep]

    def sigma(sel: np.ndarray) -> float:
        return math.sqrt(max(float(np.median(sel)) / chi2_median - q2, 0.0))

    value = sigma(ss_k)
    blocks = scan_of // SCAN_BLOCK
    nb = int(blocks.max()) + 1
    se = math.nan
    if n_boot > 1 and nb > 1:
        members = [ss_k[blocks == i] for i in range(nb)]
        boot = [sigma(np.concatenate([members[i] for i in rng.integers(0, nb, nb)]))
                for _ in range(n_boot)]
        se = float(np.std(boot))
    return Estimate(value, se, int(keep.sum()))


def dropout_rate(logs: SensorLogs, n_boot: int, rng: np.random.Generator) -> Estimate:
    """Share of beams that report no return although both neighbours hit one surface
    within :data:`DROPOUT_MAX_RANGE_M` (they agree within :data:`DROPOUT_AGREE_M`)."""
    r = logs.ranges_m
    a, c = r[:, :-2], r[:, 2:]
    with np.errstate(invalid="ignore"):
        chance = (np.isfinite(a) & np.isfinite(c) & (np.abs(a - c) < DROPOUT_AGREE_M)
                  & (a < DROPOUT_MAX_RANGE_M))
    chance &= np.isfinite(r[:, 1:-1]) | logs.no_return[:, 1:-1]
    drop = chance & logs.no_return[:, 1:-1]
    return ratio_with_se(drop.sum(axis=1).astype(float), chance.sum(axis=1).astype(float),
                         SCAN_BLOCK, n_boot, rng)


def mixed_pixel_rate(logs: SensorLogs, n_boot: int, rng: np.random.Generator) -> Estimate:
    """Probability that an edge between two surfaces (range step > :data:`EDGE_JUMP_M`)
    puts a beam at a blend of both ranges, as hw_sim's ``mixed_pixel_prob`` (blend
    weight uniform in 0..1).

    Edges are found on five beams ``i-2..i+2`` with smooth pairs on both sides; the
    middle beam is mixed when it lies more than :data:`SMOOTH_M` inside the step and off
    the straight continuation of both sides (a surface at grazing incidence). A clean
    edge shows at two middle beams and counts one half at each; a blend within
    SMOOTH_M of either side cannot be seen, so each edge counts ``1 - 2 SMOOTH_M / step``.
    """
    r = logs.ranges_m
    if r.shape[1] < 5:
        return NAN
    m2, m1, c, p1, p2 = (r[:, i : r.shape[1] - 4 + i] for i in range(5))
    with np.errstate(invalid="ignore"):
        frame = (np.isfinite(m2) & np.isfinite(m1) & np.isfinite(c) & np.isfinite(p1)
                 & np.isfinite(p2) & (np.abs(m1 - m2) < SMOOTH_M) & (np.abs(p2 - p1) < SMOOTH_M))
        step = np.abs(p1 - m1)
        edge = frame & (step > EDGE_JUMP_M) & (np.maximum(m1, p1) < EDGE_MAX_RANGE_M)
        lo, hi = np.minimum(m1, p1), np.maximum(m1, p1)
        # not the next point of either surface (a surface seen at grazing incidence)
        alone = (np.abs(c - (2 * m1 - m2)) > SMOOTH_M) & (np.abs(c - (2 * p1 - p2)) > SMOOTH_M)
        mixed = edge & alone & (c > lo + SMOOTH_M) & (c < hi - SMOOTH_M)
        clean = edge & ((np.abs(c - m1) < SMOOTH_M) | (np.abs(c - p1) < SMOOTH_M))
        visible = np.where(edge, np.maximum(0.0, 1.0 - 2.0 * SMOOTH_M / np.where(edge, step, 1.0)), 0.0)
    weight = np.where(mixed, 1.0, np.where(clean, 0.5, 0.0))
    den = (weight * visible).sum(axis=1)
    return ratio_with_se(mixed.sum(axis=1).astype(float), den, SCAN_BLOCK, n_boot, rng)


def track_pose(logs: SensorLogs, geom: VehicleGeometry, steer_fn: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """GPS laser pose at the fixes: ``(xy (G, 2), phi_rad (G,) unwrapped, moving (G,))``.

    The heading is the track direction (Savitzky-Golay velocity, 7 fixes) minus the laser
    point's side-slip ``atan2(a tan g / L, 1 - b tan g / L)``, with ``g`` the steering
    at each fix (``steer_fn``, default the reading); interpolated across stops.
    """
    t = logs.gps_t_s
    xy = logs.gps_xy_m
    dt = float(np.median(np.diff(t)))
    vx = savgol_filter(xy[:, 0], 7, 2, deriv=1, delta=dt)
    vy = savgol_filter(xy[:, 1], 7, 2, deriv=1, delta=dt)
    g = np.interp(t, logs.odom_t_s, logs.steer_rad) if steer_fn is None else steer_fn
    slip = slip_angle_rad(np.asarray(g, dtype=np.float64), geom)
    ve = np.interp(t, logs.odom_t_s, logs.wheel_speed_mps)
    moving = (np.hypot(vx, vy) >= TRACK_MIN_SPEED_MPS) & (ve > 0.0)
    phi = np.arctan2(vy, vx) - slip
    if moving.sum() < 2:
        return xy, np.zeros(len(t)), moving
    ph = np.unwrap(phi[moving])
    return xy, np.interp(t, t[moving], ph), moving


def laser_time_offset(logs: SensorLogs, geom: VehicleGeometry, n_boot: int, rng: np.random.Generator,
                      steer_at_fix: np.ndarray | None = None) -> Estimate:
    """Offset (s) to add to a scan stamp to put it on the GPS clock.

    Retro-reflector returns (intensity > 0) are projected into the world with the GPS
    pose at ``stamp + dt``; each is assigned to the nearest surveyed reflector; the cost
    is the truncated scatter of each reflector's returns about their median. The
    minimum over a 5 ms grid is refined by a parabola; SE from a bootstrap over blocks of
    scans. NaN when the logs have no surveyed reflectors or no reflector returns.
    """
    if len(logs.reflectors_xy) == 0:
        return NAN
    xy, phi, _ = track_pose(logs, geom, steer_at_fix)
    with np.errstate(invalid="ignore"):
        hit = (logs.intensity > 0) & np.isfinite(logs.ranges_m) & (logs.ranges_m < REFLECTOR_RANGE_M)
    k, j = np.nonzero(hit)
    if len(k) < 30:
        return NAN
    rr = logs.ranges_m[k, j]
    bb = logs.bearings_rad[j]
    ts = logs.scan_t_s[k]
    grid = np.arange(-TIME_SEARCH_S, TIME_SEARCH_S + 1e-9, TIME_STEP_S)

    def project(dt: float) -> tuple[np.ndarray, np.ndarray]:
        tq = ts + dt
        px = np.interp(tq, logs.gps_t_s, xy[:, 0])
        py = np.interp(tq, logs.gps_t_s, xy[:, 1])
        pp = np.interp(tq, logs.gps_t_s, phi)
        return px + rr * np.cos(pp + bb), py + rr * np.sin(pp + bb)

    wx, wy = project(0.0)
    d = np.hypot(wx[:, None] - logs.reflectors_xy[None, :, 0], wy[:, None] - logs.reflectors_xy[None, :, 1])
    owner = np.argmin(d, axis=1)
    near = d[np.arange(len(owner)), owner] < REFLECTOR_ASSIGN_M
    k, owner, rr, bb, ts = k[near], owner[near], rr[near], bb[near], ts[near]
    if len(k) < 30:
        return NAN
    cost = np.zeros((logs.ranges_m.shape[0], len(grid)))  # per scan, per offset
    for gi, dt in enumerate(grid):
        wx, wy = project(float(dt))
        e2 = np.zeros(len(k))
        for p in np.unique(owner):
            m = owner == p
            e2[m] = (wx[m] - np.median(wx[m])) ** 2 + (wy[m] - np.median(wy[m])) ** 2
        np.add.at(cost[:, gi], k, np.minimum(e2, REFLECTOR_TRUNC_M**2))

    def best(c: np.ndarray) -> float:
        i = int(np.argmin(c))
        if 0 < i < len(c) - 1:
            y0, y1, y2 = c[i - 1], c[i], c[i + 1]
            den = y0 - 2 * y1 + y2
            shift = 0.5 * (y0 - y2) / den if den > 0 else 0.0
            return float(grid[i] + np.clip(shift, -1.0, 1.0) * TIME_STEP_S)
        return float(grid[i])

    value = best(cost.sum(axis=0))
    blocks = block_sums(cost, SCAN_BLOCK)
    se = math.nan
    if n_boot > 0 and len(blocks) > 1:
        idx = rng.integers(0, len(blocks), (n_boot, len(blocks)))
        se = float(np.std([best(blocks[i].sum(axis=0)) for i in idx]))
    return Estimate(value, se, int(len(k)))
