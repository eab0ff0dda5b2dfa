"""The live path and the offline path on real data, side by side (tests only).

The **live path** is what ``natnav demo --dataset`` runs, stage by stage, in-process:
hw_sim's dataset source packs the logged raw values into CAN frames and LMS telegrams,
the gateway's ingest cores decode them (:func:`tests.hil.trial.decode_offline`), the
extractor service (node defaults: CSS and k-of-n persistence) turns scans into landmark
messages, the demo's mapping code poses them and builds the map, and a localizer with the
service's config (and the demo's reorder window) tracks the other run. The **offline
path** is ``natnav eval acfr --persistence``: the logged engineering values, the same
extractor service, its own localizer config.

Both are scored by one scorer (:func:`services.scoring.metrics.score`) against the same
truth (:func:`services.evaluation.pipeline.gps_truth`).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from hw_sim.dataset import load_dataset
from navdata.acfr import AcfrRun, load_run
from protocol.messages import Landmarks, LaserScan, Odometry
from protocol.vehicle import default_geometry
from services.demo.mapping import posed_scans
from services.demo.run import _dataset_reference, _dataset_start_pose, map_build_params
from services.evaluation import cli as ev
from services.evaluation.pipeline import gps_truth, localize_run, run_features
from services.extractor.params import CssParams
from services.extractor.service import ExtractorService
from services.localizer.core import (
    LandmarksInput,
    Localizer,
    LocalizerConfig,
    OdometryInput,
    PoseEstimate,
)
from services.localizer.mapview import MapView
from services.localizer.params import LocalizerParams
from services.mapper.build import build_map
from services.mapper.store import Landmarks as MapLandmarks
from services.scoring.metrics import RunRecord, Score, Track, Truth, score
from services.scoring.replay import ExtractorChoice
from tests.hil.trial import decode_offline

#: Origin of the in-process live path's clock, ns (any value: stamps are relative).
BASE_NS = 0


def gateway_messages(data: Path, run: int) -> tuple[list[Odometry], list[LaserScan]]:
    """The gateway's odometry and scans of a logged run (hw_sim's packing, the gateway's
    decoding), stamped at the logged times."""
    odometry, scans = decode_offline(load_dataset(data, run), base_ns=BASE_NS)
    return odometry, [s for _, s in scans]


def extractor_landmarks(odometry: list[Odometry], scans: list[LaserScan]) -> list[Landmarks]:
    """The extractor service's landmark message of every scan (its defaults, as the node),
    inputs merged by stamp as the service receives them."""
    svc = ExtractorService(CssParams())
    events: list[tuple[int, int, Odometry | LaserScan]] = (
        [(m.header.stamp_ns, 0, m) for m in odometry] + [(s.header.stamp_ns, 1, s) for s in scans])
    events.sort(key=lambda e: (e[0], e[1]))
    out: list[Landmarks] = []
    for _, _, msg in events:
        if isinstance(msg, Odometry):
            svc.on_odometry(msg)
            continue
        lms, _ = svc.on_scan(msg)
        if lms is not None:
            out.append(lms)
    return out


@dataclass
class _Mapped:
    """What the demo's mapping code reads of a run (the shape of ``LiveRun``)."""

    truth: Truth
    landmarks: list[Landmarks]
    truth_seq: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))


def demo_map(data: Path, run: int, landmarks: list[Landmarks]) -> MapLandmarks:
    """The map the demo's mapping run builds from these landmark messages (its posing
    with GPS + odometry reference poses, its build parameters)."""
    truth = gps_truth(load_run(data, run), default_geometry())
    mapped = _Mapped(truth, landmarks, np.arange(len(truth), dtype=np.int64))
    posed = posed_scans(landmarks, _dataset_reference(data, run, mapped))  # type: ignore[arg-type]
    return build_map(posed, map_build_params())


def localize_live(data: Path, run: int, odometry: list[Odometry], landmarks: list[Landmarks],
                  view: MapView) -> RunRecord:
    """The localizer service's core (its defaults, as the demo runs it, and the demo's start
    pose) over the gateway's odometry and the extractor's landmarks, by stamp."""
    cfg = replace(LocalizerParams().filter, geometry=default_geometry(),
                  initial_pose=_dataset_start_pose(data, run))
    loc = Localizer(cfg, map_view=view)
    events: list[tuple[int, int, Odometry | Landmarks]] = (
        [(m.header.stamp_ns, 0, m) for m in odometry] + [(m.header.stamp_ns, 1, m) for m in landmarks])
    events.sort(key=lambda e: (e[0], e[1]))
    out: list[PoseEstimate] = []
    for stamp, _, msg in events:
        if isinstance(msg, Odometry):
            out += loc.handle(stamp, "odometry", OdometryInput(
                stamp, float(msg.wheel_speed_mps), float(msg.steer_rad)))
        else:
            out += loc.handle(stamp, "landmarks", LandmarksInput(
                stamp, msg.range_m.astype(float), msg.bearing_rad.astype(float)))
    out += loc.flush()
    return RunRecord(Track.from_estimates(out), gps_truth(load_run(data, run), default_geometry()),
                     scans=len(landmarks))


def eval_config() -> LocalizerConfig:
    """``natnav eval acfr``'s localizer config (its defaults: css features)."""
    args = ev._parser().parse_args(["acfr"])
    return ev.localizer_config(args, "css", default_geometry())


def localize_offline(run: AcfrRun, view: MapView, until_ns: int | None = None) -> RunRecord:
    """``natnav eval acfr --persistence``'s localization of ``run`` in ``view``, cut at
    ``until_ns`` on the log clock when given."""
    if until_ns is not None:
        run = truncate(run, until_ns)
    feats = run_features(run, ExtractorChoice("css", persistence=True))
    return localize_run(run, view, feats, eval_config()).record


def truncate(run: AcfrRun, until_ns: int) -> AcfrRun:
    """``run`` without the samples stamped after ``until_ns``."""
    u, la, g = run.ute, run.laser, run.gps
    ku = u.stamp_ns <= until_ns
    kl = la.stamp_ns <= until_ns
    kg = g.stamp_ns <= until_ns
    return replace(run,
                   ute=replace(u, stamp_ns=u.stamp_ns[ku], speed_mps=u.speed_mps[ku],
                               steer_rad=u.steer_rad[ku]),
                   laser=replace(la, stamp_ns=la.stamp_ns[kl], range_m=la.range_m[kl],
                                 intensity=la.intensity[kl]),
                   gps=replace(g, stamp_ns=g.stamp_ns[kg], xy_m=g.xy_m[kg], sigma_m=g.sigma_m[kg]))


def scored(record: RunRecord) -> Score:
    """The one scorer's score of a record."""
    return score(record, innovations_of=False)
