"""``natnav map`` with the localizer at hand: ``merge --poses localized``, and the live
extractor's features.

The map tools live in :mod:`services.mapper.cli` (build, merge, info, query). Placing a
run's scans by the localizer's poses on the map (a run without GPS) needs the offline
replay loop, a layer above the mapper; this module gives it and runs the same command.
It also gives the features: the live extractor's (persistence included, as
``natnav eval acfr`` and the demo map), so that ``natnav map build --runs 1 2`` is the
map that ``natnav eval acfr --map-runs 1 2`` and ``--cv`` score.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from navdata.acfr import AcfrRun
from protocol.vehicle import VehicleGeometry
from services.evaluation.pipeline import for_mapping, localize_run, run_features
from services.extractor.features import ScanFeatures, feature_fn
from services.localizer.core import LocalizerConfig
from services.mapper import cli as map_cli
from services.mapper.store import Landmarks
from services.runtime.command import entry_point
from services.scoring.replay import DEFAULT_PERSISTENCE, ExtractorChoice


def localized_poses(run: AcfrRun, feats: list[ScanFeatures], base: Landmarks,
                    geom: VehicleGeometry) -> np.ndarray:
    """(S, 3) laser poses at the run's scan stamps from the localizer on ``base`` (the
    deployed filter and extractor, as ``natnav eval acfr``; started at the run's first
    reference pose); NaN rows where it was not tracking. ``feats`` (the map builder's)
    are not what the localizer sees: it gets the live extractor's landmarks."""
    del feats  # the localizer runs the live extractor (persistence), as on the vehicle
    live = run_features(run, ExtractorChoice("css", persistence=DEFAULT_PERSISTENCE))
    cfg = replace(LocalizerConfig(), geometry=geom)
    track = localize_run(run, base.to_view(), live, cfg).record.track
    t = track.stamp_ns.astype(np.float64)
    q = run.laser.stamp_ns.astype(np.float64)
    phi = np.unwrap(track.pose[:, 2])
    out = np.column_stack([np.interp(q, t, track.pose[:, 0]), np.interp(q, t, track.pose[:, 1]),
                           np.interp(q, t, phi)])
    # scans while the localizer was not tracking are not placed (NaN: dropped)
    j = np.clip(np.searchsorted(t, q), 0, len(t) - 1)
    out[track.status[j] != "tracking"] = np.nan
    return out


def live_features(run: AcfrRun, choice: str, progress: map_cli.Progress) -> list[ScanFeatures]:
    """Every scan's features from the live extractor (``--features`` choice; the
    persistence default for css, as ``natnav eval acfr``), none for a dropped scan."""
    _, name = feature_fn(choice)
    ext = ExtractorChoice(name, persistence=DEFAULT_PERSISTENCE and name == "css")
    return for_mapping(run_features(run, ext, progress))


@entry_point("map")
def cli(argv: list[str]) -> int:
    """Entry point of ``natnav map`` (the mapper's command, with ``--poses localized``
    and the live extractor's features)."""
    return map_cli.run(argv, localize=localized_poses, extract=live_features)
