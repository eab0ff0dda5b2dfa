"""Was a landmark in view, was it seen, and is it still there (pure: arrays in, counts out).

For one run (scans at known poses, in the map frame) and a set of landmarks:

- **in view** in a scan: within ``view_range_m`` of the laser, inside the scan's field of
  view (less ``fov_margin_deg``), not hidden (the scan's own return nearest its bearing
  is not shorter than the landmark by more than ``occlusion_margin_m``; no raw scan: not
  checked), and looked at from a side it has been seen from: a car corner is a corner
  only from the quadrant facing it, so passes on its other sides are no evidence. The
  sides are :data:`SECTORS` sectors of the direction from the landmark to the laser (a
  bit mask per landmark, ``seen_dirs``); a direction within ``view_sectors`` sectors of
  a seen one counts. A scan that saw it counts as in view too.
- **seen** in a scan: a sighting of that scan lies within ``assoc_radius_m`` of it, and
  it is that sighting's nearest landmark.
- **passes**: the in-view scans of a landmark split where it was out of view for at
  least ``pass_gap_s``. A pass is judged when the landmark was in view in at least
  ``min_pass_scans`` scans or seen in it.
- **detection**: an existing landmark in view at range r is seen in one scan with
  probability ``q(r) = detect_near * exp(-r / detect_range_m)`` (measured on the ACFR
  runs with CSS features, per scan: 0.27-0.71 below 5 m, 0.13-0.19 at 5-10 m,
  0.05-0.08 at 10-15 m, <= 0.015 beyond 15 m).
- **existence**: per judged pass, the detection probability is
  ``pd = min(max_detect, 1 - prod(1 - q(r_k)))`` over its in-view scans (the cap is the
  measured share of in-view passes on which a landmark that is there is seen); a pass
  with a sighting adds
  ``log(pd / false_alarm)`` to the landmark's log-likelihood ratio, a pass without one
  ``log((1 - pd) / (1 - false_alarm))``. Within a run the ratios add up (passes are
  independent evidence, the scans of one pass are not: a standstill is one pass). Between
  runs the world changes: before each later run's evidence, ``p <- p * persist_between_runs
  + (1 - p) * arrive_between_runs`` (:func:`exist_over_runs`). A car corner that left (in
  view on later passes, never seen) falls, a pole seen on every pass rises, a car that
  parked after the first run rises with the runs that see it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from protocol.pose2d import polar_to_world, to_local
from services.runtime.params import param

NS_PER_S = 1e9
#: Sectors of the viewing-direction mask (22.5 deg each).
SECTORS = 16


@dataclass(frozen=True)
class ExistParams:
    """Visibility and existence parameters (see the module's docstring)."""

    view_range_m: float = param(15.0, "m", "a landmark farther than this from the laser is not "
                                "counted as in view", gt=0.0)
    fov_margin_deg: float = param(5.0, "deg", "a landmark this close to the edge of the scan's "
                                  "field of view is not counted as in view", ge=0.0)
    occlusion_margin_m: float = param(0.5, "m", "a landmark is hidden when the scan's return at "
                                      "its bearing is shorter by more than this", gt=0.0)
    view_sectors: int = param(2, "", "a landmark looked at from within this many 22.5 deg "
                              "sectors of a direction it was seen from is in view", ge=0,
                              le=SECTORS // 2)
    assoc_radius_m: float = param(0.6, "m", "a sighting within this of a landmark is a sighting "
                                  "of it", gt=0.0)
    pass_gap_s: float = param(10.0, "s", "out of view this long ends a pass", gt=0.0)
    min_pass_scans: int = param(3, "", "a pass with fewer in-view scans and no sighting is not "
                                "judged", ge=1)
    detect_near: float = param(0.5, "", "probability that an existing landmark in view right "
                               "at the laser is seen in one scan", gt=0.0, lt=1.0)
    detect_range_m: float = param(5.0, "m", "range over which that probability falls by a "
                                  "factor e", gt=0.0)
    max_detect: float = param(
        0.75, "", "cap of the detection probability of a pass: the share of its in-view "
        "passes on which a landmark that is there is seen (ACFR runs 1-2, CSS features: "
        "0.72-0.73 for the landmarks seen in both runs; detections within a pass, and "
        "along one lane, are correlated, so the per-scan model saturates far above it)",
        gt=0.0, lt=1.0)
    false_alarm: float = param(0.05, "", "probability that a pass 'sees' a landmark that is not "
                               "there (clutter)", gt=0.0, lt=1.0)
    prior: float = param(0.5, "", "existence probability before any pass", gt=0.0, lt=1.0)
    persist_between_runs: float = param(0.9, "", "probability that a landmark there in one run "
                                        "is still there in the next", gt=0.0, le=1.0)
    arrive_between_runs: float = param(0.05, "", "probability that a landmark not there in one "
                                       "run is there in the next", ge=0.0, lt=1.0)


@dataclass(frozen=True)
class RunCounts:
    """Counts of N landmarks in one run (each (N,) int64, ``llr`` (N,) float)."""

    in_view: np.ndarray
    seen: np.ndarray
    passes_in_view: np.ndarray
    passes_seen: np.ndarray
    llr: np.ndarray


def _fov(bearings: np.ndarray | None) -> tuple[float, float]:
    if bearings is None or len(bearings) == 0:
        return -math.pi / 2, math.pi / 2
    return float(np.nanmin(bearings)), float(np.nanmax(bearings))


@dataclass(frozen=True)
class Visibility:
    """Landmarks (N) in scans (S): ``view``, ``seen`` (S, N) bool, ``detect`` (S, N)
    per-scan detection probability (0 out of view), ``seen_dirs`` (N,) int64 sector mask
    of the directions it was seen from (these scans' and the given ones)."""

    view: np.ndarray
    seen: np.ndarray
    detect: np.ndarray
    seen_dirs: np.ndarray


def sectors(angle_rad: np.ndarray) -> np.ndarray:
    """Sector index (0..SECTORS-1) of world-frame directions (any shape)."""
    a = np.mod(np.asarray(angle_rad, dtype=float), 2 * math.pi)
    return np.minimum((a / (2 * math.pi / SECTORS)).astype(np.int64), SECTORS - 1)


def _near_mask(mask: np.ndarray, sector: np.ndarray, spread: int) -> np.ndarray:
    """Whether ``sector`` (S, N) is within ``spread`` sectors of a bit of ``mask`` (N,)."""
    ok = np.zeros(sector.shape, dtype=bool)
    for d in range(-spread, spread + 1):
        ok |= ((mask[None, :] >> ((sector + d) % SECTORS)) & 1).astype(bool)
    return ok


def view_and_seen(scans: Sequence, xy_m: np.ndarray, params: ExistParams | None = None,
                  seen_dirs: np.ndarray | None = None) -> Visibility:
    """Visibility of landmarks ``xy_m`` (N, 2) in ``scans``
    (:class:`~services.mapper.build.PosedScan`, map frame); ``seen_dirs`` (N,) the sector
    masks already known (0 = none)."""
    p = params or ExistParams()
    xy = np.asarray(xy_m, dtype=float).reshape(-1, 2)
    n, s = xy.shape[0], len(scans)
    view = np.zeros((s, n), dtype=bool)
    seen = np.zeros((s, n), dtype=bool)
    q = np.zeros((s, n))
    known = np.zeros(n, np.int64) if seen_dirs is None else np.asarray(seen_dirs, np.int64)
    if n == 0 or s == 0:
        return Visibility(view, seen, q, known.copy())
    tree = cKDTree(xy)
    margin = math.radians(p.fov_margin_deg)
    for k, sc in enumerate(scans):
        pose = np.asarray(sc.pose, dtype=float)
        near = tree.query_ball_point(pose[:2], p.view_range_m)
        r = np.asarray(sc.range_m, dtype=float)
        ok = np.isfinite(r)
        if ok.any():
            d, j = tree.query(polar_to_world(pose, r[ok], np.asarray(sc.bearing_rad)[ok]), k=1,
                              distance_upper_bound=p.assoc_radius_m)
            seen[k, j[np.isfinite(d)]] = True
        if not near:
            continue
        idx = np.asarray(near, dtype=np.int64)
        loc = to_local(pose, xy[idx])
        rng = np.hypot(loc[:, 0], loc[:, 1])
        brg = np.arctan2(loc[:, 1], loc[:, 0])
        lo, hi = _fov(sc.view_bearing_rad)
        vis = (brg >= lo + margin) & (brg <= hi - margin)
        if sc.view_range_m is not None and sc.view_bearing_rad is not None:
            vb = np.asarray(sc.view_bearing_rad, dtype=float)
            vr = np.asarray(sc.view_range_m, dtype=float)
            beam = np.clip(np.searchsorted(vb, brg), 1, len(vb) - 1)
            beam = np.where(np.abs(vb[beam - 1] - brg) < np.abs(vb[beam] - brg), beam - 1, beam)
            ret = vr[beam]
            vis &= ~(np.isfinite(ret) & (ret < rng - p.occlusion_margin_m))
        view[k, idx[vis]] = True
        q[k, idx] = p.detect_near * np.exp(-rng / p.detect_range_m)
    poses = np.array([np.asarray(sc.pose, dtype=float)[:2] for sc in scans])
    sector = sectors(np.arctan2(poses[:, None, 1] - xy[None, :, 1],
                                poses[:, None, 0] - xy[None, :, 0]))
    mask = known.copy()
    for j in range(n):
        for sec in np.unique(sector[seen[:, j], j]):
            mask[j] |= 1 << int(sec)
    side_ok = _near_mask(mask, sector, p.view_sectors) | (mask == 0)[None, :]
    view = (view & side_ok) | seen
    far = p.detect_near * math.exp(-p.view_range_m / p.detect_range_m)  # seen beyond range
    q = np.where(view, np.maximum(q, far), 0.0)
    return Visibility(view, seen, q, mask)


def run_counts(vis: Visibility, stamps_ns: np.ndarray, params: ExistParams | None = None
               ) -> RunCounts:
    """Per-landmark counts and existence log-likelihood ratios from :func:`view_and_seen`."""
    p = params or ExistParams()
    view, seen, detect = vis.view, vis.seen, vis.detect
    n = view.shape[1]
    t = np.asarray(stamps_ns, dtype=np.int64)
    out = RunCounts(view.sum(axis=0).astype(np.int64), seen.sum(axis=0).astype(np.int64),
                    np.zeros(n, np.int64), np.zeros(n, np.int64), np.zeros(n))
    gap_ns = p.pass_gap_s * NS_PER_S
    for j in np.flatnonzero(out.in_view):
        rows = np.flatnonzero(view[:, j])
        cuts = np.flatnonzero(np.diff(t[rows]) >= gap_ns) + 1
        for grp in np.split(rows, cuts):
            k = int(seen[grp, j].sum())
            if len(grp) < p.min_pass_scans and k == 0:
                continue
            pd = min(p.max_detect, 1.0 - float(np.prod(1.0 - detect[grp, j])))
            out.passes_in_view[j] += 1
            if k:
                out.passes_seen[j] += 1
                out.llr[j] += math.log(pd / p.false_alarm)
            else:
                out.llr[j] += math.log((1.0 - pd) / (1.0 - p.false_alarm))
    return out


def exist_prob(llr: np.ndarray, params: ExistParams | None = None) -> np.ndarray:
    """(N,) existence probability from the summed log-likelihood ratios (N,)."""
    p = params or ExistParams()
    z = math.log(p.prior / (1.0 - p.prior)) + np.asarray(llr, dtype=float)
    return np.asarray(1.0 / (1.0 + np.exp(-np.clip(z, -50.0, 50.0))))


def exist_over_runs(llr_by_run: Sequence[float], params: ExistParams | None = None) -> float:
    """Existence probability after runs (in order) with these log-likelihood ratios, the
    world allowed to change between runs (see the module's docstring)."""
    p = params or ExistParams()
    prob = p.prior
    for k, llr in enumerate(llr_by_run):
        if k:
            prob = prob * p.persist_between_runs + (1.0 - prob) * p.arrive_between_runs
        z = math.log(prob / (1.0 - prob)) + float(llr)
        prob = 1.0 / (1.0 + math.exp(-min(max(z, -50.0), 50.0)))
        prob = min(max(prob, 1e-12), 1.0 - 1e-12)
    return prob
