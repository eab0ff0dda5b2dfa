"""In-process evaluation: localise a run on a map, score it.

The same cores as the services: :class:`services.localizer.core.Localizer` (with the
SLAM backend for ``slam=True``), fed by the one offline replay loop
(:mod:`services.scoring.replay`) and scored by the one scorer
(:mod:`services.scoring.metrics`); the map and the initial pose come from
:mod:`services.mapper.survey`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from navdata.acfr import AcfrRun
from navdata.groundtruth import track_heading
from protocol.vehicle import VehicleGeometry
from services.extractor.features import ScanFeatures
from services.localizer.core import Localizer, LocalizerConfig
from services.localizer.filters import FilterBackend
from services.localizer.mapview import MapView
from services.mapper.survey import reference_poses
from services.scoring.metrics import RunRecord, Score, Truth, score
from services.scoring.replay import ExtractorChoice, RunInputs, extract_features, replay

Progress = Callable[[str], None]
#: Minimum GPS speed for the track heading to be a heading reference (m/s).
HEADING_MIN_SPEED_MPS = 1.0


def run_features(run: AcfrRun, extractor: ExtractorChoice,
                 progress: Progress | None = None) -> list[ScanFeatures | None]:
    """Landmarks of every scan of a logged run by the replay's extractor (which may run
    the extractor service's persistence); None for a scan the extractor dropped."""
    return extract_features(RunInputs.from_acfr(run), extractor.make(), progress,
                            f"run {run.number}")


def for_mapping(feats: Sequence[ScanFeatures | None]) -> list[ScanFeatures]:
    """The features of every scan for the map builder (none for a dropped scan)."""
    return [f if f is not None else EMPTY_FEATURES for f in feats]


#: The features of a dropped scan.
EMPTY_FEATURES = ScanFeatures(np.zeros(0), np.zeros(0), np.zeros(0, np.int64))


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
