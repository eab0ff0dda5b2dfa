"""A2-A5 for all curve segments of a scan at once (pure, vectorised).

The segments are parametrised by chord length (A2), resampled at equal arc length,
extended at both ends by point reflection (so a straight end stays straight and makes
no curvature), and convolved with the Gaussian-derivative bank of every scale in ONE
matrix product (A3). Curvature uses the full formula of Eq. A.2 without the unit-speed
assumption (A4); |kappa| extrema follow the paper's rule (greater than the two
neighbours on each side). Extrema are identified at coarse scale and tracked down to
sigma_min, taking the higher-curvature candidate (A5).
"""

from __future__ import annotations

from bisect import bisect_left
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import numpy.typing as npt

from services.extractor.kernels import derivative_bank
from services.extractor.params import CssParams

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]

#: chord length put between segments in the global parameter array (any positive value).
_SEG_GAP = 1.0
_ZERO = np.zeros(1)
#: fewest resampled samples a segment needs for the 2-neighbour extremum rule.
MIN_SAMPLES = 5


@dataclass(frozen=True, slots=True)
class Resampled:
    """Equal-arc-length samples of the curve segments, concatenated.

    ``x_m``, ``y_m`` (T,); segment k covers ``off[k]:off[k]+n[k]`` with step
    ``step_m[k]`` starting at arc length ``u0_m[k]`` from its first raw point.
    ``seg`` are the indices of these segments in :class:`Segments`. Per sample:
    ``sseg`` (T,) the index k of its segment, ``local`` (T,) its index within it.
    """

    x_m: FloatArray
    y_m: FloatArray
    seg: IntArray
    n: IntArray
    off: IntArray
    step_m: FloatArray
    u0_m: FloatArray
    length_m: FloatArray
    cum_m: FloatArray  # (M,) global chord-length parameter of the raw points
    sigma_samples: tuple[float, ...]
    sseg: IntArray
    local: IntArray


@dataclass(frozen=True, slots=True)
class Track:
    """A dominant point found by tracking: sample index at sigma_min and the scale
    index at which its track was identified."""

    pos: int
    scale_idx: int


def chord_parameter(step_m: FloatArray, starts: IntArray) -> FloatArray:
    """A2: cumulative chord length over all raw points (M,), segments joined by a fixed gap.

    ``step_m`` (M-1,) are the distances between consecutive points. Within a segment,
    ``cum[i] - cum[start]`` is the paper's D_p s_i (metres).
    """
    d = step_m.copy()
    if starts.size > 1:
        d[starts[1:] - 1] = _SEG_GAP
    return np.concatenate((_ZERO, d.cumsum()))


def resample(
    x_m: FloatArray,
    y_m: FloatArray,
    step_m: FloatArray,
    starts: IntArray,
    ends: IntArray,
    chosen: IntArray,
    params: CssParams,
) -> Resampled:
    """Resample the chosen segments at equal arc length (linear on the raw polyline)."""
    cum = chord_parameter(step_m, starts)
    c0 = cum[starts[chosen]]
    length = cum[ends[chosen] - 1] - c0
    sig = params.sigmas()
    if params.sigma_unit == "arc_m":
        h = params.resample_step_m
        n = np.floor(length / h + 1e-9).astype(np.intp) + 1
        step = np.full(n.shape, h)
        u0 = 0.5 * (length - (n - 1) * h)
        sigma_samples = tuple(s / h for s in sig)
    else:
        n = np.full(chosen.shape, params.resample_n, dtype=np.intp)
        step = np.asarray(length / (params.resample_n - 1), dtype=np.float64)
        u0 = np.zeros(chosen.shape)
        sigma_samples = tuple(s * (params.resample_n - 1) for s in sig)
    keep = (n >= MIN_SAMPLES) & (length > 0)
    if not keep.all():
        chosen, n = chosen[keep], n[keep]
        step, u0, length, c0 = step[keep], u0[keep], length[keep], c0[keep]
    cs = n.cumsum()
    off = (cs - n).astype(np.intp)
    total = int(cs[-1]) if cs.size else 0
    sseg = np.arange(n.size).repeat(n)
    local = np.arange(total) - off[sseg]
    q = (c0 + u0)[sseg] + local * step[sseg]
    xs = np.interp(q, cum, x_m)
    ys = np.interp(q, cum, y_m)
    return Resampled(xs, ys, chosen, n, off, step, u0, length, cum, sigma_samples, sseg, local)


@lru_cache(maxsize=512)
def _pad_pattern(n: int, p: int) -> tuple[IntArray, FloatArray, FloatArray, FloatArray]:
    """Local pattern of the point-reflected extension of a segment of n samples by p.

    Sample k (-p <= k < n + p) of the extension of f on 0..n-1 follows from repeated
    point reflection about both ends, f(-k) = 2 f(0) - f(k), f(n-1+k) = 2 f(n-1) -
    f(n-1-k): it is ``sign * f[src] + c_last * f[n-1] + c_first * f[0]`` (q, r =
    divmod(k, 2(n-1)); the extension is periodic plus a drift of 2 (f(n-1) - f(0))).
    """
    k = np.arange(-p, n + p)
    q, r = np.divmod(k, 2 * (n - 1))
    mirror = r > n - 1
    src = np.where(mirror, 2 * (n - 1) - r, r).astype(np.intp)
    sign = np.where(mirror, -1.0, 1.0)
    c_last = np.where(mirror, 2.0, 0.0) + 2.0 * q
    c_first = -2.0 * q
    for a in (src, sign, c_last, c_first):
        a.setflags(write=False)
    return src, sign, c_last, c_first


def padded_xy(rs: Resampled, p: int) -> FloatArray:
    """The point-reflected extension (see :func:`_pad_pattern`) of every segment by
    ``p`` samples at each end. Returns (2, sum(n + 2p)): rows x and y, segments one
    after another."""
    pats = [_pad_pattern(int(ni), p) for ni in rs.n]
    npad = rs.n + 2 * p
    first = rs.off.repeat(npad)
    last = first + (rs.n - 1).repeat(npad)
    src = np.concatenate([pt[0] for pt in pats]) + first
    sign = np.concatenate([pt[1] for pt in pats])
    c_last = np.concatenate([pt[2] for pt in pats])
    c_first = np.concatenate([pt[3] for pt in pats])
    x, y = rs.x_m, rs.y_m
    out = np.empty((2, src.size))
    out[0] = sign * x[src] + c_last * x[last] + c_first * x[first]
    out[1] = sign * y[src] + c_last * y[last] + c_first * y[first]
    return out


def derivatives(rs: Resampled, params: CssParams) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """A3: X', Y', X'', Y'' (per sample; shape (T, S) each) by one matrix product.

    Every sample's window of 2P+1 padded samples (x and y) is multiplied with the
    kernel bank of all scales at once: (2T, 2P+1) @ (2P+1, 2S).
    """
    bank = derivative_bank(rs.sigma_samples, params.kernel_half_width_sigma)
    p = (bank.shape[0] - 1) // 2
    s = len(rs.sigma_samples)
    xy = padded_xy(rs, p)
    total = rs.x_m.size
    # window of sample i of segment k starts at padded index (off[k] + 2 p k) + local
    wstart = rs.off[rs.sseg] + 2 * p * rs.sseg + rs.local
    flat = xy.ravel()
    nwin = flat.size - 2 * p
    step = flat.strides[0]
    view = np.ndarray((nwin, 2 * p + 1), dtype=flat.dtype, buffer=flat, strides=(step, step))
    win = view[np.concatenate((wstart, wstart + xy.shape[1]))]
    out = win @ bank  # (2T, 2S): rows x of all samples, then y
    return out[:total, :s], out[total:, :s], out[:total, s:], out[total:, s:]


def curvature(x1: FloatArray, y1: FloatArray, x2: FloatArray, y2: FloatArray) -> FloatArray:
    """A4, Eq. A.2 without unit speed: (x'y'' - y'x'') / (x'^2 + y'^2)^(3/2), 1/m."""
    speed2 = x1 * x1 + y1 * y1
    speed2 *= np.sqrt(speed2)
    with np.errstate(divide="ignore", invalid="ignore"):
        k: FloatArray = (x1 * y2 - y1 * x2) / speed2
    if not np.isfinite(k).all():  # a resampled curve has non-zero speed; be safe
        k = np.where(np.isfinite(k), k, 0.0)
    return k


@lru_cache(maxsize=64)
def _margins(sigma_samples: tuple[float, ...], end_margin_sigma: float) -> npt.NDArray[np.float64]:
    """(S,) end margin of every scale in samples (at least 2, for the 2-neighbour rule)."""
    out = np.maximum(2.0, np.ceil(end_margin_sigma * np.asarray(sigma_samples)))
    out.setflags(write=False)
    return out


def kappa_extrema(
    x1: FloatArray, y1: FloatArray, x2: FloatArray, y2: FloatArray, rs: Resampled, params: CssParams
) -> tuple[FloatArray, npt.NDArray[np.bool_], npt.NDArray[np.bool_]]:
    """A4 and the extremum rule in one pass: (|kappa| (T, S) in 1/m, extrema, strong).

    Same definitions as :func:`curvature`, :func:`extrema_mask` and ``strong`` =
    sigma_arc |kappa| >= min_kappa_sigma, with fewer temporaries.
    """
    speed2 = x1 * x1 + y1 * y1
    speed2 *= np.sqrt(speed2)
    cross = x1 * y2
    cross -= y1 * x2
    np.abs(cross, out=cross)
    with np.errstate(divide="ignore", invalid="ignore"):
        kabs: FloatArray = np.divide(cross, speed2, out=cross)
    if not np.isfinite(kabs).all():
        kabs = np.where(np.isfinite(kabs), kabs, 0.0)
    ks = kabs * sigma_arc(rs, params)
    strong = ks >= params.min_kappa_sigma
    t, s = kabs.shape
    m = np.zeros((t, s), dtype=bool)
    if t >= 5:
        nb = np.maximum(kabs[1:-3], kabs[3:-1])
        np.maximum(nb, kabs[:-4], out=nb)
        np.maximum(nb, kabs[4:], out=nb)
        np.greater(kabs[2:-2], nb, out=m[2:-2])
        m &= ks >= params.extremum_floor
        edge = np.minimum(rs.local, rs.n[rs.sseg] - 1 - rs.local)
        m &= edge[:, None] >= _margins(rs.sigma_samples, params.end_margin_sigma)[None, :]
    return kabs, m, strong


def sigma_arc(rs: Resampled, params: CssParams) -> FloatArray:
    """Scale in metres of arc length: (1, S) in "arc_m" mode, (T, S) in "normalised"."""
    sig = np.asarray(params.sigmas())
    if params.sigma_unit == "arc_m":
        return sig[None, :]
    out: FloatArray = rs.length_m[rs.sseg][:, None] * sig[None, :]
    return out


def extrema_mask(kabs: FloatArray, rs: Resampled, params: CssParams, sig_arc: FloatArray) -> npt.NDArray[np.bool_]:
    """|kappa| extrema of every scale, (T, S) bool.

    The paper's rule: |k_i| > |k_{i-1}|, |k_{i+1}|, |k_{i-2}|, |k_{i+2}|; also
    sigma_arc |k_i| >= extremum_floor (a numerical floor for flat curvature) and at
    least max(2, end_margin_sigma * sigma) samples from either end of the segment.
    ``sig_arc`` is :func:`sigma_arc`.
    """
    t, s = kabs.shape
    m = np.zeros((t, s), dtype=bool)
    if t < 5:
        return m
    c = kabs[2:-2]
    inner = (c > kabs[1:-3]) & (c > kabs[3:-1])
    inner &= c > kabs[:-4]
    inner &= c > kabs[4:]
    m[2:-2] = inner
    m &= kabs * sig_arc >= params.extremum_floor
    margin = np.maximum(2, np.ceil(params.end_margin_sigma * np.asarray(rs.sigma_samples)))
    edge = np.minimum(rs.local, rs.n[rs.sseg] - 1 - rs.local)
    m &= edge[:, None] >= margin[None, :]
    return m


def track(
    ext: npt.NDArray[np.bool_],
    kabs: FloatArray,
    strong: npt.NDArray[np.bool_],
    sample_seg: IntArray,
    params: CssParams,
    sigma_samples: tuple[float, ...],
) -> list[Track]:
    """A5: identify at coarse scale and track each extremum down to sigma_min.

    Tracks start at the top scale from the ``strong`` extrema; in "above_tr" mode also
    every strong extremum at a scale >= sigma_tr that no track from above reached.
    Going one scale finer, a track moves to the extremum within
    ``track_gate_sigma * sigma`` (samples, coarser scale) of highest |kappa| (first
    one on ties), or stays. Tracks that end on the same sample are merged (keeping the
    coarsest identification). The extrema are few, so this runs on Python lists.
    """
    n_s = ext.shape[1]
    sig = params.sigmas()
    if params.identify == "above_tr":
        j_tr = next(j for j in range(n_s) if sig[j] >= params.sigma_tr * (1 - 1e-9))
    else:
        j_tr = n_s - 1
    ej, ei = ext.T.nonzero()  # by scale, then position
    if ei.size == 0:
        return []
    bounds = ej.searchsorted(np.arange(n_s + 1)).tolist()
    pos_all = ei.tolist()
    flat = ei * n_s + ej  # C-order index into the (T, S) arrays: 1-D takes are fast
    k_all = kabs.ravel().take(flat).tolist()
    st_all = strong.ravel().take(flat).tolist()
    seg_all = sample_seg[ei].tolist()
    top = n_s - 1
    lo, hi = bounds[top], bounds[top + 1]
    tracks: list[list[int]] = [[pos_all[i], top, seg_all[i]] for i in range(lo, hi) if st_all[i]]
    for j in range(top - 1, -1, -1):
        lo, hi = bounds[j], bounds[j + 1]
        if lo == hi:
            continue
        e = pos_all[lo:hi]
        gate = max(2.0, params.track_gate_sigma * sigma_samples[j + 1])
        claimed: set[int] = set()
        for tr in tracks:
            p = tr[0]
            i = lo + bisect_left(e, p - gate)
            best = -1
            best_k = -1.0
            while i < hi and pos_all[i] <= p + gate:
                if seg_all[i] == tr[2] and k_all[i] > best_k:
                    best, best_k = i, k_all[i]
                i += 1
            if best >= 0:
                tr[0] = pos_all[best]
                claimed.add(best)
        if j >= j_tr:
            tracks += [[pos_all[i], j, seg_all[i]] for i in range(lo, hi) if st_all[i] and i not in claimed]
    best_ident: dict[int, int] = {}
    for p, ident, _ in tracks:
        if best_ident.get(p, -1) < ident:
            best_ident[p] = ident
    return [Track(p, i) for p, i in sorted(best_ident.items())]
