"""Build a landmark map from observations taken at known (ground-truth) poses.

As in the paper (map from DGPS-located extractions): every observation is moved into
the world with its pose, repeated sightings are clustered (greedy nearest-centroid
within a radius, then re-assignment to the final centroids), clusters seen fewer than
``min_sightings`` times are dropped, and each landmark gets the mean of its sightings
and, as its covariance, their spread (with a floor).

Why the spread and not the covariance of the mean (spread / n): the sightings of one
landmark are far from independent. Consecutive scans see it from nearly the same pose,
the extractor's point moves with the viewpoint, and the reference poses' errors are
correlated in time, so spread / n (2.7 cm std for ~100 sightings on the ACFR runs)
claims about three times the precision the map has. The live demo built its real-data
map that way and diverged (RMS 6 m, NEES ~5,000; docs/demo.md); with the spread the
same messages localise at RMS 9 cm, and every map / run split of the ACFR data
localises (``tests/test_live_offline.py``).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial import cKDTree

from protocol.pose2d import polar_to_world
from services.mapper.store import Landmarks


@dataclass(frozen=True)
class BuildParams:
    """Map building parameters.

    Attributes:
        cluster_radius_m: sightings within this distance of a cluster centre join it.
        min_sightings: clusters seen fewer times are dropped.
        min_std_m: floor of the landmark position std (m).
        max_range_m: observations beyond this range are not used (paper: 30 m).
        refine_passes: re-assignment passes after the greedy clustering.
        cov_of_mean: store the covariance of the mean (spread / n) instead of the
            spread of single sightings (what one observation scatters by, viewpoint
            effects of the extractor included); see the module doc for why the
            default is False.

    One set of defaults for every map builder (``natnav demo``, ``natnav map build``,
    ``natnav eval``): the live stack and the offline evaluation build the same map.
    """

    cluster_radius_m: float = 0.6
    min_sightings: int = 3
    min_std_m: float = 0.02
    max_range_m: float = 30.0
    refine_passes: int = 2
    cov_of_mean: bool = False


@dataclass(frozen=True)
class PosedScan:
    """Observations of one scan at a known pose.

    Attributes:
        stamp_ns: scan time; pose: (3,) laser pose ``[x_m, y_m, phi_rad]``;
        range_m: (M,); bearing_rad: (M,); kind: (M,) int feature types.
        view_range_m, view_bearing_rad: (B,) the raw scan (NaN = no return), for the
            occlusion test of the landmarks' visibility (None: not known; a landmark in
            range and field of view then counts as in view).
    """

    stamp_ns: int
    pose: np.ndarray
    range_m: np.ndarray
    bearing_rad: np.ndarray
    kind: np.ndarray
    view_range_m: np.ndarray | None = None
    view_bearing_rad: np.ndarray | None = None

    def shifted(self, offset_m: np.ndarray) -> PosedScan:
        """The same scan with its pose translated by ``offset_m`` (2,) (alignment)."""
        pose = np.asarray(self.pose, dtype=float).copy()
        pose[:2] += np.asarray(offset_m, dtype=float)
        return replace(self, pose=pose)


def cluster(xy_m: np.ndarray, radius_m: float, refine_passes: int = 2) -> np.ndarray:
    """Cluster labels (N,) of world points (N, 2); greedy with a hash grid, then refined."""
    n = xy_m.shape[0]
    labels = np.full(n, -1, dtype=np.int64)
    if n == 0:
        return labels
    cell = radius_m
    grid: dict[tuple[int, int], list[int]] = {}
    sums: list[list[float]] = []  # [sx, sy, count]
    r2 = radius_m * radius_m
    for i in range(n):
        px, py = float(xy_m[i, 0]), float(xy_m[i, 1])
        cx, cy = math.floor(px / cell), math.floor(py / cell)
        best, best_d2 = -1, r2
        for gx in (cx - 1, cx, cx + 1):
            for gy in (cy - 1, cy, cy + 1):
                for c in grid.get((gx, gy), ()):
                    s = sums[c]
                    d2 = (s[0] / s[2] - px) ** 2 + (s[1] / s[2] - py) ** 2
                    if d2 <= best_d2:
                        best, best_d2 = c, d2
        if best < 0:
            best = len(sums)
            sums.append([0.0, 0.0, 0.0])
            grid.setdefault((cx, cy), []).append(best)
        s = sums[best]
        s[0] += px
        s[1] += py
        s[2] += 1.0
        labels[i] = best
    for _ in range(refine_passes):
        k = int(labels.max()) + 1
        cnt = np.bincount(labels, minlength=k).astype(float)
        cx_ = np.bincount(labels, xy_m[:, 0], minlength=k)
        cy_ = np.bincount(labels, xy_m[:, 1], minlength=k)
        live = cnt > 0
        centres = np.stack([cx_[live] / cnt[live], cy_[live] / cnt[live]], axis=1)
        d, j = cKDTree(centres).query(xy_m, k=1)
        labels = np.where(d <= radius_m, j, -1).astype(np.int64)
        orphans = labels < 0
        if orphans.any():  # points pushed out by the refinement start clusters of their own
            labels[orphans] = len(centres) + np.arange(int(orphans.sum()))
        _, labels = np.unique(labels, return_inverse=True)
    return labels


def build_map(scans: Iterable[PosedScan], params: BuildParams | None = None) -> Landmarks:
    """Cluster the world positions of all observations into landmarks.

    Returns:
        Landmarks with ids 1..N ordered by x then y, sightings = cluster size,
        ``last_seen_ns`` = latest stamp, ``kind`` = most common kind of the cluster.
    """
    p = params or BuildParams()
    pts: list[np.ndarray] = []
    stamps: list[np.ndarray] = []
    kinds: list[np.ndarray] = []
    for s in scans:
        r = np.asarray(s.range_m, dtype=float)
        keep = np.isfinite(r) & (r <= p.max_range_m)
        if not keep.any():
            continue
        pts.append(polar_to_world(s.pose, r[keep], np.asarray(s.bearing_rad)[keep]))
        stamps.append(np.full(int(keep.sum()), s.stamp_ns, dtype=np.int64))
        kinds.append(np.asarray(s.kind, dtype=np.int64)[keep])
    if not pts:
        return Landmarks.make(np.zeros((0, 2)))
    xy = np.concatenate(pts)
    t = np.concatenate(stamps)
    kd = np.concatenate(kinds)
    labels = cluster(xy, p.cluster_radius_m, p.refine_passes)
    order = np.argsort(labels, kind="stable")
    bounds = np.flatnonzero(np.diff(labels[order])) + 1
    out_xy, out_cov, out_kind, out_n, out_t = [], [], [], [], []
    floor = np.eye(2) * p.min_std_m**2
    for grp in np.split(order, bounds):
        if len(grp) < p.min_sightings:
            continue
        g = xy[grp]
        mean = g.mean(axis=0)
        spread = np.cov(g.T) if len(grp) > 1 else np.zeros((2, 2))
        out_xy.append(mean)
        out_cov.append((spread / len(grp) if p.cov_of_mean else spread) + floor)
        out_kind.append(int(np.bincount(kd[grp]).argmax()))
        out_n.append(len(grp))
        out_t.append(int(t[grp].max()))
    if not out_xy:
        return Landmarks.make(np.zeros((0, 2)))
    a = np.array(out_xy)
    srt = np.lexsort((a[:, 1], a[:, 0]))
    return Landmarks.make(
        a[srt], np.array(out_cov)[srt], np.array(out_kind)[srt], np.array(out_n)[srt],
        np.array(out_t)[srt],
    )
