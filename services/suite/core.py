"""One scenario of the suite, offline and pure (no I/O, no clock): a mapping run with
ground truth makes the map, a localization run in the changed world is localised in
it, and the run is scored with the one scorer.

    scenario --simulate(mapping)--> extractor --truth poses--> map (services.mapper.build)
    scenario --simulate(localization, seed + 1)--> replay: extractor -> localizer -> record
    record --score (whole run, and while landmarks are in view)--> SuiteRow

The extractor is the live node's (CSS with k-of-n persistence over consecutive scans);
the localizer is the deployed one (``LocalizerConfig()``) with the scenario's vehicle
and start estimate.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from hw_sim.checks import visible_landmarks
from hw_sim.scenario import Scenario, load_scenario
from hw_sim.sim import Run, simulate, vehicle_geometry
from protocol.vehicle import load_profile
from services.localizer.core import Localizer, LocalizerConfig
from services.localizer.mapview import MapView
from services.mapper.build import BuildParams, PosedScan, build_map
from services.scoring.metrics import Truth, score
from services.scoring.replay import ExtractorChoice, RunInputs, extract_features, replay

Progress = Callable[[str], None]

#: The shipped scenarios of the suite, in table order.
SUITE: tuple[str, ...] = (
    "paper_trial", "figure_eight", "dense_lot", "sparse_lot", "landmark_gap", "loop_500m",
    "parallel_angled", "lms_180_1deg_75hz", "lms_180_05deg_37hz", "lms_100_025deg_19hz",
    "lms_100_05deg_37hz", "lms_100_1deg_75hz", "second_vehicle", "start_offset",
)
#: Added to the scenario seed for the localization run (the demo's offset).
LOCALIZATION_SEED_OFFSET = 1
#: Landmarks (car corners, poles, trees) within this range and the laser's field of view,
#: in line of sight, count as in view, m (the paper's 30 m).
IN_VIEW_RANGE_M = 30.0
#: "Landmarks in view": at least this many in view ...
IN_VIEW_MIN = 3
#: ... at every truth sample of the last SETTLE_S seconds (time to re-converge after a
#: stretch without any).
SETTLE_S = 2.0

#: The thresholds of issue [2/8] (and [4/8]): name -> (metric, comparison, bound).
THRESHOLDS: dict[str, tuple[str, str, float]] = {
    "within_2sigma": ("within_2sigma_worst", ">=", 0.90),
    "nees": ("nees_per_dof", "<=", 2.0),
    "peak_in_view": ("max_pos_in_view_m", "<=", 0.25),
}


@dataclass(frozen=True)
class SuiteRow:
    """The result of one scenario.

    Attributes:
        name: scenario name. duration_s: simulated seconds of each run.
        values: metric -> value: the scorer's metrics of the whole localization run
            (:data:`services.evaluation.scoring.METRICS`) plus ``max_pos_in_view_m``,
            ``rms_pos_in_view_m`` (truth samples with landmarks in view),
            ``in_view_share``, ``nees_per_dof`` (``nees_mean / nees_dof``),
            ``map_landmarks``, ``map_stale_share`` (map landmarks within 0.3 m of a
            mapped corner that the localization run no longer has).
        misses: the :data:`THRESHOLDS` this scenario does not meet.
    """

    name: str
    duration_s: float
    values: dict[str, float]
    misses: tuple[str, ...]


def meets(values: dict[str, float], threshold: str) -> bool:
    """Whether ``values`` meet one of :data:`THRESHOLDS` (NaN never does)."""
    metric, op, bound = THRESHOLDS[threshold]
    v = values.get(metric, math.nan)
    if not math.isfinite(v):
        return False
    return v >= bound if op == ">=" else v <= bound


def _map(run: Run, extractor: ExtractorChoice) -> tuple[MapView, np.ndarray]:
    feats = extract_features(RunInputs.from_sim(run), extractor.make())
    posed = [PosedScan(int(run.scan_t_ns[k]), run.scan_pose[k], f.range_m, f.bearing_rad, f.kind)
             for k, f in enumerate(feats) if f is not None]
    built = build_map(posed, BuildParams())
    return MapView.from_arrays(built.xy_m, built.cov_m2, built.ids), built.xy_m


def in_view_mask(scenario: Scenario, truth: Truth) -> tuple[np.ndarray, np.ndarray]:
    """``(mask (N,), count (N,))`` over the truth samples: landmarks in view for the whole
    last :data:`SETTLE_S` (:data:`IN_VIEW_MIN` of them within :data:`IN_VIEW_RANGE_M`),
    and not within :data:`SETTLE_S` of the start (the filter converges from its start
    estimate as after a stretch without landmarks)."""
    pose = np.column_stack([truth.xy_m, truth.phi_rad])
    count = visible_landmarks(scenario, pose, IN_VIEW_RANGE_M)
    ok = count >= IN_VIEW_MIN
    t = truth.stamp_ns / 1e9
    mask = np.zeros(len(t), dtype=bool)
    last_bad = float(t[0]) if len(t) else 0.0  # the start counts as coming from nowhere
    for i in range(len(t)):
        if not ok[i]:
            last_bad = t[i]
        mask[i] = ok[i] and t[i] - last_bad >= SETTLE_S
    return mask, count


def run_scenario(
    name: str, duration_s: float | None = None, config: LocalizerConfig | None = None,
    extractor: ExtractorChoice | None = None, progress: Progress | None = None,
) -> SuiteRow:
    """Map, localise and score one scenario (a shipped name or a file).

    Args:
        duration_s: cut both runs to their first seconds (None: the whole scenario).
        config: the localizer config (default: the deployed ``LocalizerConfig()``); its
            geometry, start pose and (when the scenario says) start covariance are the
            scenario's.
        extractor: default: CSS with the live node's persistence.
    """
    say = progress or (lambda _m: None)
    sc = load_scenario(name)
    if duration_s is not None:
        sc = dataclasses.replace(sc, duration_s=min(duration_s, sc.duration_s))
    geom = vehicle_geometry(load_profile(sc.profile), sc.encoder_wheel)
    ex = extractor or ExtractorChoice(features="css", persistence=True, geometry=geom)
    say(f"{sc.name}: mapping run ({sc.duration_s:g} s)")
    mapping = simulate(sc.for_phase("mapping"))
    view, map_xy = _map(mapping, ex)
    say(f"{sc.name}: localization run in a map of {len(map_xy)} landmarks")
    run = simulate(sc.for_phase("localization", seed=sc.seed + LOCALIZATION_SEED_OFFSET))
    pose0, var0 = sc.initial_estimate()
    base = config or LocalizerConfig()
    cfg = dataclasses.replace(base, geometry=geom, initial_pose=pose0, reorder_window_s=0.0,
                              initial_cov=base.initial_cov if var0 is None else var0)
    truth = Truth.from_poses(run.gps_t_ns, run.gps_true)
    record = replay(RunInputs.from_sim(run), Localizer(cfg, map_view=view), extractor=ex,
                    truth=truth)
    whole = score(record)
    mask, _ = in_view_mask(sc.for_phase("localization"), truth)
    seen = score(record, mask=mask) if mask.any() else None
    values = dict(whole.values)
    values["max_pos_in_view_m"] = seen.values["max_pos_m"] if seen else math.nan
    values["rms_pos_in_view_m"] = seen.values["rms_pos_m"] if seen else math.nan
    values["in_view_share"] = float(mask.mean()) if len(mask) else math.nan
    dof = values.get("nees_dof", math.nan)
    values["nees_per_dof"] = values["nees_mean"] / dof if dof and math.isfinite(dof) else math.nan
    values["map_landmarks"] = float(len(map_xy))
    values["map_stale_share"] = _stale_share(map_xy, run)
    misses = tuple(t for t in THRESHOLDS if not meets(values, t))
    say(f"{sc.name}: peak {values['max_pos_m'] * 100:.1f} cm, "
        f"within 2 sigma {values['within_2sigma_worst'] * 100:.0f} %, NEES/dof "
        f"{values['nees_per_dof']:.2f}" + (f"; misses {', '.join(misses)}" if misses else ""))
    return SuiteRow(sc.name, sc.duration_s, values, misses)


def _stale_share(map_xy: np.ndarray, run: Run, radius_m: float = 0.3) -> float:
    """Share of map landmarks near a mapped corner that no longer exists."""
    if not len(map_xy) or not len(run.map_corners_xy):
        return math.nan
    gone = run.map_corners_xy[~run.map_corners_exist]
    if not len(gone):
        return 0.0
    d = np.min(np.hypot(map_xy[:, None, 0] - gone[None, :, 0], map_xy[:, None, 1] - gone[None, :, 1]),
               axis=1)
    return float(np.mean(d < radius_m))


def run_suite(names: Sequence[str] = SUITE, duration_s: float | None = None,
              config: LocalizerConfig | None = None, progress: Progress | None = None
              ) -> list[SuiteRow]:
    """:func:`run_scenario` for each name, in order."""
    return [run_scenario(n, duration_s, config, progress=progress) for n in names]
