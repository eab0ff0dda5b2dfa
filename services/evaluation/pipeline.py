"""In-process evaluation: build a map from GPS runs, localise another run, score it.

The same cores as the services: :mod:`services.mapper.build` and
:class:`services.localizer.core.Localizer` (with the SLAM backend for ``slam=True``),
fed by the one offline replay loop (:mod:`services.evaluation.replay`) and scored by
the one scorer (:mod:`services.evaluation.scoring`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from services.evaluation.acfr import AcfrRun
from services.evaluation.features import FeatureFn, ScanFeatures
from services.evaluation.groundtruth import reference_poses, track_heading
from services.evaluation.replay import (
    ExtractorChoice,
    PerScanExtractor,
    RunInputs,
    extract_features,
    replay,
)
from services.evaluation.scoring import RunRecord, Score, Truth, score
from services.localizer.core import Localizer, LocalizerConfig
from services.localizer.filters import FilterBackend
from services.localizer.mapview import MapView
from services.localizer.model import VehicleGeometry
from services.mapper.build import BuildParams, PosedScan, build_map
from services.mapper.store import Landmarks

Progress = Callable[[str], None]
#: Minimum GPS speed for the track heading to be a heading reference (m/s).
HEADING_MIN_SPEED_MPS = 1.0


def extract_run(run: AcfrRun, extractor: FeatureFn | ExtractorChoice,
                progress: Progress | None = None) -> list[ScanFeatures | None]:
    """Landmarks of every scan of a run: per-scan features of a feature function, or
    an :class:`ExtractorChoice` (which may run the extractor service's persistence)."""
    ex = extractor.make() if isinstance(extractor, ExtractorChoice) else PerScanExtractor(extractor)
    return extract_features(RunInputs.from_acfr(run), ex, progress, f"run {run.number}")


def map_from_runs(
    runs: Sequence[tuple[AcfrRun, Sequence[ScanFeatures | None]]], geom: VehicleGeometry,
    params: BuildParams | None = None,
) -> Landmarks:
    """Map from the features of runs located by their GPS (reference poses)."""
    scans: list[PosedScan] = []
    for run, feats in runs:
        poses = reference_poses(run, geom, run.laser.stamp_ns)
        for k, f in enumerate(feats):
            if f is not None:
                scans.append(PosedScan(int(run.laser.stamp_ns[k]), poses[k], f.range_m,
                                       f.bearing_rad, f.kind))
    return build_map(scans, params)


def gps_truth(run: AcfrRun, geom: VehicleGeometry,
              heading_min_speed_mps: float = HEADING_MIN_SPEED_MPS) -> Truth:
    """The RTK GPS fixes of a run, with the slip-corrected GPS track heading where the
    vehicle moves at ``heading_min_speed_mps`` or faster (NaN elsewhere)."""
    _, hdg, valid = track_heading(run, geom, heading_min_speed_mps)
    return Truth(np.asarray(run.gps.stamp_ns, np.int64), np.asarray(run.gps.xy_m, float),
                 np.where(valid, hdg, np.nan), np.asarray(run.gps.sigma_m, float))


@dataclass
class Localized:
    """A localised run: its record (truth = :func:`gps_truth`) and the localizer."""

    record: RunRecord
    localizer: Localizer


def localize_run(
    run: AcfrRun, view: MapView, feats: Sequence[ScanFeatures | None], config: LocalizerConfig,
    backend_factory: Callable[[np.ndarray, np.ndarray], FilterBackend] | None = None,
    progress: Progress | None = None,
) -> Localized:
    """Run the localizer over a run's odometry and scan features (no GPS).

    The initial pose is the reference pose at the first odometry stamp (as the paper).
    """
    geom = config.geometry
    x0 = reference_poses(run, geom, run.ute.stamp_ns[:1])[0]
    cfg = replace(config, initial_pose=(float(x0[0]), float(x0[1]), float(x0[2])),
                  reorder_window_s=0.0)
    backend = None
    if backend_factory is not None:
        backend = backend_factory(np.array(cfg.initial_pose), np.diag(cfg.initial_cov))
    loc = Localizer(cfg, map_view=view, backend=backend)
    record = replay(RunInputs.from_acfr(run), loc, feats, truth=gps_truth(run, geom),
                    progress=progress, label=f"run {run.number}")
    return Localized(record, loc)


def score_run(loc: Localized, scored: Score | None = None) -> dict[str, Any]:
    """The eval's figures: every metric (docs/scoring.md) with the eval's legacy keys,
    and the localizer's counters (rejected, ambiguous, resets). ``scored``: the score
    of ``loc.record`` when already computed."""
    out = (scored if scored is not None else score(loc.record)).to_json("eval")
    st = loc.localizer.stats
    out.update({"rejected": int(st.rejected), "ambiguous": int(st.ambiguous),
                "resets": int(st.resets)})
    return out
