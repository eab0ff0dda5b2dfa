"""Cross-validation of the map + localizer on logged runs (``natnav eval acfr --cv``).

A navigation system is judged on data it was not tuned on. With a folder of runs of one
place (each with RTK GPS), every split that can be made is localised and scored with the
one scorer (:mod:`services.scoring.metrics`):

- ``pair``: the map from one run, localising another (every ordered pair);
- ``holdout``: the map from every run with the scored stretch of the target run held
  out of it (its sightings made during the stretch are dropped); the target run is
  localised whole and scored only on that stretch. Each holdout row also carries the
  same stretch scored on the best one-run map (``one_run_*``): a map from more data must
  not be worse (within :data:`NEVER_WORSE_TOL_MAX_M`, :data:`NEVER_WORSE_TOL_RMS_M`);
- ``region``: the map keeps only the landmarks inside a half-plane region (west, east,
  south or north cut at the target run's 30 % / 70 % quantile of x or y), and the
  target run drives out of it: in-map and out-of-map are scored separately.

"In map" (every split): the truth position lies inside the convex hull of the map's
landmarks. The worst value over the splits is what the summary reports
(:func:`summarize`); a split's row holds the numbers it is judged by
(:data:`ROW_KEYS`).

Pure except for the localizer runs it drives: no I/O, no clock (the caller loads the
runs and prints).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from scipy.spatial import Delaunay

from navdata.acfr import AcfrRun, GpsLog, LaserLog, UteLog
from protocol.pose2d import polar_to_world
from protocol.vehicle import VehicleGeometry
from services.evaluation.pipeline import (
    Localized,
    for_mapping,
    gps_truth,
    localize_run,
    map_view,
)
from services.extractor.features import ScanFeatures
from services.localizer.core import LocalizerConfig
from services.localizer.filters import FilterBackend
from services.mapper.build import BuildParams, PosedScan
from services.mapper.merge import map_from_posed_runs
from services.mapper.store import Landmarks
from services.mapper.survey import located_scans, reference_poses
from services.scoring.metrics import Errors, Score, Truth, moving_mask, score

Progress = Callable[[str], None]
BackendFactory = Callable[[np.ndarray, np.ndarray], FilterBackend]
#: The filter backend of a split, from the split's map (None = the localizer's default).
BackendFor = Callable[[Landmarks], BackendFactory | None]
NS_PER_S = 1_000_000_000
#: Holdout stretches per target run (equal shares of its moving time).
HOLDOUT_STRETCHES = 3
#: Region splits cut the map at these quantiles of the target run's path (share of the
#: path outside the map: about 30 %).
REGION_QUANTILES = (0.3, 0.7)
#: A standstill (for the drift metric): truth slower than this ...
STANDSTILL_SPEED_MPS = 0.05
#: ... for at least this long.
STANDSTILL_MIN_S = 5.0
#: "More data is never worse": a holdout stretch on the map of every run may exceed the
#: best one-run map's max / RMS on it by at most this (m). It is the localizer's own
#: response to a map change the size of the two-run map's frame uncertainty (alignment
#: std 0.9 cm): translating or jittering a one-run map by 1 cm moves a stretch's max by
#: a std of 0.2-0.8 cm and its RMS by 0.05-0.15 cm (ACFR holdouts, map and map_aided
#: backends; two stretches whose max bifurcates under it, 17-47 cm, left out), so about
#: twice the typical std. ``more_data_worst_margin_*`` report the margins themselves.
NEVER_WORSE_TOL_MAX_M = 0.01
NEVER_WORSE_TOL_RMS_M = 0.002
#: Targets of issue [4/8] (docs/localizer.md "On data it has not seen").
TARGETS = {
    "max_pos_in_map_m": 0.25, "max_pos_out_of_map_m": 0.40, "rms_pos_m": 0.08,
    "max_heading_moving_deg": 2.0, "within_2sigma": 0.90, "mean_nees_pos": 4.0,
    "lost_precision": 0.90, "lost_recall": 0.90,
}


@dataclass(frozen=True)
class RunData:
    """One run, prepared once for every split.

    Attributes:
        run: the logged run. feats: per scan the landmarks (None = dropped scan).
        scan_pose: (S, 3) reference (GPS + odometry) laser pose at each scan stamp.
        truth: the RTK truth (:func:`services.evaluation.pipeline.gps_truth`).
    """

    run: AcfrRun
    feats: Sequence[ScanFeatures | None]
    scan_pose: np.ndarray
    truth: Truth

    @staticmethod
    def make(run: AcfrRun, feats: Sequence[ScanFeatures | None], geom: VehicleGeometry) -> RunData:
        """Reference poses and truth of ``run`` with its extracted ``feats``."""
        return RunData(run, list(feats), reference_poses(run, geom, run.laser.stamp_ns),
                       gps_truth(run, geom))


@dataclass(frozen=True)
class Region:
    """A half-plane of the world: ``axis`` 0 (x) or 1 (y); keep ``>= cut_m`` when
    ``keep_high`` else ``<= cut_m``; ``name`` says which side is cut away."""

    name: str
    axis: int
    cut_m: float
    keep_high: bool

    def inside(self, xy_m: np.ndarray) -> np.ndarray:
        """(N,) bool: the points (N, 2) inside the kept region."""
        v = np.asarray(xy_m, dtype=float).reshape(-1, 2)[:, self.axis]
        return np.asarray(v >= self.cut_m if self.keep_high else v <= self.cut_m)


@dataclass(frozen=True)
class Split:
    """One cross-validation split.

    Attributes:
        name: a short unique label. kind: ``pair``, ``holdout`` or ``region``.
        map_runs: runs whose sightings build the map. run: the run localised.
        held_out_ns: (start, end) of the target run's scored stretch, whose sightings are
            kept out of the map (holdout), or None.
        region: the map keeps only sightings inside it (region splits), or None.
    """

    name: str
    kind: str
    map_runs: tuple[int, ...]
    run: int
    held_out_ns: tuple[int, int] | None = None
    region: Region | None = None


def moving_span_ns(data: RunData) -> tuple[int, int]:
    """First and last truth stamp at which the run moves (or its whole span)."""
    mv = moving_mask(data.truth, STANDSTILL_SPEED_MPS * 4)
    t = data.truth.stamp_ns
    if not mv.any():
        return int(t[0]), int(t[-1])
    idx = np.flatnonzero(mv)
    return int(t[idx[0]]), int(t[idx[-1]])


def make_splits(data: dict[int, RunData], stretches: int = HOLDOUT_STRETCHES) -> list[Split]:
    """Every split of the runs in ``data`` (at least two runs)."""
    runs = sorted(data)
    out: list[Split] = []
    for a in runs:
        for b in runs:
            if a != b:
                out.append(Split(f"map {a} -> run {b}", "pair", (a,), b))
    for b in runs:
        t0, t1 = moving_span_ns(data[b])
        edges = np.linspace(t0, t1, stretches + 1).astype(np.int64)
        for k in range(stretches):
            lo, hi = int(edges[k]), int(edges[k + 1])
            out.append(Split(f"holdout run {b} part {k + 1}/{stretches}", "holdout",
                             tuple(runs), b, held_out_ns=(lo, hi)))
    for a in runs:
        for b in runs:
            if a == b:
                continue
            xy = data[b].truth.xy_m
            for axis, names in ((0, ("west", "east")), (1, ("south", "north"))):
                q_lo = float(np.quantile(xy[:, axis], REGION_QUANTILES[0]))
                q_hi = float(np.quantile(xy[:, axis], REGION_QUANTILES[1]))
                out.append(Split(f"map {a} {names[0]}-out -> run {b}", "region", (a,), b,
                                 region=Region(f"{names[0]}-out", axis, q_lo, True)))
                out.append(Split(f"map {a} {names[1]}-out -> run {b}", "region", (a,), b,
                                 region=Region(f"{names[1]}-out", axis, q_hi, False)))
    return out


def posed_scans(data: RunData, held_out_ns: tuple[int, int] | None = None,
                region: Region | None = None) -> list[PosedScan]:
    """The run's scans at their reference poses with their raw scans, as ``natnav map
    build`` locates them (:func:`services.mapper.survey.located_scans`): scans inside
    ``held_out_ns`` dropped, observations outside ``region`` (world position) dropped.
    A scan without (kept) observations stays: it is evidence for the landmarks' in-view
    counts."""
    out: list[PosedScan] = []
    for s in located_scans(data.run, for_mapping(data.feats), None, data.scan_pose):
        if held_out_ns is not None and held_out_ns[0] <= s.stamp_ns <= held_out_ns[1]:
            continue
        if region is not None and len(s.range_m):
            keep = region.inside(polar_to_world(s.pose, s.range_m, s.bearing_rad))
            s = replace(s, range_m=s.range_m[keep], bearing_rad=s.bearing_rad[keep],
                        kind=s.kind[keep])
        out.append(s)
    return out


def split_map(split: Split, data: dict[int, RunData], params: BuildParams) -> Landmarks:
    """The map of a split (see :class:`Split`), built as ``natnav map build --runs``
    builds it (:func:`services.mapper.merge.map_from_posed_runs`): each map run mapped
    alone, aligned to the first, fused, and every landmark counted in every run (its
    existence probability)."""
    runs = [posed_scans(data[n], split.held_out_ns if n == split.run else None, split.region)
            for n in split.map_runs]
    return map_from_posed_runs(runs, params, names=[f"run {n}" for n in split.map_runs])


def in_map_mask(truth: Truth, map_xy_m: np.ndarray) -> np.ndarray:
    """(N,) bool: truth positions inside the convex hull of the map's landmarks."""
    if len(map_xy_m) < 3:
        return np.zeros(len(truth), dtype=bool)
    try:
        tri = Delaunay(map_xy_m)
    except Exception:  # noqa: BLE001 - degenerate (collinear) maps have no area
        return np.zeros(len(truth), dtype=bool)
    return np.asarray(tri.find_simplex(truth.xy_m) >= 0)


def cut_run(data: RunData, end_ns: int) -> RunData:
    """The run up to ``end_ns`` (every log and the features cut)."""
    r = data.run
    u = r.ute.stamp_ns <= end_ns
    la = r.laser.stamp_ns <= end_ns
    g = r.gps.stamp_ns <= end_ns
    run = replace(r, ute=UteLog(r.ute.stamp_ns[u], r.ute.speed_mps[u], r.ute.steer_rad[u]),
                  laser=LaserLog(r.laser.stamp_ns[la], r.laser.range_m[la],
                                 r.laser.intensity[la], r.laser.bearing_rad),
                  gps=GpsLog(r.gps.stamp_ns[g], r.gps.xy_m[g], r.gps.sigma_m[g]))
    t = data.truth
    truth = Truth(t.stamp_ns[g], t.xy_m[g], t.phi_rad[g], t.sigma_m[g])
    return RunData(run, [f for f, k in zip(data.feats, la, strict=True) if k],
                   data.scan_pose[la], truth)


def shortened(data: dict[int, RunData], duration_s: float | None) -> dict[int, RunData]:
    """Each run up to ``duration_s`` after it starts to move (all of it when None): the
    targets of a quick cv, whose splits (:func:`make_splits`) are made from these."""
    if duration_s is None:
        return data
    return {n: cut_run(d, moving_span_ns(d)[0] + int(duration_s * NS_PER_S))
            for n, d in data.items()}


def standstill_drift_m(errors: Errors, truth: Truth) -> float:
    """Largest change of the position error over a standstill (the truth still for at
    least :data:`STANDSTILL_MIN_S`): repeated observations must not move the pose."""
    if len(errors) < 2:
        return 0.0
    still = ~moving_mask(truth, STANDSTILL_SPEED_MPS)[errors.index]
    t = errors.stamp_ns.astype(np.float64) / NS_PER_S
    worst = 0.0
    edges = np.flatnonzero(np.diff(still.astype(np.int8))) + 1
    for seg in np.split(np.arange(len(still)), edges):
        if not still[seg[0]] or t[seg[-1]] - t[seg[0]] < STANDSTILL_MIN_S:
            continue
        e = errors.err[seg, :2]
        worst = max(worst, float(np.max(np.hypot(*(e - e[0]).T))))
    return worst


#: The numbers of one split's row (``--json`` ``cv.splits[i]``; NaN -> null).
ROW_KEYS = (
    "name", "kind", "map_runs", "run", "map_landmarks", "truth_samples", "in_map_share",
    "rms_pos_m", "max_pos_m", "rms_pos_in_map_m", "max_pos_in_map_m", "rms_pos_out_of_map_m",
    "max_pos_out_of_map_m", "max_heading_moving_deg", "within_2sigma_x", "within_2sigma_y",
    "mean_nees_pos", "lost_precision", "lost_recall", "truly_lost", "lost_claimed", "lost_s",
    "standstill_drift_m", "one_run_rms_pos_m", "one_run_max_pos_m",
)


@dataclass
class SplitResult:
    """A localised split: its row (:data:`ROW_KEYS`) and the localised run."""

    split: Split
    row: dict[str, Any]
    localized: Localized | None = field(default=None, repr=False)


def _v(s: Score, name: str) -> float:
    return float(s.values[name])


def score_split(split: Split, loc: Localized, lms: Landmarks, scored: np.ndarray,
                ) -> dict[str, Any]:
    """The row of a localised split; ``scored`` (N,) bool: the truth samples it is judged
    on (its stretch)."""
    truth = loc.record.truth
    inside = in_map_mask(truth, lms.xy_m)
    s_all = score(loc.record, mask=scored, innovations_of=False)
    s_in = score(loc.record, mask=scored & inside, innovations_of=False)
    s_out = score(loc.record, mask=scored & ~inside, innovations_of=False)
    n = int(scored.sum())
    return {
        "name": split.name, "kind": split.kind, "map_runs": list(split.map_runs),
        "run": split.run, "map_landmarks": len(lms), "truth_samples": n,
        "in_map_share": float((scored & inside).sum() / n) if n else math.nan,
        "rms_pos_m": _v(s_all, "rms_pos_m"), "max_pos_m": _v(s_all, "max_pos_m"),
        "rms_pos_in_map_m": _v(s_in, "rms_pos_m"), "max_pos_in_map_m": _v(s_in, "max_pos_m"),
        "rms_pos_out_of_map_m": _v(s_out, "rms_pos_m"),
        "max_pos_out_of_map_m": _v(s_out, "max_pos_m"),
        "max_heading_moving_deg": _v(s_all, "max_heading_moving_deg"),
        "within_2sigma_x": _v(s_all, "within_2sigma_x"),
        "within_2sigma_y": _v(s_all, "within_2sigma_y"),
        "mean_nees_pos": _v(s_all, "mean_nees_pos"),
        "lost_precision": _v(s_all, "lost_precision"), "lost_recall": _v(s_all, "lost_recall"),
        "truly_lost": int(_v(s_all, "truly_lost")), "lost_claimed": int(_v(s_all, "lost_claimed")),
        "lost_s": _v(s_all, "lost_s"),
        "standstill_drift_m": standstill_drift_m(s_all.errors, truth),
        "one_run_rms_pos_m": math.nan, "one_run_max_pos_m": math.nan,
    }


def stretch_mask(truth: Truth, window_ns: tuple[int, int] | None) -> np.ndarray:
    """(N,) bool: truth samples inside the window (all when None)."""
    if window_ns is None:
        return np.ones(len(truth), dtype=bool)
    t = truth.stamp_ns
    return np.asarray((t >= window_ns[0]) & (t <= window_ns[1]))


def run_cv(data: dict[int, RunData], config: LocalizerConfig, build: BuildParams,
           backend_for: BackendFor | None = None, duration_s: float | None = None,
           splits: Sequence[Split] | None = None, progress: Progress | None = None,
           ) -> list[SplitResult]:
    """Localise and score every split (default :func:`make_splits`).

    Args:
        data: the runs (features, reference poses, truth) by number.
        config: the localizer configuration (the eval's); backend_for: the backend
            factory of a split from its map (as the ``backend_factory`` of
            :func:`services.evaluation.pipeline.localize_run`), or None for the default.
        duration_s: localise each target run only up to ``duration_s`` after it starts
            to move (a standstill at its start is kept; the maps still use the whole
            map runs); for quick checks (CI).
    """
    targets = shortened(data, duration_s)
    todo = list(splits) if splits is not None else make_splits(targets)
    out: list[SplitResult] = []
    pair_of: dict[tuple[int, int], SplitResult] = {}
    for i, sp in enumerate(todo):
        lms = split_map(sp, data, build)
        tgt = targets[sp.run]
        if progress:
            progress(f"cv {i + 1}/{len(todo)}: {sp.name} ({len(lms)} landmarks)")
        loc = localize_run(tgt.run, map_view(lms), tgt.feats, config,
                           backend_factory=backend_for(lms) if backend_for else None,
                           start_std_from_gps=True)
        scored = stretch_mask(loc.record.truth, sp.held_out_ns)
        res = SplitResult(sp, score_split(sp, loc, lms, scored), loc)
        if sp.kind == "pair":
            pair_of[(sp.map_runs[0], sp.run)] = res
        out.append(res)
    for res in out:
        if res.split.kind != "holdout":
            continue
        others = [pair_of[(a, res.split.run)] for a in res.split.map_runs
                  if (a, res.split.run) in pair_of]
        best_rms, best_max = math.nan, math.nan
        for one in others:  # the best one-run map: more data is never worse than any less
            assert one.localized is not None
            m = stretch_mask(one.localized.record.truth, res.split.held_out_ns)
            s = score(one.localized.record, mask=m, innovations_of=False)
            best_rms = np.nanmin([best_rms, _v(s, "rms_pos_m")])
            best_max = np.nanmin([best_max, _v(s, "max_pos_m")])
        res.row["one_run_rms_pos_m"] = float(best_rms)
        res.row["one_run_max_pos_m"] = float(best_max)
    return out


def _worst(rows: list[dict[str, Any]], key: str, fn: Callable[..., float]) -> float:
    vals = [float(r[key]) for r in rows if r[key] is not None and math.isfinite(float(r[key]))]
    return float(fn(vals)) if vals else math.nan


def summarize(results: Sequence[SplitResult]) -> dict[str, Any]:
    """The ``cv`` object of ``--json``: the worst value of each target over the splits
    and every split's row."""
    rows = [r.row for r in results]
    two_sigma = [dict(r, w2=min(r["within_2sigma_x"], r["within_2sigma_y"])) for r in rows]
    claimed = sum(int(r["lost_claimed"]) for r in rows)
    truly = sum(int(r["truly_lost"]) for r in rows)
    hits = sum(float(r["lost_precision"]) * int(r["lost_claimed"]) for r in rows
               if r["lost_precision"] is not None and math.isfinite(float(r["lost_precision"])))
    holdouts = [r for r in rows if r["kind"] == "holdout"]
    compared = [r for r in holdouts if math.isfinite(r["one_run_max_pos_m"])]
    margin_max = max((r["max_pos_m"] - r["one_run_max_pos_m"] for r in compared),
                     default=math.nan)
    margin_rms = max((r["rms_pos_m"] - r["one_run_rms_pos_m"] for r in compared),
                     default=math.nan)
    never_worse = all(r["max_pos_m"] <= r["one_run_max_pos_m"] + NEVER_WORSE_TOL_MAX_M
                      and r["rms_pos_m"] <= r["one_run_rms_pos_m"] + NEVER_WORSE_TOL_RMS_M
                      for r in compared)
    out: dict[str, Any] = {
        "worst_max_pos_m": _worst(rows, "max_pos_in_map_m", max),
        "worst_max_pos_out_of_map_m": _worst(rows, "max_pos_out_of_map_m", max),
        "worst_rms_pos_m": _worst(rows, "rms_pos_m", max),
        "min_within_2sigma": _worst(two_sigma, "w2", min),
        "max_nees_pos": _worst(rows, "mean_nees_pos", max),
        "lost_precision": _worst(rows, "lost_precision", min),
        "lost_recall": _worst(rows, "lost_recall", min),
        "lost_claimed": claimed, "truly_lost": truly,
        "lost_precision_pooled": hits / claimed if claimed else 1.0,
        "lost_recall_pooled": hits / truly if truly else 1.0,
        "worst_max_heading_moving_deg": _worst(rows, "max_heading_moving_deg", max),
        "max_standstill_drift_m": _worst(rows, "standstill_drift_m", max),
        "more_data_never_worse": bool(never_worse),
        "more_data_worst_margin_max_m": margin_max,
        "more_data_worst_margin_rms_m": margin_rms,
        "splits": [_clean(r) for r in rows],
    }
    return {k: (_clean_float(v) if isinstance(v, float) else v) for k, v in out.items()}


def targets_met(cv: dict[str, Any]) -> dict[str, bool]:
    """Which targets of :data:`TARGETS` the summary meets (a missing value fails)."""
    def ok(v: float | None, bound: float, upper: bool = True) -> bool:
        return v is not None and (v <= bound if upper else v >= bound)
    return {
        "max_pos_in_map_m": ok(cv["worst_max_pos_m"], TARGETS["max_pos_in_map_m"]),
        "max_pos_out_of_map_m": ok(cv["worst_max_pos_out_of_map_m"],
                                   TARGETS["max_pos_out_of_map_m"]),
        "rms_pos_m": ok(cv["worst_rms_pos_m"], TARGETS["rms_pos_m"]),
        "max_heading_moving_deg": ok(cv["worst_max_heading_moving_deg"],
                                     TARGETS["max_heading_moving_deg"]),
        "within_2sigma": ok(cv["min_within_2sigma"], TARGETS["within_2sigma"], upper=False),
        "mean_nees_pos": ok(cv["max_nees_pos"], TARGETS["mean_nees_pos"]),
        "lost_precision": ok(cv["lost_precision"], TARGETS["lost_precision"], upper=False),
        "lost_recall": ok(cv["lost_recall"], TARGETS["lost_recall"], upper=False),
    }


def _clean_float(v: float) -> float | None:
    return round(v, 5) if math.isfinite(v) else None


def _clean(row: dict[str, Any]) -> dict[str, Any]:
    return {k: (_clean_float(v) if isinstance(v, float) else v) for k, v in row.items()}


def _cm(v: Any) -> str:
    return "   -" if v is None or not math.isfinite(float(v)) else f"{float(v) * 100:5.1f}"


def _f(v: Any, fmt: str, width: int) -> str:
    return "-".rjust(width) if v is None or not math.isfinite(float(v)) else format(v, fmt)


def format_table(cv: dict[str, Any]) -> str:
    """The cv table (one line per split, then the worst values and the targets)."""
    head = (f"{'split':<34} {'lms':>4} {'in%':>4} {'rms':>5} {'max':>5} {'maxin':>5} "
            f"{'maxout':>6} {'hdg':>5} {'2s_x':>5} {'2s_y':>5} {'nees':>6} {'lostP':>5} "
            f"{'lostR':>5} {'drift':>5} {'1run':>5} {'1rms':>5}")
    lines = ["cross-validation (positions in cm, heading max while moving in deg)", head,
             "-" * len(head)]
    for r in cv["splits"]:
        lines.append(
            f"{r['name']:<34} {r['map_landmarks']:>4} {_f(r['in_map_share'] and r['in_map_share'] * 100, '4.0f', 4)} "
            f"{_cm(r['rms_pos_m'])} {_cm(r['max_pos_m'])} {_cm(r['max_pos_in_map_m'])} "
            f"{_cm(r['max_pos_out_of_map_m']):>6} {_f(r['max_heading_moving_deg'], '5.2f', 5)} "
            f"{_f(r['within_2sigma_x'], '5.2f', 5)} {_f(r['within_2sigma_y'], '5.2f', 5)} "
            f"{_f(r['mean_nees_pos'], '6.2f', 6)} {_f(r['lost_precision'], '5.2f', 5)} "
            f"{_f(r['lost_recall'], '5.2f', 5)} {_cm(r['standstill_drift_m'])} "
            f"{_cm(r['one_run_max_pos_m'])} {_cm(r['one_run_rms_pos_m'])}")
    lines.append("-" * len(head))
    met = targets_met(cv)
    rows = [
        ("worst max in map", _cm(cv["worst_max_pos_m"]) + " cm", "<= 25 cm", met["max_pos_in_map_m"]),
        ("worst max out of map", _cm(cv["worst_max_pos_out_of_map_m"]) + " cm", "<= 40 cm",
         met["max_pos_out_of_map_m"]),
        ("worst rms", _cm(cv["worst_rms_pos_m"]) + " cm", "<= 8 cm", met["rms_pos_m"]),
        ("worst heading max moving", _f(cv["worst_max_heading_moving_deg"], ".2f", 4) + " deg",
         "<= 2 deg", met["max_heading_moving_deg"]),
        ("min within 2 sigma (x, y)", _f(cv["min_within_2sigma"], ".3f", 5), ">= 0.90",
         met["within_2sigma"]),
        ("max mean NEES (2 dof)", _f(cv["max_nees_pos"], ".2f", 5), "<= 4", met["mean_nees_pos"]),
        ("min lost precision", _f(cv["lost_precision"], ".3f", 5), ">= 0.90", met["lost_precision"]),
        ("min lost recall", _f(cv["lost_recall"], ".3f", 5), ">= 0.90", met["lost_recall"]),
        ("lost precision, recall pooled",
         f"{_f(cv['lost_precision_pooled'], '.2f', 4)} {_f(cv['lost_recall_pooled'], '.2f', 4)}",
         "", True),
        ("max standstill drift", _cm(cv["max_standstill_drift_m"]) + " cm", "", True),
        ("more data never worse", str(cv["more_data_never_worse"]), "True",
         bool(cv["more_data_never_worse"])),
        ("  worst margin max, rms", f"{_cm(cv['more_data_worst_margin_max_m'])} "
         f"{_cm(cv['more_data_worst_margin_rms_m'])} cm",
         f"<= {NEVER_WORSE_TOL_MAX_M * 100:.0f}, {NEVER_WORSE_TOL_RMS_M * 100:.1f}", True),
    ]
    for name, val, target, good in rows:
        lines.append(f"{name:<28} {val:>12}  {target:<9} {'ok' if good else 'MISSED' if target else ''}")
    return "\n".join(lines)
