"""The live path and the offline path on real data, side by side (tests only).

The **live path** is what ``natnav demo --dataset`` runs, stage by stage, in-process:
hw_sim's dataset source packs the logged raw values into CAN frames and LMS telegrams,
the gateway's ingest cores decode them (:func:`tests.hil.trial.decode_offline`), the
extractor service (node defaults) turns scans into landmark messages, the demo's
mapping code poses them and builds the map, and a localizer with the node's config
(and the demo's reorder window) tracks the other run. The **offline path** is
``natnav eval acfr``: the logged engineering values, CSS points per scan, its own
localizer config (:func:`services.evaluation.cli.localizer_config`).

Both are scored by one scorer (:func:`services.demo.metrics.score`, the demo's)
against the same truth: the RTK fixes with the slip-corrected track heading.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from datasets.acfr import AcfrRun, load_run
from datasets.groundtruth import track_heading
from hw_sim.dataset import load_dataset
from protocol.messages import Landmarks, LaserScan, Odometry
from protocol.vehicle import default_geometry
from services.demo import stack
from services.demo.collect import RunData
from services.demo.mapping import posed_scans
from services.demo.metrics import Score, score
from services.demo.run import _dataset_reference, _dataset_start_pose, map_build_params
from services.evaluation.cli import localizer_config as eval_localizer_config
from services.evaluation.cli import parse_args as eval_args
from services.evaluation.pipeline import localize_run
from services.extractor.features import css_feature_fn, extract_run
from services.extractor.node import defaults as extractor_defaults
from services.extractor.node import params_from_config
from services.extractor.service import ExtractorService
from services.localizer.core import LandmarksInput, Localizer, OdometryInput, PoseEstimate
from services.localizer.mapview import MapView
from services.localizer.node import defaults as localizer_defaults
from services.localizer.node import localizer_config
from services.mapper.build import build_map
from services.mapper.store import Landmarks as MapLandmarks
from services.recorder.metrics import Track, Truth
from services.runtime.config import Config
from tests.hil.trial import decode_offline

#: Origin of the in-process live path's clock, ns (any value: stamps are relative).
BASE_NS = 0


def gateway_messages(data: Path, run: int) -> tuple[list[Odometry], list[LaserScan]]:
    """The gateway's odometry and scans of a logged run (hw_sim's packing, the gateway's
    decoding), stamped at the logged times."""
    odometry, scans = decode_offline(load_dataset(data, run), base_ns=BASE_NS)
    return odometry, [s for _, s in scans]


def extractor_landmarks(odometry: list[Odometry], scans: list[LaserScan]) -> list[Landmarks]:
    """The extractor service's landmark message of every scan (node defaults), inputs
    merged by stamp as the service receives them."""
    svc = ExtractorService(params_from_config(extractor_defaults()))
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


def gps_truth(run: AcfrRun, stamp_offset_ns: int = 0) -> Truth:
    """The RTK fixes with the slip-corrected GPS track heading (NaN where too slow), as
    the demo scores real data; stamps on the log clock plus ``stamp_offset_ns``."""
    _, hdg, valid = track_heading(run, default_geometry())
    return Truth(run.gps.stamp_ns + stamp_offset_ns, run.gps.xy_m.copy(),
                 np.where(valid, hdg, np.nan), run.gps.sigma_m.copy())


def demo_map(data: Path, run: int, landmarks: list[Landmarks]) -> MapLandmarks:
    """The map the demo's mapping run builds from these landmark messages (its posing
    with GPS + odometry reference poses, its build parameters)."""
    r = load_run(data, run)
    truth = gps_truth(r, BASE_NS)
    rd = RunData(track=_empty_track(), truth=truth, latency_ns=np.zeros(0, np.int64),
                 landmarks=landmarks, scans=[], truth_seq=np.arange(len(truth), dtype=np.int64))
    posed = posed_scans(landmarks, _dataset_reference(data, run, rd))
    return build_map(posed, map_build_params())


def localize_live(data: Path, run: int, odometry: list[Odometry], landmarks: list[Landmarks],
                  view: MapView, until_ns: int | None = None) -> Track:
    """The localizer service's core (node defaults, the demo's reorder window and start
    pose) over the gateway's odometry and the extractor's landmarks, by stamp."""
    cfg = replace(localizer_config(Config("localizer", localizer_defaults(), {})),
                  initial_pose=_dataset_start_pose(data, run),
                  reorder_window_s=stack.LOCALIZER_REORDER_WINDOW_S)
    loc = Localizer(cfg, map_view=view)
    events: list[tuple[int, int, Odometry | Landmarks]] = (
        [(m.header.stamp_ns, 0, m) for m in odometry] + [(m.header.stamp_ns, 1, m) for m in landmarks])
    events.sort(key=lambda e: (e[0], e[1]))
    out: list[PoseEstimate] = []
    for stamp, _, msg in events:
        if until_ns is not None and stamp > until_ns:
            break
        if isinstance(msg, Odometry):
            out += loc.handle(stamp, "odometry", OdometryInput(
                stamp, float(msg.wheel_speed_mps), float(msg.steer_rad)))
        else:
            out += loc.handle(stamp, "landmarks", LandmarksInput(
                stamp, msg.range_m.astype(float), msg.bearing_rad.astype(float)))
    return track_of(out + loc.flush())


def localize_offline(run: AcfrRun, view: MapView, until_ns: int | None = None) -> Track:
    """``natnav eval acfr``'s localization of ``run`` in ``view`` (its defaults), cut at
    ``until_ns`` on the log clock when given."""
    if until_ns is not None:
        run = truncate(run, until_ns)
    feats = extract_run(run, css_feature_fn())
    traj = localize_run(run, view, feats, eval_localizer_config(eval_args(["acfr"]), "css"))
    return track_of(traj.estimates)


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


def track_of(estimates: list[PoseEstimate]) -> Track:
    """The scorer's track of a localizer's outputs (odometry and update poses)."""
    est = [e for e in estimates if e.source in ("odometry", "update")]
    return Track(
        np.array([e.stamp_ns for e in est], dtype=np.int64),
        np.array([e.pose for e in est], dtype=float).reshape(-1, 3),
        np.array([e.cov for e in est], dtype=float).reshape(-1, 3, 3),
        np.array([e.status for e in est]),
        np.array([e.source == "update" for e in est], dtype=bool),
        np.array([float(np.mean(e.nis)) if e.nis else np.nan for e in est]),
        np.array([e.matched for e in est], dtype=np.int64),
    )


def score_track(track: Track, truth: Truth) -> Score:
    """The demo's score of a track (latency not scored)."""
    scans = int(track.updated.sum())
    s, _ = score(track, truth, latency_ns=np.zeros(0, np.int64), scans=scans)
    return s


def _empty_track() -> Track:
    z = np.zeros(0)
    return Track(z.astype(np.int64), np.zeros((0, 3)), np.zeros((0, 3, 3)), z.astype(str),
                 z.astype(bool), z, z.astype(np.int64))
