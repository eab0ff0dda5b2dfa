"""Global relocalization from random unknown starts, in-process (the bench and its test).

For each case (a map and a run localised in it: the ACFR runs, the simulated lots),
each random start takes the run from a random time on, gives the localizer a random
pose it does not trust (``start_trusted=False``, anywhere in the map's bounding box,
any heading) and a :class:`~services.localizer.relocalize.Relocalizer`, and replays
odometry and scan landmarks (no GPS, no set-pose) through the one replay loop until
the status is ``tracking``. Then, for ``after_s`` more seconds, every ``tracking`` pose
is scored against the truth with the one scorer.

- **time to relocalize**: seconds of *driving* (odometry speed above the localizer's
  ``moving_speed_mps``) from the start to the first ``tracking`` pose;
- **wrong acceptance**: a ``tracking`` pose within ``after_s`` of the acceptance more
  than ``wrong_m`` (1 m: another place, not a less accurate fix) from the truth.

Starts are drawn among the scans that are followed by at least ``min_drive_s`` of
driving (a start on a vehicle that never moves again cannot relocalize by design).

- **out of reach in 5 s**: a start whose first ``reach_s`` (5 s) of driving shows fewer
  than ``reach_landmarks`` (3: the fewest that fix a pose in 2D without an alias by
  construction) distinct landmarks, counted from what the extractor reported (each
  scan's landmarks placed by the true pose, one landmark per ``reach_cluster_m``). The
  5 s target cannot be met from such a start; it is counted, never dropped.
- **how close a wrong place came**: over every search before the acceptance, the
  largest margin (``margin_inliers``) of a best hypothesis at a wrong place that had
  the support of an offer, and (with ``reloc_bank``) the largest likelihood ratio of
  a bank leader at a wrong place ready for an offer (``bank_llr_bound``).
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from protocol.vehicle import DEFAULT_PROFILE, VehicleProfile, load_profile
from services.extractor.features import ScanFeatures
from services.localizer.core import Localizer, LocalizerConfig, PoseEstimate
from services.localizer.mapview import MapView
from services.localizer.relocalize import Relocalizer, RelocParams
from services.mapper.build import BuildParams
from services.scoring.metrics import RunRecord, Track, Truth, score
from services.scoring.replay import ExtractorChoice, RunInputs, extract_features, replay_steps

NS_PER_S = 1_000_000_000
#: How the maps are built: as ``natnav map build`` and ``natnav eval`` (the spread of
#: single sightings, 0.6 m clusters).
MAP_PARAMS = BuildParams(cluster_radius_m=0.6, cov_of_mean=False)
Progress = Callable[[str], None]


@dataclass
class Case:
    """A map and a run to relocalize in it.

    Attributes:
        name: e.g. ``acfr map 1 -> run 2`` or ``sim dense_lot``.
        view: the whole map. inputs: the run's odometry and scans.
        features: the extractor's landmarks of each scan (None: dropped).
        truth: ground truth of the laser point (RTK GPS, or the simulator's pose).
        config: localizer config (geometry, noise) of the run.
    """

    name: str
    view: MapView
    inputs: RunInputs
    features: list[ScanFeatures | None]
    truth: Truth
    config: LocalizerConfig


@dataclass(frozen=True)
class StartResult:
    """One random start.

    Attributes:
        t0_s: start, seconds into the run. drive_s: driving until ``tracking`` (NaN:
        never). wall_s: simulated seconds until then. worst_m: largest error of a
        tracking pose within ``after_s`` (NaN when none). wrong: worst_m > wrong_m.
        verify_failed: offered poses the EKF check rejected.
    """

    t0_s: float
    drive_s: float
    wall_s: float
    worst_m: float
    wrong: bool
    verify_failed: int
    landmarks_5s: int = -1
    wrong_margin: float = math.nan
    wrong_llr: float = math.nan


#: Driving (s) of the target, the landmarks a start must see in it to be in reach, and
#: the radius within which sightings are one landmark (the map's cluster radius).
REACH_S = 5.0
REACH_LANDMARKS = 3
REACH_CLUSTER_M = 0.6


def landmarks_in_reach(case: Case, sub: RunInputs, feats: Sequence[ScanFeatures | None],
                       drive: np.ndarray, reach_s: float = REACH_S) -> int:
    """Distinct landmarks the extractor reported during the first ``reach_s`` of driving
    of a start (placed by the true laser pose; one per :data:`REACH_CLUSTER_M`)."""
    from protocol.pose2d import polar_to_world  # noqa: PLC0415
    from services.localizer.relocalize import cluster_points  # noqa: PLC0415

    T = case.truth
    if not len(T):
        return -1
    at_scan = np.interp(sub.scan_stamp_ns.astype(float), sub.odom_stamp_ns.astype(float), drive)
    phi = np.unwrap(np.nan_to_num(T.phi_rad))
    pts = []
    for k, f in enumerate(feats):
        if f is None or at_scan[k] > reach_s or not len(f.range_m):
            continue
        t = float(sub.scan_stamp_ns[k])
        pose = (float(np.interp(t, T.stamp_ns, T.xy_m[:, 0])),
                float(np.interp(t, T.stamp_ns, T.xy_m[:, 1])), float(np.interp(t, T.stamp_ns, phi)))
        pts.append(polar_to_world(pose, f.range_m, f.bearing_rad))
    if not pts:
        return 0
    _, count, _ = cluster_points(np.concatenate(pts), REACH_CLUSTER_M)
    return int(len(count))


def _moving_drive_s(inputs: RunInputs, moving_mps: float) -> np.ndarray:
    """(N,) cumulative driving seconds at each odometry sample."""
    t = inputs.odom_stamp_ns.astype(np.float64) / NS_PER_S
    dt = np.diff(t, prepend=t[:1])
    moving = np.abs(np.concatenate([[0.0], inputs.speed_mps[:-1]])) >= moving_mps
    return np.cumsum(np.where(moving, dt, 0.0))


def random_starts(case: Case, n: int, rng: np.random.Generator,
                  min_drive_s: float = 12.0) -> np.ndarray:
    """(n,) start stamps (ns): scans followed by at least ``min_drive_s`` of driving."""
    inp = case.inputs
    drive = _moving_drive_s(inp, case.config.moving_speed_mps)
    at_scan = np.interp(inp.scan_stamp_ns.astype(float), inp.odom_stamp_ns.astype(float), drive)
    ok = np.flatnonzero(drive[-1] - at_scan >= min_drive_s)
    if not len(ok):
        return np.zeros(0, dtype=np.int64)
    return np.asarray(inp.scan_stamp_ns[rng.choice(ok, size=n, replace=True)], dtype=np.int64)


def _slice(case: Case, t0_ns: int) -> tuple[RunInputs, list[ScanFeatures | None]]:
    inp = case.inputs
    o = inp.odom_stamp_ns >= t0_ns
    s = inp.scan_stamp_ns >= t0_ns
    sub = RunInputs(inp.odom_stamp_ns[o], inp.speed_mps[o], inp.steer_rad[o],
                    inp.scan_stamp_ns[s], inp.ranges_m[s], inp.bearing_rad, inp.intensity[s])
    feats = [f for f, k in zip(case.features, s, strict=True) if k]
    return sub, feats


def run_start(case: Case, t0_ns: int, rng: np.random.Generator, *,
              params: RelocParams | None = None, max_drive_s: float = 30.0,
              after_s: float = 10.0, wrong_m: float = 1.0) -> StartResult:
    """Relocalize from an unknown pose at ``t0_ns`` (see the module docstring)."""
    lo, hi = case.view.xy_m.min(axis=0), case.view.xy_m.max(axis=0)
    guess = (float(rng.uniform(lo[0], hi[0])), float(rng.uniform(lo[1], hi[1])),
             float(rng.uniform(-math.pi, math.pi)))
    cfg = replace(case.config, start_trusted=False, initial_pose=guess, reorder_window_s=0.0)
    loc = Localizer(cfg, map_view=case.view, relocalizer=Relocalizer(params))
    sub, feats = _slice(case, t0_ns)
    estimates: list[PoseEstimate] = []
    drive = _moving_drive_s(sub, cfg.moving_speed_mps)
    t_acc: int | None = None
    rl = loc.reloc
    assert rl is not None
    searches = 0
    wrong_margin = wrong_llr = -math.inf
    for step in replay_steps(sub, loc, feats, estimates):
        last = estimates[-1]
        if t_acc is None and rl.stats.searches != searches:
            searches = rl.stats.searches
            wrong_margin = max(wrong_margin, _wrong_margin(case, rl, step.stamp_ns, wrong_m))
        if t_acc is None and rl.bank is not None:
            wrong_llr = max(wrong_llr, _wrong_llr(case, rl, step.stamp_ns, wrong_m))
        if t_acc is None and last.status == "tracking":
            t_acc = last.stamp_ns
        k = int(np.searchsorted(sub.odom_stamp_ns, last.stamp_ns, side="right")) - 1
        if t_acc is None and drive[max(k, 0)] > max_drive_s:
            break
        if t_acc is not None and last.stamp_ns - t_acc > after_s * NS_PER_S:
            break
    t0_s = (t0_ns - int(case.inputs.scan_stamp_ns[0])) / NS_PER_S
    failed = loc.stats.verify_failed
    seen = landmarks_in_reach(case, sub, feats, drive)
    wm = wrong_margin if math.isfinite(wrong_margin) else math.nan
    wl = wrong_llr if math.isfinite(wrong_llr) else math.nan
    if t_acc is None:
        return StartResult(t0_s, math.nan, math.nan, math.nan, False, failed, seen, wm, wl)
    k = int(np.searchsorted(sub.odom_stamp_ns, t_acc, side="right")) - 1
    t_end = t_acc + int(after_s * NS_PER_S)
    rec = RunRecord(Track.from_estimates(estimates), case.truth)
    window = (case.truth.stamp_ns >= t_acc) & (case.truth.stamp_ns <= t_end)
    s = score(rec, mask=window, innovations_of=False)
    err = s.errors
    tracking = err.status == "tracking"
    in_window = (err.stamp_ns >= t_acc) & (err.stamp_ns <= t_end)
    sel = tracking & in_window
    worst = float(np.max(np.hypot(err.err[sel, 0], err.err[sel, 1]))) if sel.any() else math.nan
    return StartResult(t0_s, float(drive[max(k, 0)]), (t_acc - t0_ns) / NS_PER_S, worst,
                       bool(np.isfinite(worst) and worst > wrong_m), failed, seen, wm, wl)


def _truth_xy(case: Case, stamp_ns: int) -> np.ndarray:
    T = case.truth
    return np.array([np.interp(stamp_ns, T.stamp_ns, T.xy_m[:, 0]),
                     np.interp(stamp_ns, T.stamp_ns, T.xy_m[:, 1])])


def _wrong_margin(case: Case, rl: Relocalizer, stamp_ns: int, wrong_m: float) -> float:
    """The search's margin (best minus the best elsewhere, counted by fit) when its
    best is a wrong place with the support of an offer, else -inf: how close a wrong
    place came to the ``margin_inliers`` bound."""
    best, second = rl.best, rl.second
    p = rl.params
    if best is None or best.inliers < p.min_inliers or best.fraction < p.min_inlier_fraction:
        return -math.inf
    xy = best.apply(rl.current_pose())[:2]
    if float(np.hypot(*(xy - _truth_xy(case, stamp_ns)))) <= wrong_m:
        return -math.inf
    return best.fit_count - (second.fit_count if second is not None else 0.0)


def _wrong_llr(case: Case, rl: Relocalizer, stamp_ns: int, wrong_m: float) -> float:
    """The bank's likelihood ratio of a leader ready for an offer at a wrong place,
    else -inf: how close it came to ``bank_llr_bound``."""
    m = rl.bank_ready()
    if m is None or rl.bank is None:
        return -math.inf
    if float(np.hypot(*(m.pose[:2] - _truth_xy(case, stamp_ns)))) <= wrong_m:
        return -math.inf
    return rl.bank.llr(m)


@dataclass(frozen=True)
class CaseSummary:
    """Relocalization over a case's starts (the bench's row)."""

    name: str
    starts: int
    relocalized: int
    drive_s_p50: float
    drive_s_p90: float
    drive_s_max: float
    within_5s: int
    wrong: int
    worst_m: float
    verify_failed: int
    out_of_reach: int = 0
    within_5s_in_reach: int = 0
    closest_wrong_margin: float = math.nan
    closest_wrong_llr: float = math.nan

    def to_json(self) -> dict[str, object]:
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                for k, v in self.__dict__.items()}


def summarize(name: str, results: Sequence[StartResult]) -> CaseSummary:
    d = np.array([r.drive_s for r in results], dtype=float)
    ok = np.isfinite(d)
    w = np.array([r.worst_m for r in results], dtype=float)

    def pct(q: float) -> float:
        return float(np.percentile(d[ok], q)) if ok.any() else math.nan

    reach = np.array([not (0 <= r.landmarks_5s < REACH_LANDMARKS) for r in results], dtype=bool)
    fast = np.isfinite(d) & (np.nan_to_num(d, nan=math.inf) <= REACH_S)
    return CaseSummary(name, len(results), int(ok.sum()), pct(50), pct(90),
                       float(d[ok].max()) if ok.any() else math.nan,
                       int(np.sum(d[ok] <= 5.0)), int(sum(r.wrong for r in results)),
                       float(np.nanmax(w)) if np.isfinite(w).any() else math.nan,
                       int(sum(r.verify_failed for r in results)), int((~reach).sum()),
                       int((fast & reach).sum()), _nanmax([r.wrong_margin for r in results]),
                       _nanmax([r.wrong_llr for r in results]))


def _nanmax(v: Sequence[float]) -> float:
    a = np.asarray(v, dtype=float)
    return float(np.nanmax(a)) if np.isfinite(a).any() else math.nan


# ------------------------------------------------------------------------- cases
def acfr_case(data_dir: Path, map_run: int, run: int, *, extractor: ExtractorChoice | None = None,
              profile: VehicleProfile | None = None, progress: Progress | None = None) -> Case:
    """Map of ACFR run ``map_run`` (GPS-referenced), run ``run`` to relocalize in it, both
    read as the vehicle ``profile`` (default the shipped one) reads them: its geometry,
    laser layout and time offsets (:func:`navdata.acfr.load_profiled_run`, as eval)."""
    from navdata.acfr import load_profiled_run  # noqa: PLC0415 - reads files
    from services.evaluation.pipeline import for_mapping, gps_truth, run_features  # noqa: PLC0415
    from services.mapper.survey import map_from_runs  # noqa: PLC0415

    prof = profile or load_profile(DEFAULT_PROFILE)
    geom = prof.geometry
    ex = extractor or ExtractorChoice()
    mrun = load_profiled_run(data_dir, map_run, prof)
    lms = map_from_runs([(mrun, for_mapping(run_features(mrun, ex, progress)))], geom,
                        MAP_PARAMS)
    target = load_profiled_run(data_dir, run, prof)
    feats = run_features(target, ex, progress)
    return Case(f"acfr map {map_run} -> run {run}", lms.to_view(1), RunInputs.from_acfr(target),
                list(feats), gps_truth(target, geom), LocalizerConfig(geometry=geom))


def sim_case(scenario: str | Path, *, extractor: ExtractorChoice | None = None,
             progress: Progress | None = None) -> Case:
    """A hw_sim scenario: map of its mapping run (true poses), its localization run
    (another noise seed; the changed world where the scenario has one)."""
    from hw_sim.scenario import load_scenario  # noqa: PLC0415
    from hw_sim.sim import simulate  # noqa: PLC0415
    from services.mapper.build import PosedScan, build_map  # noqa: PLC0415

    ex = extractor or ExtractorChoice()
    base = load_scenario(scenario)
    kw: dict[str, object] = {}
    if "phase" in inspect.signature(load_scenario).parameters:
        kw["phase"] = "localization"
    mapping = simulate(base)
    # another sensor-noise seed on the same world (as natnav demo's localization run)
    loc_sc = replace(load_scenario(scenario, **kw), seed=base.seed + 1)  # type: ignore[arg-type]
    run = simulate(loc_sc)
    m_in = RunInputs.from_sim(mapping)
    m_feats = extract_features(m_in, ex.make(), progress, f"{base.name} mapping")
    scans = [PosedScan(int(m_in.scan_stamp_ns[k]), mapping.scan_pose[k], f.range_m,
                       f.bearing_rad, f.kind) for k, f in enumerate(m_feats) if f is not None]
    lms = build_map(scans, MAP_PARAMS)
    inputs = RunInputs.from_sim(run)
    feats = extract_features(inputs, ex.make(), progress, f"{base.name} localization")
    from protocol.vehicle import load_profile  # noqa: PLC0415

    geom = load_profile(loc_sc.profile).geometry
    return Case(f"sim {base.name}", lms.to_view(1), inputs, list(feats),
                Truth.from_poses(run.gps_t_ns, run.gps_true), LocalizerConfig(geometry=geom))
