"""Maps that get better with more data: align a run to the map, fuse, count (pure).

A map from several runs is built run by run (:func:`map_from_posed_runs`), never by
pooling their sightings: each located run is first mapped alone
(:func:`~services.mapper.build.build_map`), then

1. **aligned** (:func:`align`): the translation that takes the run's landmarks onto
   the map's (information-weighted mean of the matched differences, outliers gated out),
   with its covariance. GPS-located runs differ by a few centimetres of RTK bias each;
   pooled without alignment, one object becomes two blurred landmarks. The map's frame
   is its first run's.
2. **fused** (:func:`fuse`): a matched landmark is what the map builder makes of the
   union of the runs' sightings (their mean and spread), from the runs' own estimates
   (kept per run as history); an unmatched one is new.
3. **counted** (:mod:`services.mapper.existence`): every landmark's visibility in every
   run whose scans are known, so a car corner of run 1 that run 2 drove past without
   seeing loses existence, and one that only run 2 saw is judged on run 1's passes too.

:class:`MapState` is the whole map in memory (landmarks, per-run history, runs, the
runs' scans); :func:`merge_run` adds one run to it. The store reads and writes it
(:func:`load_state`, :func:`save_merge`).
"""

from __future__ import annotations

import io
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from services.mapper.build import BuildParams, PosedScan, build_map
from services.mapper.existence import ExistParams, exist_over_runs, run_counts, view_and_seen
from services.mapper.store import CONFIRMED, HistoryRow, Landmarks, MapStore, RunRecord
from services.runtime.params import param

#: chi-square 99 % quantile, 2 dof (outlier gate of the alignment).
CHI2_2DOF_99 = 9.21


@dataclass(frozen=True)
class MergeParams:
    """Alignment and fusion parameters."""

    align_radius_m: float = param(1.5, "m", "landmarks of the run and the map this close are "
                                  "candidate pairs for the alignment", gt=0.0)
    align_min_pairs: int = param(3, "", "fewer inlier pairs: the run is not aligned (offset 0, "
                                 "large covariance)", ge=1)
    align_iterations: int = param(5, "", "re-matching passes of the alignment", ge=1)
    unaligned_std_m: float = param(1.0, "m", "std given to the offset of a run that could not "
                                   "be aligned", gt=0.0)
    match_radius_m: float = param(0.6, "m", "an aligned run landmark this close to a map "
                                  "landmark is the same landmark", gt=0.0)


@dataclass(frozen=True)
class Offset:
    """A run's alignment: ``offset_m`` (2,) added to its positions, ``cov_m2`` (2, 2),
    ``pairs`` inlier pairs used, ``aligned`` False when too few pairs."""

    offset_m: np.ndarray
    cov_m2: np.ndarray
    pairs: int
    aligned: bool


@dataclass
class MapState:
    """A map in memory.

    Attributes:
        landmarks: every landmark (confirmed and provisional), ids unique.
        history: per landmark id, its per-run rows (run 0 = an estimate older than the
            history, e.g. a migrated schema-1 map).
        runs: the merged runs in order. scans: run id -> its posed scans in the map frame
            (only for runs whose scans are known). version: store version (0 in memory).
    """

    landmarks: Landmarks = field(default_factory=lambda: Landmarks.make(np.zeros((0, 2))))
    history: dict[int, list[HistoryRow]] = field(default_factory=dict)
    runs: list[RunRecord] = field(default_factory=list)
    scans: dict[int, list[PosedScan]] = field(default_factory=dict)
    version: int = 0

    def next_id(self) -> int:
        """The id a new landmark gets."""
        return int(self.landmarks.ids.max()) + 1 if len(self.landmarks) else 1


@dataclass(frozen=True)
class MergeReport:
    """What one merge did: the run's record, the landmarks it matched / added, and the ids
    whose row changed (for a store write)."""

    run: RunRecord
    offset: Offset
    matched: int
    added: int
    changed_ids: np.ndarray


def _pairs(a_xy: np.ndarray, b_xy: np.ndarray, radius_m: float) -> tuple[np.ndarray, np.ndarray]:
    """One-to-one nearest pairs (ia, ib) closer than ``radius_m``, greedy by distance."""
    if len(a_xy) == 0 or len(b_xy) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    tree = cKDTree(a_xy)
    cand = tree.query_ball_point(b_xy, radius_m)
    items = []
    for ib, ias in enumerate(cand):
        for ia in ias:
            items.append((float(np.hypot(*(a_xy[ia] - b_xy[ib]))), ia, ib))
    items.sort()
    used_a: set[int] = set()
    used_b: set[int] = set()
    ia_out, ib_out = [], []
    for _, ia, ib in items:
        if ia in used_a or ib in used_b:
            continue
        used_a.add(ia)
        used_b.add(ib)
        ia_out.append(ia)
        ib_out.append(ib)
    return np.array(ia_out, np.int64), np.array(ib_out, np.int64)


def align(base: Landmarks, run: Landmarks, params: MergeParams | None = None) -> Offset:
    """The translation taking ``run``'s landmarks onto ``base``'s (map frame).

    Pairs within ``align_radius_m`` (after the current offset), weights the inverse of the
    summed covariances, pairs outside the 99 % gate dropped, re-matched
    ``align_iterations`` times; the covariance is the weighted mean's, inflated by the
    residuals' Birge ratio when it exceeds 1. Existence below 0.5 does not take part.
    """
    p = params or MergeParams()
    keep = base.exist_prob >= 0.5
    bxy, bcov = base.xy_m[keep], base.cov_m2[keep]
    d = np.zeros(2)
    unaligned = Offset(np.zeros(2), np.eye(2) * p.unaligned_std_m**2, 0, False)
    if len(bxy) == 0 or len(run) == 0:
        return unaligned
    # start from the median difference of the nearest pairs (robust to a few wrong ones)
    ia, ib = _pairs(bxy, run.xy_m, p.align_radius_m)
    if len(ia) < p.align_min_pairs:
        return unaligned
    d = np.median(bxy[ia] - run.xy_m[ib], axis=0)
    cov = np.eye(2)
    n_in = 0
    for it in range(p.align_iterations):
        radius = p.align_radius_m if it == 0 else p.match_radius_m
        ia, ib = _pairs(bxy, run.xy_m + d, radius)
        if len(ia) < p.align_min_pairs:
            return unaligned
        e = bxy[ia] - run.xy_m[ib]
        W = np.linalg.inv(bcov[ia] + run.cov_m2[ib])
        r = e - d
        m2 = np.einsum("ni,nij,nj->n", r, W, r)
        inl = m2 <= CHI2_2DOF_99
        if inl.sum() < p.align_min_pairs:
            inl = m2 <= np.sort(m2)[p.align_min_pairs - 1]
        info = W[inl].sum(axis=0)
        cov = np.linalg.inv(info)
        d = cov @ np.einsum("nij,nj->i", W[inl], e[inl])
        n_in = int(inl.sum())
        r = e[inl] - d
        dof = 2 * (n_in - 1)
        if dof > 0:
            birge = float(np.einsum("ni,nij,nj->", r, W[inl], r)) / dof
            if birge > 1.0:
                cov = cov * birge
    return Offset(d, cov, n_in, True)


def fuse(rows: Sequence[HistoryRow]) -> tuple[np.ndarray, np.ndarray]:
    """Fused position (2,) and covariance (2, 2) of a landmark from its per-run rows
    with sightings: what :func:`~services.mapper.build.build_map` makes of the union
    of the runs' (aligned) sightings.

    A one-run landmark is the mean of its sightings with their spread as covariance
    (the scatter of ONE sighting about the map: the extractor's point moves with the
    viewpoint, so that is what a later pass meets). A multi-run landmark keeps that
    meaning: the sighting-weighted mean of the runs' means, and the mixture covariance
    ``sum_i w_i (P_i + d_i d_i^T)`` (``d_i`` the run's mean minus the fused one), which
    is exactly the spread of the pooled sightings. More runs make that spread better
    known, never smaller than the runs' disagreement, and never a covariance of a mean:
    a map of two runs claims no more precision per landmark than a map of one. Measured
    on the six ACFR holdout stretches (``natnav eval acfr --cv``; docs/maps.md): the
    earlier pass-weighted mean with a shrunk, Birge-inflated covariance of the mean
    made the two-run map worse than the one-run map (run 1 part 2: max 34-44 vs 18-28
    cm); inflated landmarks' wide gates took wrong matches.
    """
    est = [r for r in rows if r.sightings > 0]
    if not est:
        raise ValueError("no per-run estimate to fuse")
    if len(est) == 1:
        return est[0].xy_m.copy(), est[0].cov_m2.copy()
    w = np.array([float(r.sightings) for r in est])
    w = w / w.sum()
    x = np.array([r.xy_m for r in est])
    P = np.array([r.cov_m2 for r in est])
    mean = (w[:, None] * x).sum(axis=0)
    d = x - mean
    cov = (w[:, None, None] * (P + d[:, :, None] * d[:, None, :])).sum(axis=0)
    return mean, 0.5 * (cov + cov.T)


def _totals(state: MapState, ids: np.ndarray, exist: ExistParams) -> Landmarks:
    """The rows of ``ids`` recomputed from their history (position, counts, existence)."""
    lms = state.landmarks
    pos = {int(i): k for k, i in enumerate(lms.ids)}
    idx = np.array([pos[int(i)] for i in ids], dtype=np.int64)
    sub = lms.take(idx)
    xy, cov = sub.xy_m.copy(), sub.cov_m2.copy()
    cnt = {n: getattr(sub, n).copy() for n in ("sightings", "in_view", "seen", "passes_in_view",
                                                "passes_seen", "runs")}
    p_exist = sub.exist_prob.copy()
    for k, i in enumerate(ids):
        rows = state.history.get(int(i), [])
        if not rows:
            continue
        if any(r.sightings > 0 for r in rows):
            xy[k], cov[k] = fuse(rows)
        for n in ("sightings", "in_view", "seen", "passes_in_view", "passes_seen"):
            cnt[n][k] = sum(getattr(r, n) for r in rows)
        cnt["runs"][k] = sum(1 for r in rows if r.sightings > 0)
        p_exist[k] = exist_over_runs([r.llr for r in sorted(rows, key=lambda r: r.run_id)],
                                     exist)
    return sub.replace(xy_m=xy, cov_m2=cov, exist_prob=p_exist, **cnt)


def _counts_rows(state: MapState, run_id: int, scans: Sequence[PosedScan], ids: np.ndarray,
                 est: dict[int, tuple[np.ndarray, np.ndarray, int]], exist: ExistParams
                 ) -> list[HistoryRow]:
    """History rows of run ``run_id`` for landmarks ``ids``: their counts in its
    ``scans``; position from ``est`` (id -> (xy, cov, sightings)) or the map's (then 0
    sightings: a count-only row)."""
    if len(ids) == 0 or not scans:
        return []
    lms = state.landmarks
    pos = {int(i): k for k, i in enumerate(lms.ids)}
    rows = np.array([pos[int(i)] for i in ids], dtype=np.int64)
    vis = view_and_seen(scans, lms.xy_m[rows], exist, lms.seen_dirs[rows])
    c = run_counts(vis, np.array([s.stamp_ns for s in scans]), exist)
    dirs = lms.seen_dirs.copy()
    dirs[rows] = vis.seen_dirs
    state.landmarks = lms.replace(seen_dirs=dirs)
    out = []
    for k, i in enumerate(ids):
        i = int(i)
        if i in est:
            exy, ecov, n = est[i]
        elif c.in_view[k] == 0:
            continue
        else:
            exy, ecov, n = lms.xy_m[pos[i]], lms.cov_m2[pos[i]], 0
        out.append(HistoryRow(i, run_id, state.version, exy, ecov, int(n), int(c.in_view[k]),
                              int(c.seen[k]), int(c.passes_in_view[k]), int(c.passes_seen[k]),
                              float(c.llr[k])))
    return out


def merge_run(state: MapState, scans: Sequence[PosedScan], name: str, source: str = "gps",
              build: BuildParams | None = None, params: MergeParams | None = None,
              exist: ExistParams | None = None, keep_scans: bool = True) -> MergeReport:
    """Add one located run (its scans at their poses, in its own frame) to ``state``.

    The run is mapped alone, aligned to the map (the first run defines the frame),
    fused, and every landmark's counts in this run (and the new landmarks' counts in the
    earlier runs whose scans are known) are added. ``state`` is changed in place.
    """
    p = params or MergeParams()
    ex = exist or ExistParams(assoc_radius_m=(build or BuildParams()).cluster_radius_m)
    own = build_map(scans, build)
    confirmed = state.landmarks.take(state.landmarks.status == CONFIRMED)
    if len(confirmed) == 0:
        off = Offset(np.zeros(2), np.zeros((2, 2)), 0, True)
    else:
        off = align(confirmed, own, p)
    shifted = [s.shifted(off.offset_m) for s in scans]
    run_id = (max(r.run_id for r in state.runs) + 1) if state.runs else 1
    oxy = own.xy_m + off.offset_m
    ocov = own.cov_m2 + off.cov_m2
    ia, ib = _pairs(confirmed.xy_m, oxy, p.match_radius_m)
    est: dict[int, tuple[np.ndarray, np.ndarray, int]] = {}
    for a, b in zip(ia, ib, strict=True):
        est[int(confirmed.ids[a])] = (oxy[b], ocov[b], int(own.sightings[b]))
    new = np.setdiff1d(np.arange(len(own)), ib)
    first = state.next_id()
    new_ids = np.arange(first, first + len(new), dtype=np.int64)
    if len(new):
        add = own.take(new).replace(ids=new_ids, xy_m=oxy[new], cov_m2=ocov[new],
                                    created_version=np.zeros(len(new), np.int64))
        state.landmarks = Landmarks.concat([state.landmarks, add])
        for k, i in zip(new, new_ids, strict=True):
            est[int(i)] = (oxy[k], ocov[k], int(own.sightings[k]))
    # this run's counts of every confirmed landmark (old and new)
    ids_now = state.landmarks.ids[state.landmarks.status == CONFIRMED]
    for row in _counts_rows(state, run_id, shifted, ids_now, est, ex):
        state.history.setdefault(row.landmark_id, []).append(row)
    # the new landmarks' counts in earlier runs with known scans
    for rid, old in state.scans.items():
        for row in _counts_rows(state, rid, old, new_ids, {}, ex):
            state.history.setdefault(row.landmark_id, []).append(row)
    touched = np.array(sorted(state.history), dtype=np.int64)
    touched = touched[np.isin(touched, state.landmarks.ids)]
    if len(touched):
        upd = _totals(state, touched, ex)
        pos = {int(i): k for k, i in enumerate(state.landmarks.ids)}
        rows = np.array([pos[int(i)] for i in upd.ids])
        merged = {n: getattr(state.landmarks, n).copy() for n in
                  Landmarks.__dataclass_fields__}
        for n in merged:
            merged[n][rows] = getattr(upd, n)
        state.landmarks = Landmarks(**merged)
    if keep_scans:
        state.scans[run_id] = shifted
    rec = RunRecord(run_id, name, source, state.version, off.offset_m, off.cov_m2,
                    len(ia), len(new))
    state.runs.append(rec)
    return MergeReport(rec, off, len(ia), len(new), touched)


def map_from_posed_runs(runs: Sequence[Sequence[PosedScan]], build: BuildParams | None = None,
                        params: MergeParams | None = None, exist: ExistParams | None = None,
                        names: Sequence[str] | None = None) -> Landmarks:
    """The confirmed landmarks of a map built from located runs, one after the other
    (:func:`merge_run`; one run = :func:`~services.mapper.build.build_map` plus counts)."""
    state = MapState()
    for k, scans in enumerate(runs):
        merge_run(state, scans, names[k] if names else f"run {k + 1}", "gps", build, params,
                  exist)
    lms = state.landmarks
    return lms.take(lms.status == CONFIRMED)


# ------------------------------------------------------------------ store side
def scans_to_bytes(scans: Sequence[PosedScan]) -> bytes:
    """A compact blob of posed scans (features, poses, and raw scans as float16 when
    every scan has one with the same beams)."""
    n = np.array([len(s.range_m) for s in scans], dtype=np.int64)
    arrays: dict[str, np.ndarray] = {
        "stamp_ns": np.array([s.stamp_ns for s in scans], dtype=np.int64),
        "pose": np.array([s.pose for s in scans], dtype=float).reshape(-1, 3),
        "n": n,
        "range_m": np.concatenate([np.asarray(s.range_m, float) for s in scans])
        if scans else np.zeros(0),
        "bearing_rad": np.concatenate([np.asarray(s.bearing_rad, float) for s in scans])
        if scans else np.zeros(0),
        "kind": np.concatenate([np.asarray(s.kind, np.int64) for s in scans]).astype(np.int8)
        if scans else np.zeros(0, np.int8),
    }
    views = [np.asarray(s.view_bearing_rad, float) for s in scans
             if s.view_bearing_rad is not None and s.view_range_m is not None]
    if scans and len(views) == len(scans):
        b0 = views[0]
        if all(v.shape == b0.shape and np.allclose(v, b0) for v in views):
            arrays["view_bearing_rad"] = b0
            arrays["view_range_m"] = np.array([s.view_range_m for s in scans], dtype=np.float16)
    buf = io.BytesIO()
    np.savez_compressed(buf, allow_pickle=False, **arrays)
    return buf.getvalue()


def scans_from_bytes(blob: bytes) -> list[PosedScan]:
    """The scans of :func:`scans_to_bytes`."""
    with np.load(io.BytesIO(blob)) as z:
        a = {k: z[k] for k in z.files}
    edges = np.concatenate([[0], np.cumsum(a["n"])])
    has_view = "view_range_m" in a
    out = []
    for k in range(len(a["stamp_ns"])):
        sl = slice(int(edges[k]), int(edges[k + 1]))
        out.append(PosedScan(int(a["stamp_ns"][k]), a["pose"][k], a["range_m"][sl],
                             a["bearing_rad"][sl], a["kind"][sl].astype(np.int64),
                             a["view_range_m"][k].astype(float) if has_view else None,
                             a["view_bearing_rad"] if has_view else None))
    return out


def load_state(store: MapStore) -> MapState:
    """The map of a store as a :class:`MapState` (a landmark without history gets one
    run-0 row from its stored estimate, so it takes part in fusion)."""
    lms = store.all(provisional=None)
    history: dict[int, list[HistoryRow]] = {}
    for row in store.history():
        history.setdefault(row.landmark_id, []).append(row)
    for k, i in enumerate(lms.ids):
        if int(i) not in history and lms.status[k] == CONFIRMED:
            history[int(i)] = [HistoryRow(
                int(i), 0, int(lms.created_version[k]), lms.xy_m[k], lms.cov_m2[k],
                max(int(lms.sightings[k]), 1), int(lms.in_view[k]), int(lms.seen[k]),
                int(lms.passes_in_view[k]), int(lms.passes_seen[k]),
                _llr_of(float(lms.exist_prob[k])))]  # an older map's: one seen pass
    runs = store.runs()
    scans = {}
    for r in runs:
        blob = store.run_scans(r.run_id)
        if blob is not None:
            scans[r.run_id] = scans_from_bytes(blob)
    return MapState(lms, history, runs, scans, store.version)


def _llr_of(p: float, exist: ExistParams | None = None) -> float:
    """The log-likelihood ratio that gives existence ``p`` from the prior; ``p`` 1 (an
    older map's "no evidence against") counts as one pass with a sighting."""
    e = exist or ExistParams()
    if p >= 1.0 - 1e-6:
        return math.log(e.max_detect / e.false_alarm)
    p = max(p, 1e-9)
    return math.log(p / (1 - p)) - math.log(e.prior / (1 - e.prior))


def save_state(store: MapStore, state: MapState, keep_scans: bool = True) -> int:
    """Write ``state`` (loaded from ``store``, or new for an empty one) back: every
    landmark and history row, and the runs the store does not have yet (with their scans
    when ``keep_scans``); returns the new version, also set on ``state``."""
    first_new = store.next_run_id()
    runs = [(r, scans_to_bytes(state.scans[r.run_id]) if keep_scans and r.run_id in state.scans
             else None) for r in state.runs if r.run_id >= first_new]
    rows = [r for hs in state.history.values() for r in hs]
    version = store.commit(state.landmarks, runs, rows)
    state.version = version
    return version
