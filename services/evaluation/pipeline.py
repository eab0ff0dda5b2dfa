"""In-process evaluation: localise a run on a map, score it.

The same cores as the services: :class:`services.localizer.core.Localizer` (with the
SLAM backend for ``slam=True``); the map and the initial pose come from
:mod:`services.mapper.survey`, the features from :mod:`services.extractor.features`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from datasets.acfr import AcfrRun
from datasets.groundtruth import track_heading
from protocol.pose2d import wrap_angles
from protocol.vehicle import VehicleGeometry
from services.extractor.features import ScanFeatures
from services.localizer.core import (
    LandmarksInput,
    Localizer,
    LocalizerConfig,
    OdometryInput,
    PoseEstimate,
)
from services.localizer.filters import FilterBackend
from services.localizer.mapview import MapView
from services.mapper.survey import reference_poses

Progress = Callable[[str], None]
NS_PER_S = 1e9
#: Minimum GPS speed for the track heading to be a heading reference (m/s).
HEADING_MIN_SPEED_MPS = 1.0


@dataclass
class Trajectory:
    """Localizer outputs of a run: stamp_ns (K,), pose (K, 3), status (K,) str, reason (K,),
    matched per scan (S,), nis (U,) of every update, and the localizer itself."""

    stamp_ns: np.ndarray
    pose: np.ndarray
    std_xy_m: np.ndarray
    status: np.ndarray
    reason: np.ndarray
    matched_per_scan: np.ndarray
    nis: np.ndarray
    localizer: Localizer


def localize_run(
    run: AcfrRun, view: MapView, feats: list[ScanFeatures], config: LocalizerConfig,
    backend_factory: Callable[[np.ndarray, np.ndarray], FilterBackend] | None = None,
    progress: Progress | None = None,
) -> Trajectory:
    """Run the localizer over a run's odometry and scan features (no GPS).

    The initial pose is the reference pose at the first odometry stamp (as the paper).
    """
    geom = config.geometry
    t_ute = run.ute.stamp_ns
    x0 = reference_poses(run, geom, t_ute[:1])[0]
    cfg = replace(config, initial_pose=(float(x0[0]), float(x0[1]), float(x0[2])),
                  reorder_window_s=0.0)
    backend = None
    if backend_factory is not None:
        backend = backend_factory(np.array(cfg.initial_pose), np.diag(cfg.initial_cov))
    loc = Localizer(cfg, map_view=view, backend=backend)
    ev_t = np.concatenate([t_ute, run.laser.stamp_ns])
    ev_k = np.concatenate([np.zeros(len(t_ute), int), np.ones(len(run.laser.stamp_ns), int)])
    ev_i = np.concatenate([np.arange(len(t_ute)), np.arange(len(run.laser.stamp_ns))])
    order = np.lexsort((ev_k, ev_t))
    outs: list[PoseEstimate] = []
    matched: list[int] = []
    nis: list[float] = []
    n_scans = len(run.laser.stamp_ns)
    for j in order:
        t = int(ev_t[j])
        i = int(ev_i[j])
        if ev_k[j] == 0:
            res = loc.handle(t, "odometry", OdometryInput(t, float(run.ute.speed_mps[i]),
                                                          float(run.ute.steer_rad[i])))
        else:
            f = feats[i]
            res = loc.handle(t, "landmarks", LandmarksInput(t, f.range_m, f.bearing_rad))
            for e in res:
                matched.append(e.matched)
                nis.extend(e.nis)
            if progress and (i % 200 == 0 or i == n_scans - 1):
                last = res[-1] if res else None
                progress(f"run {run.number}: localised {i + 1}/{n_scans} scans"
                         + (f" status={last.status}" if last else ""))
        outs.extend(res)
    outs.extend(loc.flush())
    odo = [e for e in outs if e.source in ("odometry", "update")]
    return Trajectory(
        np.array([e.stamp_ns for e in odo], dtype=np.int64),
        np.array([e.pose for e in odo]),
        np.array([math.sqrt(max(np.linalg.eigvalsh(e.cov[:2, :2]))) for e in odo]),
        np.array([e.status for e in odo]),
        np.array([f"{e.status}:{e.status_reason}" for e in odo]),
        np.array(matched, dtype=float),
        np.array(nis, dtype=float),
        loc,
    )


def score(run: AcfrRun, traj: Trajectory, geom: VehicleGeometry) -> dict[str, object]:
    """Errors of a trajectory against RTK GPS (position) and the slip-corrected track
    heading; seconds lost; landmarks matched per scan."""
    tg = run.gps.stamp_ns.astype(float)
    te = traj.stamp_ns.astype(float)
    inside = (tg >= te[0]) & (tg <= te[-1])
    ex = np.interp(tg[inside], te, traj.pose[:, 0]) - run.gps.xy_m[inside, 0]
    ey = np.interp(tg[inside], te, traj.pose[:, 1]) - run.gps.xy_m[inside, 1]
    pos = np.hypot(ex, ey)
    t_h, hdg, valid = track_heading(run, geom, HEADING_MIN_SPEED_MPS)
    valid &= (t_h >= te[0]) & (t_h <= te[-1])
    # heading of the estimate at the fix times (unwrap before interpolating)
    phi_u = np.unwrap(traj.pose[:, 2])
    eh = np.degrees(np.abs(wrap_angles(np.interp(t_h[valid].astype(float), te, phi_u)
                                       - hdg[valid])))
    dt = np.diff(te, append=te[-1]) / NS_PER_S
    lost_s = float(np.sum(dt[traj.status == "lost"]))
    dr_s = float(np.sum(dt[traj.status == "dead_reckoning"]))
    reasons: dict[str, float] = {}
    for r, d in zip(traj.reason, dt, strict=True):
        reasons[str(r)] = reasons.get(str(r), 0.0) + float(d)
    nis_mean = float(traj.nis.mean()) if len(traj.nis) else float("nan")
    st = traj.localizer.stats
    return {
        "rms_pos_m": float(np.sqrt(np.mean(pos**2))),
        "p95_pos_m": float(np.percentile(pos, 95)),
        "max_pos_m": float(pos.max()),
        "rms_heading_deg": float(np.sqrt(np.mean(eh**2))) if len(eh) else float("nan"),
        "max_heading_deg": float(eh.max()) if len(eh) else float("nan"),
        "lost_s": lost_s,
        "dead_reckoning_s": dr_s,
        "matched_per_scan": float(traj.matched_per_scan.mean()) if len(traj.matched_per_scan)
        else 0.0,
        "mean_nis": nis_mean,
        "updates": int(len(traj.nis)),
        "scans": int(st.scans),
        "rejected": int(st.rejected),
        "ambiguous": int(st.ambiguous),
        "resets": int(st.resets),
        "gps_fixes_scored": int(inside.sum()),
        "headings_scored": int(valid.sum()),
        "mean_pos_std_m": float(traj.std_xy_m.mean()),
        "status_s": {k: round(v, 3) for k, v in sorted(reasons.items())},
    }
