"""An independent reference of the paper's CSS (Section 2.1.1, A1-A5, and Appendix A),
written from the paper's text. It imports nothing from ``services.extractor``: it takes
its settings as plain numbers (:class:`OracleSettings`) and computes everything itself,
the obvious way (loops over segments, scales and extrema; closed-form convolutions
evaluated with numpy over a grid of arc length).

What the paper fixes, followed literally:
- A2: the parameter is the cumulative chord length d_i = |p_i - p_{i-1}|, s_i =
  sum d_j / D_p; the curve between scan points is the straight chord (the only curve
  through the points that the chord-length parametrisation defines).
- A3/App. A: X(s, sigma) = x (x) g, X' = x (x) g', X'' = x (x) g'' with the continuous
  Gaussian g(s, sigma) = exp(-s^2 / 2 sigma^2) / (sigma sqrt(2 pi)). For the polyline
  these are closed forms: x' is piecewise constant (slope b_k on chord k) and x'' a sum
  of Dirac impulses (b_k - b_{k-1}) at the vertices, so
  X'(s) = sum_k b_k [Phi((s - u_k)/sigma) - Phi((s - u_{k+1})/sigma)] and
  X''(s) = sum_k (b_k - b_{k-1}) g(s - u_k) (Phi the normal CDF). No sampling, no
  truncation, no resampling.
- A4: |kappa_i| > |kappa_{i+-1}| and > |kappa_{i+-2}| (the two neighbours each side).
- A5: identification at coarse scale, localisation at sigma_min, and "if a choice needs
  to be made between two extrema at the next finer scale, the extremum with the higher
  curvature value is chosen"; with "above_tr", every dominant point above sigma_tr is
  tracked (Section 2.2).

Choices the paper leaves open (each named; the core was not read to make them):
- C1 curvature formula: Appendix A gives kappa = (x'y'' - y'x'') / (x'^2 + y'^2)^(3/2)
  and then drops the denominator for unit speed (Eq. A.1/A.2). Smoothing shrinks a curve
  (|X'| < 1), so A.2 would scale kappa by |X'|^3; the oracle keeps the full formula.
- C2 ends: the convolution needs x(s) beyond the segment. The segment is extended by
  point reflection through its end points (x(-u) = 2 x(0) - x(u)), repeated until it
  reaches 8 sigma_max beyond each end: a straight end stays straight.
- C3 the points i of the extremum rule: the paper's scan points are up to 26 cm apart at
  30 m, more than sigma_min, so the rule is applied to kappa(s, sigma) evaluated on a
  grid of arc length with step ``grid_m`` (1 cm) over each segment. The rule then
  compares neighbours 1 and 2 grid steps away.
- C4 units of sigma: "arc_m" (metres of arc length, sigma = s * D_p) or "normalised"
  (the paper's s in [0, 1]).
- C5 scales: ``n_scales`` geometrically spaced from sigma_min to sigma_max.
- C6 segmentation (A1): a new segment starts where more than ``max_gap_beams`` invalid
  beams separate two valid ones or their points are more than
  ``seg_abs_m + seg_rel * min(r_a, r_b)`` apart; valid: min_range_m <= r < max_range_m.
  Segments of fewer than ``min_curve_points`` points are not curves; with
  ``small_objects``, segments whose bounding-box diagonal is <= ``small_extent_m`` (and
  that have >= ``small_min_points`` points) are poles, not curves.
- C7 which extrema count: sigma |kappa| >= ``extremum_floor`` (sigma in metres), and at
  least ``end_margin_sigma`` sigma (and 2 grid steps) from a segment end.
- C8 identification: an extremum starts a track when sigma |kappa| >= ``min_kappa_sigma``;
  at sigma_max ("sigma_max"), or at every scale >= sigma_tr for extrema that no track
  from a coarser scale reached ("above_tr").
- C9 tracking: a track moves to the highest-|kappa| extremum of the next finer scale
  within ``track_gate_sigma`` sigma (of the coarser scale) of it, and stays where it is
  when there is none; tracks that end on the same extremum are one dominant point,
  identified at the coarsest of their scales.
- C10 localisation: the dominant point is the scan polyline's point at the tracked s at
  sigma_min (a grid point: within half a grid step).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.special import ndtr


@dataclass(frozen=True)
class OracleSettings:
    """The numbers the oracle needs (same names as the extractor's parameters)."""

    sigma_unit: str
    sigma_min: float
    sigma_tr: float
    sigma_max: float
    n_scales: int
    identify: str
    end_margin_sigma: float
    min_kappa_sigma: float
    extremum_floor: float
    track_gate_sigma: float
    min_range_m: float
    max_range_m: float
    seg_abs_m: float
    seg_rel: float
    max_gap_beams: int
    min_curve_points: int
    small_objects: bool
    small_extent_m: float
    small_min_points: int
    grid_m: float = 0.01

    @classmethod
    def of(cls, params: Any, **changes: Any) -> OracleSettings:
        """Copy the fields of any object that has them (e.g. a CssParams), by name."""
        names = [f for f in cls.__dataclass_fields__ if f != "grid_m"]
        vals = {n: getattr(params, n) for n in names}
        vals.update(changes)
        return cls(**vals)


def scan_segments(ranges_m: Any, angles_rad: Any, o: OracleSettings) -> list[list[tuple[float, float]]]:
    """A1 / C6: the scan's points cut into segments, in beam order."""
    segs: list[list[tuple[float, float]]] = []
    cur: list[tuple[float, float]] = []
    last_j, last_r = -1, 0.0
    for j in range(len(ranges_m)):
        r = float(ranges_m[j])
        if not (r == r and r > 0.0 and o.min_range_m <= r < o.max_range_m):
            continue
        a = float(angles_rad[j])
        p = (r * math.cos(a), r * math.sin(a))
        if cur:
            gap = j - last_j - 1
            d = math.hypot(p[0] - cur[-1][0], p[1] - cur[-1][1])
            if gap > o.max_gap_beams or d > o.seg_abs_m + o.seg_rel * min(r, last_r):
                segs.append(cur)
                cur = []
        cur.append(p)
        last_j, last_r = j, r
    if cur:
        segs.append(cur)
    return segs


def _extended(u: list[float], pts: list[tuple[float, float]], reach: float) -> tuple[list[float], list[tuple[float, float]]]:
    """C2: point-reflect the polyline (u_k, p_k) at both ends until it covers reach."""
    uu, pp = list(u), list(pts)
    length = u[-1] - u[0]
    while uu[0] > u[0] - reach or uu[-1] < u[-1] + reach:
        u0, p0 = uu[0], pp[0]
        left_u = [2 * u0 - v for v in reversed(uu[1:])]
        left_p = [(2 * p0[0] - q[0], 2 * p0[1] - q[1]) for q in reversed(pp[1:])]
        u1, p1 = uu[-1], pp[-1]
        right_u = [2 * u1 - v for v in reversed(uu[:-1])]
        right_p = [(2 * p1[0] - q[0], 2 * p1[1] - q[1]) for q in reversed(pp[:-1])]
        uu = left_u + uu + right_u
        pp = left_p + pp + right_p
        if length <= 0.0:
            break
    return uu, pp


def curvature(u: list[float], pts: list[tuple[float, float]], s: np.ndarray, sigma: float) -> np.ndarray:
    """Appendix A in closed form for the (extended) polyline: |kappa(s, sigma)| at the
    arc lengths ``s`` (C1). Chords of zero length are skipped."""
    uk = np.asarray(u)
    p = np.asarray(pts)
    du = np.diff(uk)
    keep = du > 0.0
    b = np.diff(p, axis=0)[keep] / du[keep][:, None]  # (K, 2) slopes dx/du, dy/du
    a0, a1 = uk[:-1][keep], uk[1:][keep]
    z = (s[:, None] - a0[None, :]) / sigma
    mass = ndtr(z) - ndtr((s[:, None] - a1[None, :]) / sigma)  # (G, K)
    x1, y1 = mass @ b[:, 0], mass @ b[:, 1]
    jump = np.diff(b, axis=0)  # (K-1, 2) at the inner vertices a0[1:]
    w = np.exp(-0.5 * z[:, 1:] ** 2) / (sigma * math.sqrt(2.0 * math.pi))
    x2, y2 = w @ jump[:, 0], w @ jump[:, 1]
    speed2 = x1 * x1 + y1 * y1
    with np.errstate(divide="ignore", invalid="ignore"):
        k = np.abs(x1 * y2 - y1 * x2) / speed2**1.5
    return np.where(speed2 > 0.0, k, 0.0)


def sigmas(o: OracleSettings) -> list[float]:
    """C5."""
    if o.n_scales == 1:
        return [o.sigma_min]
    q = (o.sigma_max / o.sigma_min) ** (1.0 / (o.n_scales - 1))
    return [o.sigma_min * q**j for j in range(o.n_scales)]


def segment_css(pts: list[tuple[float, float]], o: OracleSettings) -> list[dict[str, float]]:
    """A2-A5 on one segment: dominant points (s in [0, 1], x_m, y_m, sigma, kappa)."""
    u = [0.0]
    for i in range(1, len(pts)):
        u.append(u[-1] + math.hypot(pts[i][0] - pts[i - 1][0], pts[i][1] - pts[i - 1][1]))
    length = u[-1]
    if length <= 0.0:
        return []
    sig = sigmas(o)
    sig_m = [s * length if o.sigma_unit == "normalised" else s for s in sig]
    uu, pp = _extended(u, pts, 8.0 * max(sig_m) + o.grid_m)
    n = int(length / o.grid_m) + 1
    grid = [length * i / (n - 1) for i in range(n)] if n > 1 else [0.0]
    g_arr = np.asarray(grid)
    kap = [curvature(uu, pp, g_arr, sm).tolist() for sm in sig_m]
    ext: list[list[int]] = []
    for j, sm in enumerate(sig_m):
        k = kap[j]
        margin = max(2, math.ceil(o.end_margin_sigma * sm / (length / (n - 1)) - 1e-9)) if n > 1 else 2
        ext.append([
            i for i in range(margin, n - margin)
            if k[i] > k[i - 1] and k[i] > k[i + 1] and k[i] > k[i - 2] and k[i] > k[i + 2]
            and sm * k[i] >= o.extremum_floor
        ])
    top = len(sig) - 1
    lowest_ident = top
    if o.identify == "above_tr":
        lowest_ident = min(j for j in range(len(sig)) if sig[j] >= o.sigma_tr * (1 - 1e-9))
    step = length / (n - 1) if n > 1 else 1.0
    tracks: list[list[int]] = []  # [grid index, identification scale]
    for j in range(top, -1, -1):
        if j < top:
            gate = o.track_gate_sigma * sig_m[j + 1] / step
            for tr in tracks:
                near = [e for e in ext[j] if abs(e - tr[0]) <= gate]
                if near:
                    tr[0] = max(near, key=lambda e: (kap[j][e], -e))
        if j >= lowest_ident:
            reached = {tr[0] for tr in tracks}
            tracks += [[e, j] for e in ext[j] if e not in reached and sig_m[j] * kap[j][e] >= o.min_kappa_sigma]
    best: dict[int, int] = {}
    for e, j in tracks:
        best[e] = max(j, best.get(e, -1))
    out = []
    for e, j in sorted(best.items()):
        s_m = grid[e]
        k = next(i for i in range(1, len(u)) if u[i] >= s_m or i == len(u) - 1)
        w = (s_m - u[k - 1]) / (u[k] - u[k - 1]) if u[k] > u[k - 1] else 0.0
        x = pts[k - 1][0] + w * (pts[k][0] - pts[k - 1][0])
        y = pts[k - 1][1] + w * (pts[k][1] - pts[k - 1][1])
        out.append({"s": s_m / length, "x_m": x, "y_m": y, "sigma": sig[j], "kappa": kap[0][e]})
    return out


def extract_oracle(ranges_m: Any, angles_rad: Any, params: Any) -> list[dict[str, float]]:
    """Dominant points (corners) of a scan: dicts with segment, s, x_m, y_m, sigma (of
    identification, unit of sigma_unit), kappa (|kappa| at sigma_min, 1/m).
    ``params``: an :class:`OracleSettings` or any object with its fields."""
    o = params if isinstance(params, OracleSettings) else OracleSettings.of(params)
    out = []
    for si, seg in enumerate(scan_segments(ranges_m, angles_rad, o)):
        if len(seg) < o.min_curve_points:
            continue
        if o.small_objects and len(seg) >= o.small_min_points:
            xs, ys = [p[0] for p in seg], [p[1] for p in seg]
            if math.hypot(max(xs) - min(xs), max(ys) - min(ys)) <= o.small_extent_m:
                continue
        for d in segment_css(seg, o):
            d["segment"] = si
            out.append(d)
    return out
