"""Vectorised 2-D ray casting: every beam against every segment and circle at once.

Pure numpy, no I/O. Used by the simulated laser (:mod:`hw_sim.sensors`) and tested
against analytic distances.
"""

from __future__ import annotations

import numpy as np

from protocol.pose2d import wrap_angles

#: Hits closer than this along a ray are ignored (the ray's own origin), m.
MIN_HIT_M = 1e-6


def _cull_segments(
    origin_xy: np.ndarray, segments: np.ndarray, one_sided: np.ndarray | None, max_range_m: float
) -> np.ndarray:
    """Indices of segments that can be hit: within range and (if one-sided) facing the origin."""
    p1 = segments[:, 0:2]
    e = segments[:, 2:4] - p1
    w = origin_xy - p1
    len2 = np.einsum("ij,ij->i", e, e)
    u = np.clip(np.einsum("ij,ij->i", w, e) / np.where(len2 > 0, len2, 1.0), 0.0, 1.0)
    closest = p1 + u[:, None] * e - origin_xy
    keep = np.einsum("ij,ij->i", closest, closest) <= max_range_m * max_range_m
    if one_sided is not None:
        # Outward normal of a CCW polygon edge is (e_y, -e_x): the origin must be in front.
        facing = (w[:, 0] * e[:, 1] - w[:, 1] * e[:, 0]) > 0.0
        keep &= facing | ~one_sided
    return np.flatnonzero(keep)


def _uniform_step(ang: np.ndarray) -> float | None:
    """The common step of evenly spaced increasing angles (a laser scan), else None."""
    if len(ang) < 2:
        return None
    d = np.diff(ang)
    step = float(d[0])
    if step <= 0 or np.abs(d - step).max() > 1e-9 or step * (len(ang) - 1) > np.pi + 1e-9:
        return None
    return step


def _segments_dense(
    o: np.ndarray, dx: np.ndarray, dy: np.ndarray, s: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Every ray against every segment: (N,) nearest t (inf = none), (N,) segment (-1 = none)."""
    n = len(dx)
    ex = (s[:, 2] - s[:, 0])[None, :]
    ey = (s[:, 3] - s[:, 1])[None, :]
    wx = (s[:, 0] - o[0])[None, :]
    wy = (s[:, 1] - o[1])[None, :]
    dxc = dx[:, None]
    dyc = dy[:, None]
    denom = dxc * ey - dyc * ex
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / denom
        t = (wx * ey - wy * ex) * inv
        u = (wx * dyc - wy * dxc) * inv
    ok = (t > MIN_HIT_M) & (u >= 0.0) & (u <= 1.0)
    t = np.where(ok, t, np.inf)
    j = np.argmin(t, axis=1)
    tj = t[np.arange(n), j]
    return tj, np.where(np.isfinite(tj), j, -1)


def _segments_windowed(
    o: np.ndarray, ang: np.ndarray, step: float, s: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Like :func:`_segments_dense` for evenly spaced rays, testing each segment only
    against the rays inside the bearing interval it subtends (plus one ray of margin)."""
    n = len(ang)
    mid = float(ang[0]) + 0.5 * step * (n - 1)
    b1 = np.arctan2(s[:, 1] - o[1], s[:, 0] - o[0]) - mid
    b2 = np.arctan2(s[:, 3] - o[1], s[:, 2] - o[0]) - mid
    b1 = wrap_angles(b1)
    b2 = wrap_angles(b2)
    lo = np.minimum(b1, b2)
    hi = np.maximum(b1, b2)
    wraps = hi - lo > np.pi  # the segment passes behind: its interval is [hi, lo + 2 pi]
    first = float(ang[0]) - mid
    # interval(s) in beam units; a wrapping one is split in [hi, pi] and [-pi, lo]
    starts = np.concatenate([np.where(wraps, hi, lo), lo[wraps] * 0 - np.pi])
    ends = np.concatenate([np.where(wraps, np.pi, hi), lo[wraps]])
    owner = np.concatenate([np.arange(len(s)), np.flatnonzero(wraps)])
    j0 = np.clip(np.floor((starts - first) / step).astype(np.int64) - 1, 0, n)
    j1 = np.clip(np.ceil((ends - first) / step).astype(np.int64) + 1, -1, n - 1)
    counts = np.maximum(j1 - j0 + 1, 0)
    total = int(counts.sum())
    best = np.full(n, np.inf)
    which = np.full(n, -1, dtype=np.int64)
    if total == 0:
        return best, which
    seg_i = np.repeat(owner, counts)
    offsets = np.repeat(np.cumsum(counts) - counts, counts)
    beam = np.repeat(j0, counts) + (np.arange(total) - offsets)
    a = ang[beam]
    dxb, dyb = np.cos(a), np.sin(a)
    ss = s[seg_i]
    ex = ss[:, 2] - ss[:, 0]
    ey = ss[:, 3] - ss[:, 1]
    wx = ss[:, 0] - o[0]
    wy = ss[:, 1] - o[1]
    denom = dxb * ey - dyb * ex
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / denom
        t = (wx * ey - wy * ex) * inv
        u = (wx * dyb - wy * dxb) * inv
    ok = (t > MIN_HIT_M) & (u >= 0.0) & (u <= 1.0)
    t, beam, seg_i = t[ok], beam[ok], seg_i[ok]
    np.minimum.at(best, beam, t)
    winner = t == best[beam]
    which[beam[winner]] = seg_i[winner]
    return best, which


def cast_rays(
    origin_xy: np.ndarray,
    angles_rad: np.ndarray,
    segments: np.ndarray,
    circles: np.ndarray,
    max_range_m: float,
    one_sided: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Range of the first hit of each ray from one origin.

    Args:
        origin_xy: (2,) ray origin, m (world frame).
        angles_rad: (N,) world-frame direction of each ray, rad (CCW from +x).
        segments: (S, 4) ``[x1, y1, x2, y2]`` line segments, m.
        circles: (C, 3) ``[cx, cy, r]`` discs, m.
        max_range_m: rays that hit nothing closer report ``inf``.
        one_sided: optional (S,) bool; True marks an edge of a closed CCW polygon that
            can only be hit from its outside (lets the caster skip back faces).

    Returns:
        ``(range_m, hit)``: (N,) float64 range to the first hit (``inf`` for none) and
        (N,) int64 index of what was hit: ``0..S-1`` a segment, ``S..S+C-1`` a circle,
        ``-1`` nothing.
    """
    o = np.asarray(origin_xy, dtype=np.float64).reshape(2)
    ang = np.asarray(angles_rad, dtype=np.float64)
    n = ang.shape[0]
    seg = np.asarray(segments, dtype=np.float64).reshape(-1, 4)
    cir = np.asarray(circles, dtype=np.float64).reshape(-1, 3)
    dx = np.cos(ang)
    dy = np.sin(ang)
    best = np.full(n, np.inf)
    hit = np.full(n, -1, dtype=np.int64)

    if len(seg):
        idx = _cull_segments(o, seg, one_sided, max_range_m)
        if len(idx):
            step = _uniform_step(ang)
            if step is None:
                t_seg, j_seg = _segments_dense(o, dx, dy, seg[idx])
            else:
                t_seg, j_seg = _segments_windowed(o, ang, step, seg[idx])
            better = t_seg < best
            best = np.where(better, t_seg, best)
            hit = np.where(better, idx[np.maximum(j_seg, 0)], hit)

    if len(cir):
        f = cir[:, 0:2] - o  # centre relative to origin
        dist2 = np.einsum("ij,ij->i", f, f)
        r2 = cir[:, 2] ** 2
        reach = max_range_m + cir[:, 2]
        idx = np.flatnonzero((dist2 > r2) & (dist2 <= reach * reach))
        if len(idx):
            fx = f[idx, 0][None, :]
            fy = f[idx, 1][None, :]
            b = dx[:, None] * fx + dy[:, None] * fy  # projection of centre on the ray
            disc = b * b - (dist2[idx] - r2[idx])[None, :]
            with np.errstate(invalid="ignore"):
                t = b - np.sqrt(disc)
            t = np.where((disc >= 0.0) & (t > MIN_HIT_M), t, np.inf)
            j = np.argmin(t, axis=1)
            tj = t[np.arange(n), j]
            better = tj < best
            best = np.where(better, tj, best)
            hit = np.where(better, len(seg) + idx[j], hit)

    best = np.where(best <= max_range_m, best, np.inf)
    hit = np.where(np.isfinite(best), hit, -1)
    return best, hit
