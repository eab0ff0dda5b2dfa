"""Landmark observations of the scans of a logged run, for the offline tools.

``css`` uses the project's CSS extractor (:mod:`services.extractor.core`); ``simple``
is a small geometric stand-in (reflector centroids, foreground segment ends and
polyline corners) used as a cross-check. :func:`feature_fn` picks one by name (the
``--features`` option of ``natnav map build`` and ``natnav eval``) and
:func:`extract_run` runs it over every scan of a run.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from navdata.acfr import AcfrRun

if TYPE_CHECKING:
    from services.extractor.params import CssParams

#: Range jump that separates two segments (m).
SEGMENT_JUMP_M = 0.5
#: Douglas-Peucker tolerance for corners inside a segment (m).
CORNER_TOL_M = 0.10
#: Minimum turn of the polyline at a corner (rad).
CORNER_MIN_TURN_RAD = math.radians(45.0)
#: Minimum points of a segment to yield features.
MIN_SEGMENT_POINTS = 4
#: Feature kinds (the first two are the wire's LANDMARK_CORNER / LANDMARK_POINT).
KIND_CORNER = 0
KIND_POINT = 1
KIND_SEGMENT_END = 2
#: Missing beams bridged inside a segment.
MAX_GAP_BEAMS = 2


@dataclass(frozen=True)
class ScanFeatures:
    """Features of one scan: range_m (M,), bearing_rad (M,), kind (M,) small ints
    with the wire's codes: 0 corner (``LANDMARK_CORNER``), 1 point / pole centre
    (``LANDMARK_POINT``; the simple extractor's reflectors), 2 occluding segment end."""

    range_m: np.ndarray
    bearing_rad: np.ndarray
    kind: np.ndarray


FeatureFn = Callable[[np.ndarray, np.ndarray, np.ndarray], ScanFeatures]
#: Names :func:`feature_fn` accepts (``auto``: css when it imports, else simple).
FEATURE_CHOICES = ("auto", "css", "simple")
Progress = Callable[[str], None]


def _dp(points: np.ndarray, tol: float) -> list[int]:
    """Douglas-Peucker: indices of the kept vertices of a (N, 2) polyline."""
    keep = [0, len(points) - 1]
    stack = [(0, len(points) - 1)]
    while stack:
        i, j = stack.pop()
        if j - i < 2:
            continue
        p, q = points[i], points[j]
        d = q - p
        n = math.hypot(d[0], d[1])
        seg = points[i + 1 : j] - p
        dist = np.abs(seg[:, 0] * d[1] - seg[:, 1] * d[0]) / n if n > 0 else np.hypot(
            seg[:, 0], seg[:, 1])
        k = int(np.argmax(dist))
        if dist[k] > tol:
            keep.append(i + 1 + k)
            stack += [(i, i + 1 + k), (i + 1 + k, j)]
    return sorted(keep)


def simple_features(range_m: np.ndarray, bearing_rad: np.ndarray,
                    intensity: np.ndarray) -> ScanFeatures:
    """Reflector centroids, foreground segment ends and corners of one scan.

    Args:
        range_m: (B,) ranges with NaN for no return; bearing_rad: (B,) bearings;
        intensity: (B,) reflectivity levels (> 0 = retro-reflector).
    """
    rr: list[float] = []
    bb: list[float] = []
    kk: list[int] = []
    ok = np.isfinite(range_m)
    # reflectors: runs of consecutive beams with intensity > 0
    refl = ok & (intensity > 0)
    j = 0
    n = len(range_m)
    while j < n:
        if refl[j]:
            k = j
            while k + 1 < n and refl[k + 1]:
                k += 1
            rr.append(float(np.mean(range_m[j : k + 1])) + 0.05)  # to the pole's centre
            bb.append(float(np.mean(bearing_rad[j : k + 1])))
            kk.append(KIND_POINT)
            j = k + 1
        else:
            j += 1
    # segments
    idx = np.flatnonzero(ok)
    if len(idx):
        breaks = np.flatnonzero((np.diff(idx) > MAX_GAP_BEAMS + 1)
                                | (np.abs(np.diff(range_m[idx])) > SEGMENT_JUMP_M))
        starts = np.concatenate([[0], breaks + 1])
        ends = np.concatenate([breaks, [len(idx) - 1]])
        for s, e in zip(starts, ends, strict=True):
            beams = idx[s : e + 1]
            if len(beams) < MIN_SEGMENT_POINTS:
                continue
            r = range_m[beams]
            b = bearing_rad[beams]
            pts = np.stack([r * np.cos(b), r * np.sin(b)], axis=1)
            for end, nb in ((beams[0], beams[0] - 1), (beams[-1], beams[-1] + 1)):
                # the neighbour beam is farther or has no return: an occluding edge
                if 0 <= nb < n and not (range_m[nb] <= range_m[end] + SEGMENT_JUMP_M):
                    rr.append(float(range_m[end]))
                    bb.append(float(bearing_rad[end]))
                    kk.append(KIND_SEGMENT_END)
            keep = _dp(pts, CORNER_TOL_M)
            for a, c, d in zip(keep[:-2], keep[1:-1], keep[2:], strict=True):
                v1 = pts[c] - pts[a]
                v2 = pts[d] - pts[c]
                turn = abs(math.atan2(v1[0] * v2[1] - v1[1] * v2[0], float(v1 @ v2)))
                if turn >= CORNER_MIN_TURN_RAD and c - a >= 2 and d - c >= 2:
                    rr.append(float(r[c]))
                    bb.append(float(b[c]))
                    kk.append(KIND_CORNER)
    return ScanFeatures(np.array(rr), np.array(bb), np.array(kk, dtype=np.int64))


def css_feature_fn(params: CssParams | None = None) -> FeatureFn:
    """Feature function backed by the project's CSS extractor (raises ImportError)."""
    from services.extractor import core as css_core  # noqa: PLC0415 - optional module
    from services.extractor.params import CssParams  # noqa: PLC0415

    p = params if params is not None else CssParams()

    def fn(range_m: np.ndarray, bearing_rad: np.ndarray, intensity: np.ndarray) -> ScanFeatures:
        res = css_core.extract(range_m, bearing_rad, p)
        pts = list(res.points)
        return ScanFeatures(
            np.array([q.range_m for q in pts], dtype=float),
            np.array([q.bearing_rad for q in pts], dtype=float),
            np.array([KIND_POINT if q.kind == "point" else KIND_CORNER for q in pts],
                     dtype=np.int64),
        )

    return fn


def feature_fn(choice: str) -> tuple[FeatureFn, str]:
    """The feature function named ``choice`` (one of :data:`FEATURE_CHOICES`) and the name
    of the one picked (``auto`` is ``css``, or ``simple`` when the CSS extractor does not
    import).

    Raises:
        ImportError: ``css`` asked for and the CSS extractor does not import.
        ValueError: an unknown name.
    """
    if choice not in FEATURE_CHOICES:
        raise ValueError(f"unknown feature extractor {choice!r} (one of {', '.join(FEATURE_CHOICES)})")
    if choice in ("auto", "css"):
        try:
            return css_feature_fn(), "css"
        except ImportError:
            if choice == "css":
                raise
    return simple_features, "simple"


def extract_run(run: AcfrRun, feature_fn: FeatureFn, progress: Progress | None = None
                ) -> list[ScanFeatures]:
    """Features of every scan of a run."""
    out = []
    n = len(run.laser.stamp_ns)
    for k in range(n):
        out.append(feature_fn(run.laser.range_m[k], run.laser.bearing_rad, run.laser.intensity[k]))
        if progress and (k % 200 == 0 or k == n - 1):
            progress(f"run {run.number}: extracted {k + 1}/{n} scans")
    return out
