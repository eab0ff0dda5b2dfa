"""Reference implementation of the paper's CSS (Section 2.1.1, Appendix A), kept in
the tests: plain loops, one np.convolve per scale and derivative, no caching.

It follows the same definitions as the fast core (segmentation rule, chord-length
parameter, equal-arc resampling, point-reflected ends, moment-normalised kernels, the
full curvature formula, the 2-neighbour extremum rule, end margin, tracking with the
higher-|kappa| choice) but computes them the obvious way, so that the core can be
checked against it.
"""

from __future__ import annotations

import math

import numpy as np

from services.extractor.params import CssParams


def segments(ranges_m: np.ndarray, angles_rad: np.ndarray, p: CssParams) -> list[list[tuple[float, float, float]]]:
    """A1 by a loop over beams: lists of (x_m, y_m, range_m)."""
    out: list[list[tuple[float, float, float]]] = []
    cur: list[tuple[float, float, float]] = []
    last_beam = -10
    for j, (r, a) in enumerate(zip(ranges_m, angles_rad, strict=True)):
        if not (math.isfinite(r) and r > 0 and p.min_range_m <= r < p.max_range_m):
            continue
        pt = (r * math.cos(a), r * math.sin(a), r)
        if cur:
            px, py, pr = cur[-1]
            gap = j - last_beam - 1
            d = math.hypot(pt[0] - px, pt[1] - py)
            if gap > p.max_gap_beams or d > p.seg_abs_m + p.seg_rel * min(r, pr):
                out.append(cur)
                cur = []
        cur.append(pt)
        last_beam = j
    if cur:
        out.append(cur)
    return out


def kernels(sig: float, p_half: int, hw: float) -> tuple[np.ndarray, np.ndarray]:
    """g' and g'' of Appendix A sampled at t = -P..P, moment-normalised (as the core)."""
    t = np.arange(-p_half, p_half + 1, dtype=float)
    inside = np.abs(t) <= hw * sig + 1e-9
    e = np.exp(-(t**2) / (2 * sig**2)) * inside
    g1 = -t / sig**3 / math.sqrt(2 * math.pi) * e
    g2 = (t**2 / sig**2 - 1) / sig**3 / math.sqrt(2 * math.pi) * e
    g1 = g1 / np.sum(t * g1)
    g2 = g2 - inside * np.sum(g2) / np.sum(inside)
    g2 = g2 / np.sum(0.5 * t**2 * g2)
    return g1, g2


def extend(f: np.ndarray, p_half: int) -> np.ndarray:
    """Point-reflect f at both ends, repeatedly, until P samples are added on each side."""
    g = f.copy()
    while True:
        n0 = g.size
        left = 2 * g[0] - g[1:][::-1]
        right = 2 * g[-1] - g[:-1][::-1]
        g = np.concatenate((left, g, right))
        if (g.size - f.size) // 2 >= p_half:
            break
        if g.size == n0:
            break
    pad = (g.size - f.size) // 2
    return g[pad - p_half : pad + f.size + p_half]


def css_segment(xs: np.ndarray, ys: np.ndarray, p: CssParams) -> list[tuple[float, int, float]]:
    """A2-A5 on one segment: (s in [0,1], identification scale index, |kappa| at sigma_min)."""
    d = [0.0] + [math.hypot(xs[i] - xs[i - 1], ys[i] - ys[i - 1]) for i in range(1, xs.size)]
    cum = np.cumsum(d)
    length = float(cum[-1])
    sig = p.sigmas()
    if p.sigma_unit == "arc_m":
        h = p.resample_step_m
        n = int(math.floor(length / h + 1e-9)) + 1
        u0 = 0.5 * (length - (n - 1) * h)
        sig_samples = [s / h for s in sig]
    else:
        n = p.resample_n
        h = length / (n - 1)
        u0 = 0.0
        sig_samples = [s * (n - 1) for s in sig]
    if n < 5 or length <= 0:
        return []
    u = u0 + h * np.arange(n)
    rx = np.interp(u, cum, xs)
    ry = np.interp(u, cum, ys)
    p_half = max(2, int(math.ceil(p.kernel_half_width_sigma * max(sig_samples))))
    ex, ey = extend(rx, p_half), extend(ry, p_half)
    kabs = []
    extrema: list[list[int]] = []
    for j, sg in enumerate(sig_samples):
        g1, g2 = kernels(sg, p_half, p.kernel_half_width_sigma)
        x1 = np.convolve(ex, g1, mode="valid")
        y1 = np.convolve(ey, g1, mode="valid")
        x2 = np.convolve(ex, g2, mode="valid")
        y2 = np.convolve(ey, g2, mode="valid")
        k = np.abs((x1 * y2 - y1 * x2) / (x1**2 + y1**2) ** 1.5)
        kabs.append(k)
        sarc = sig[j] if p.sigma_unit == "arc_m" else sig[j] * length
        margin = max(2, int(math.ceil(p.end_margin_sigma * sg)))
        ext = []
        for i in range(margin, n - margin):
            if (
                k[i] > k[i - 1]
                and k[i] > k[i + 1]
                and k[i] > k[i - 2]
                and k[i] > k[i + 2]
                and k[i] * sarc >= p.extremum_floor
            ):
                ext.append(i)
        extrema.append(ext)
    sarcs = [s if p.sigma_unit == "arc_m" else s * length for s in sig]
    top = len(sig) - 1
    if p.identify == "above_tr":
        j_tr = min(j for j in range(len(sig)) if sig[j] >= p.sigma_tr * (1 - 1e-9))
    else:
        j_tr = top
    tracks = [[i, top] for i in extrema[top] if kabs[top][i] * sarcs[top] >= p.min_kappa_sigma]
    for j in range(top - 1, -1, -1):
        gate = max(2.0, p.track_gate_sigma * sig_samples[j + 1])
        claimed = set()
        for tr in tracks:
            cands = [e for e in extrema[j] if abs(e - tr[0]) <= gate]
            if cands:
                best = max(cands, key=lambda e: kabs[j][e])
                tr[0] = best
                claimed.add(best)
        if j >= j_tr:
            for e in extrema[j]:
                if e not in claimed and kabs[j][e] * sarcs[j] >= p.min_kappa_sigma:
                    tracks.append([e, j])
    best_ident: dict[int, int] = {}
    for pos, ident in tracks:
        best_ident[pos] = max(ident, best_ident.get(pos, -1))
    out = []
    k0 = kabs[0]
    for pos, ident in sorted(best_ident.items()):
        a0, a1, a2 = k0[pos - 1], k0[pos], k0[pos + 1]
        den = a0 - 2 * a1 + a2
        delta = 0.5 * (a0 - a2) / den if den < 0 else 0.0
        delta = min(0.5, max(-0.5, delta))
        s = (u0 + (pos + delta) * h) / length
        out.append((s, ident, float(a1)))
    return out


def extract_oracle(ranges_m: np.ndarray, angles_rad: np.ndarray, p: CssParams) -> list[dict[str, float]]:
    """Dominant points of CSS (corners only; positions on the raw polyline, no
    corner refinement): dicts with segment, s, x_m, y_m, sigma, kappa."""
    out = []
    sig = p.sigmas()
    for si, seg in enumerate(segments(ranges_m, angles_rad, p)):
        xs = np.array([q[0] for q in seg])
        ys = np.array([q[1] for q in seg])
        if xs.size < p.min_curve_points:
            continue
        if p.small_objects:
            ext = math.hypot(xs.max() - xs.min(), ys.max() - ys.min())
            if ext <= p.small_extent_m and xs.size >= p.small_min_points:
                continue
        d = np.r_[0.0, np.hypot(np.diff(xs), np.diff(ys))]
        cum = np.cumsum(d)
        for s, ident, kap in css_segment(xs, ys, p):
            u = s * cum[-1]
            out.append(
                {
                    "segment": si,
                    "s": s,
                    "x_m": float(np.interp(u, cum, xs)),
                    "y_m": float(np.interp(u, cum, ys)),
                    "sigma": sig[ident],
                    "kappa": kap,
                }
            )
    return out
