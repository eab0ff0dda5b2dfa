"""``natnav eval slam``: SLAM on a dataset in the documented CSV format (docs/slam.md).

Usage::

    natnav eval slam --data DIR [--json] [--backend isam2|ekf] [--limit-s S]
    natnav eval slam-sim -o DIR [--length-km 4] [--laps 2] [--seed 1] [--odometry NAME]
    natnav eval slam-export -o DIR [--data data/acfr-carpark-2001] [--run 1]

``slam`` runs the localizer with a SLAM backend and no map on the dataset's odometry and
detections (its GPS is used for scoring only), then scores the track with the one scorer
after a best-fit rigid alignment to the GPS (``score(record, rigid=True)``): RMS, p95,
max, share within 2 sigma, NEES; plus the landmark count and the per-scan cost (CPU time
of the localizer's handling of each scan, and wall time). With a ``truth.csv``
(simulations) it also scores against the truth. ``slam-sim`` writes a simulated park in
the format (hw_sim.park); ``slam-export`` converts an ACFR car-park run (CSS detections
with their covariance, RTK GPS).

Progress goes to stderr; the result (a table, or one JSON object with ``--json``) to stdout.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from navdata import slamcsv
from navdata.slamcsv import NS_PER_S, Scan, SlamData
from protocol.errors import DataError
from protocol.paths import DATA_DIR
from protocol.vehicle import DEFAULT_PROFILE, add_vehicle_profile_argument, load_profile
from services.extractor.poles import DEFAULT_BEAM_SPACING_RAD, trunk_cov_rb
from services.localizer.core import LandmarksInput, Localizer, OdometryInput, PoseEstimate
from services.localizer.filters import FilterBackend
from services.localizer.model import ObservationNoise, ProcessNoise
from services.localizer.slambackends import make_slam_backend
from services.localizer.types import LocalizerConfig
from services.runtime.command import entry_point
from services.runtime.config import ArgumentParser
from services.scoring.metrics import RunRecord, Score, Track, Truth, score

Progress = Callable[[str], None]
BACKENDS = ("isam2", "ekf")
#: GPS 1-sigma when neither gps.csv nor dataset.toml says (non-RTK), m.
DEFAULT_GPS_STD_M = 3.0
#: Progress every this many scans.
PROGRESS_EVERY = 500


def start_of(meta: dict[str, object], initial_std: list[float] | None = None
             ) -> tuple[tuple[float, float, float], tuple[float, float, float], bool]:
    """The start pose ``(x_m, y_m, phi_rad)``, its variances ``(m^2, m^2, rad^2)`` and
    whether the dataset knows it, from dataset.toml's ``initial_pose`` and
    ``initial_std`` (``[x_m, y_m, phi_deg]``; ``initial_std`` wins over the file).
    Without ``initial_pose`` the start is ``(0, 0, 0)`` (the score aligns rigidly);
    without a std, the localizer's ``initial_std``. A simulation's start is exact and
    says so (hw_sim.park): with the localizer's 2 deg heading std instead, a 2 km park
    published 13 m of std for 2.5 m of error (NEES 0.07, docs/slam.md).

    Raises:
        DataError: a malformed ``initial_pose`` or ``initial_std``.
    """
    start = meta.get("initial_pose")
    pose0 = (0.0, 0.0, 0.0)
    if start is not None:
        if not (isinstance(start, list) and len(start) == 3):
            raise DataError("dataset.toml: initial_pose must be [x_m, y_m, phi_deg]")
        pose0 = (float(start[0]), float(start[1]), math.radians(float(start[2])))
    std = initial_std if initial_std is not None else meta.get("initial_std")
    cov0 = LocalizerConfig().initial_cov
    if std is not None:
        if not (isinstance(std, list) and len(std) == 3 and all(
                isinstance(v, (int, float)) and math.isfinite(v) and v >= 0 for v in std)):
            raise DataError("initial_std must be three stds >= 0: [x_m, y_m, phi_deg]")
        cov0 = (float(std[0]) ** 2, float(std[1]) ** 2, math.radians(float(std[2])) ** 2)
    return pose0, cov0, start is not None


@dataclass(frozen=True)
class SlamOptions:
    """How ``eval slam`` runs a dataset.

    Attributes:
        config: the localizer's config (noise, gate, limits; the deployed defaults
            with ``lost_pos_std_m`` read as the SLAM drift bound).
        backend: ``isam2`` (incremental smoothing) or ``ekf`` (EKF-SLAM).
        detection_noise: R for detections without covariance or diameter, and the
            floor of every detection's covariance.
        beam_spacing_rad: beam spacing of the detector's laser (the trunk model).
        limit_s: score only the first this many seconds (0 = all).
        start_in_truth_frame: the initial pose is the truth's (dataset.toml
            ``initial_pose``): the truth block is scored without alignment.
    """

    config: LocalizerConfig = field(default_factory=LocalizerConfig)
    backend: str = "isam2"
    detection_noise: ObservationNoise = field(default_factory=ObservationNoise)
    beam_spacing_rad: float = DEFAULT_BEAM_SPACING_RAD
    limit_s: float = 0.0
    start_in_truth_frame: bool = False


@dataclass
class SlamRun:
    """What one run gave: the record, the backend, per-scan costs."""

    record: RunRecord
    backend: FilterBackend
    scan_cpu_ms: np.ndarray
    scan_wall_ms: np.ndarray
    estimates: list[PoseEstimate]


def scan_covariance(scan: Scan, noise: ObservationNoise, spacing_rad: float) -> np.ndarray:
    """(M, 2, 2) covariance of each detection: the file's; else the trunk model from the
    diameter and range; else R (``noise``). The localizer floors it by R."""
    cov = scan.cov_rb.copy()
    need = ~np.all(np.isfinite(cov), axis=(1, 2))
    dia = need & np.isfinite(scan.diameter_m)
    if dia.any():
        cov[dia] = trunk_cov_rb(scan.range_m[dia], 0.5 * scan.diameter_m[dia],
                                noise.range_std_m, noise.bearing_std_rad, spacing_rad)
    rest = need & ~dia
    cov[rest] = noise.r()
    return cov


def make_backend(name: str, config: LocalizerConfig) -> FilterBackend:
    """A fresh SLAM backend at the config's initial pose (the localizer service's)."""
    return make_slam_backend(name, config)


def run(data: SlamData, options: SlamOptions, progress: Progress | None = None) -> SlamRun:
    """Odometry and detections through the localizer in stamp order (odometry first at
    equal stamps); a record with the GPS as truth."""
    cfg = options.config
    backend = make_backend(options.backend, cfg)
    loc = Localizer(cfg, backend=backend)
    t_end = (data.odom_stamp_ns[0] + int(options.limit_s * NS_PER_S) if options.limit_s > 0
             else np.iinfo(np.int64).max)
    events = [(int(t), 0, i) for i, t in enumerate(data.odom_stamp_ns.tolist()) if t <= t_end]
    events += [(s.stamp_ns, 1, i) for i, s in enumerate(data.scans) if s.stamp_ns <= t_end]
    events.sort()
    estimates: list[PoseEstimate] = []
    cpu: list[float] = []
    wall: list[float] = []
    n_scans = sum(1 for e in events if e[1] == 1)
    done = 0
    for t, kind, i in events:
        if kind == 0:
            estimates += loc.handle(t, "odometry", OdometryInput(
                t, float(data.speed_mps[i]), float(data.steer_rad[i]),
                is_encoder_wheel=not data.speed_is_axle))
            continue
        s = data.scans[i]
        obs = LandmarksInput(t, s.range_m, s.bearing_rad,
                             scan_covariance(s, options.detection_noise,
                                             options.beam_spacing_rad))
        c0, w0 = time.process_time(), time.perf_counter()
        estimates += loc.handle(t, "landmarks", obs)
        cpu.append(time.process_time() - c0)
        wall.append(time.perf_counter() - w0)
        done += 1
        if progress and (done % PROGRESS_EVERY == 0 or done == n_scans):
            e = estimates[-1]
            progress(f"scan {done}/{n_scans}: {e.status} ({e.status_reason}), "
                     f"{getattr(backend, 'n_landmarks', 0)} landmarks, "
                     f"{1e3 * float(np.mean(cpu[-PROGRESS_EVERY:])):.2f} ms/scan")
    estimates += loc.flush()
    record = RunRecord(Track.from_estimates(estimates), gps_truth(data, t_end), scans=n_scans)
    return SlamRun(record, backend, 1e3 * np.array(cpu), 1e3 * np.array(wall), estimates)


def gps_truth(data: SlamData, t_end: int = np.iinfo(np.int64).max) -> Truth:
    """The dataset's GPS as a position-only truth (std from the file, else dataset.toml's
    ``gps_std_m``, else :data:`DEFAULT_GPS_STD_M`)."""
    keep = data.gps_stamp_ns <= t_end
    std = float(data.meta.get("gps_std_m", DEFAULT_GPS_STD_M))  # type: ignore[arg-type]
    sigma = np.where(np.isfinite(data.gps_std_m), data.gps_std_m, std)[keep]
    return Truth(data.gps_stamp_ns[keep], data.gps_xy_m[keep],
                 np.full(int(keep.sum()), np.nan), sigma)


def truth_of(data: SlamData, t_end: int = np.iinfo(np.int64).max) -> Truth | None:
    """The simulation's exact truth (truth.csv), or None."""
    if not len(data.truth_stamp_ns):
        return None
    keep = data.truth_stamp_ns <= t_end
    return Truth.from_poses(data.truth_stamp_ns[keep], data.truth_pose[keep])


def route_length_m(data: SlamData) -> float:
    """Distance driven by the odometry (encoder wheel, |v| dt), m."""
    t = data.odom_stamp_ns.astype(float) / NS_PER_S
    return float(np.sum(np.abs(data.speed_mps[:-1]) * np.diff(t))) if len(t) > 1 else 0.0


def _stats_ms(v: np.ndarray, prefix: str) -> dict[str, float]:
    if not v.size:
        return {f"{prefix}_mean": math.nan}
    return {f"{prefix}_mean": float(np.mean(v)), f"{prefix}_p50": float(np.percentile(v, 50)),
            f"{prefix}_p95": float(np.percentile(v, 95)),
            f"{prefix}_p99": float(np.percentile(v, 99)), f"{prefix}_max": float(np.max(v))}


def final_error_m(scored: Score) -> float:
    """Position error at the last scored truth sample (after the scorer's alignment)."""
    e = scored.errors.err
    return float(np.hypot(e[-1, 0], e[-1, 1])) if len(e) else math.nan


def summary(data: SlamData, options: SlamOptions, result: SlamRun) -> dict[str, Any]:
    """The JSON result: the scorer's metrics (rigid) plus landmarks, cost, data counts."""
    scored = score(result.record, rigid=True, truth_sigma=True)
    out: dict[str, Any] = {"command": "eval slam", "backend": options.backend}
    out.update(scored.to_json())
    out["final_pos_m"] = final_error_m(scored)
    be = result.backend
    out["landmarks"] = int(getattr(be, "n_landmarks", 0))
    for name in ("n_tentative", "confirmed", "pruned", "duplicates", "keyframes", "loop_closures",
                 "post_fit_rejected", "joint_queries"):
        if hasattr(be, name):
            out[name.removeprefix("n_")] = int(getattr(be, name))
    calibration = getattr(be, "calibration", None)
    if calibration is not None:  # the smoother's odometry calibration at the end
        out["odometry_calibration"] = calibration()
    out.update(_stats_ms(result.scan_cpu_ms, "scan_cpu_ms"))
    out.update(_stats_ms(result.scan_wall_ms, "scan_wall_ms"))
    out["detections"] = data.detections
    out["gps_fixes"] = len(data.gps_stamp_ns)
    out["route_length_m"] = route_length_m(data)
    out["dropped_rows"] = dict(data.dropped)
    t_end = (data.odom_stamp_ns[0] + int(options.limit_s * NS_PER_S) if options.limit_s > 0
             else np.iinfo(np.int64).max)
    truth = truth_of(data, t_end)
    if truth is not None:
        ts = score(RunRecord(result.record.track, truth, scans=result.record.scans),
                   rigid=not options.start_in_truth_frame)
        out["truth"] = {k: ts.values[k] for k in (
            "rms_pos_m", "p95_pos_m", "max_pos_m", "within_2sigma_xy", "within_2sigma_x",
            "within_2sigma_y", "mean_nees_pos", "rms_heading_deg", "max_heading_deg")}
        out["truth"]["final_pos_m"] = final_error_m(ts)
    return out


# ------------------------------------------------------------------------------ CLI
def _add_noise_args(a: argparse.ArgumentParser) -> None:
    d = LocalizerConfig()
    a.add_argument("--speed-std", type=float, default=d.process_noise.speed_std_mps,
                   help="m/s at one odometry period (default %(default)s)")
    a.add_argument("--speed-scale-std", type=float, default=d.process_noise.speed_scale_std,
                   help="fraction of speed (default %(default)s)")
    a.add_argument("--steer-std-deg", type=float,
                   default=round(math.degrees(d.process_noise.steer_std_rad), 6),
                   help="deg at one odometry period (default %(default)s)")
    a.add_argument("--range-std", type=float, default=d.observation_noise.range_std_m,
                   help="m: R for detections without covariance or diameter, and the floor "
                   "of every detection's range std (default %(default)s)")
    a.add_argument("--bearing-std-deg", type=float,
                   default=round(math.degrees(d.observation_noise.bearing_std_rad), 6),
                   help="deg: as --range-std for the bearing (default %(default)s)")
    a.add_argument("--initial-std", type=float, nargs=3, default=None,
                   metavar=("X_M", "Y_M", "PHI_DEG"),
                   help="std of the start pose (default: dataset.toml's initial_std, else "
                   "the localizer's: " + ", ".join(
                       f"{v:g}" for v in (math.sqrt(d.initial_cov[0]), math.sqrt(
                           d.initial_cov[1]), math.degrees(math.sqrt(d.initial_cov[2]))))
                   + " m, m, deg)")
    a.add_argument("--gate-probability", type=float, default=d.gate_probability,
                   help="chi-square (2 dof) probability of the association gate")
    a.add_argument("--max-range", type=float, default=d.max_range_m,
                   help="m: detections beyond are ignored (default %(default)s)")
    a.add_argument("--lost-std", type=float, default=d.lost_pos_std_m,
                   help="m: lost when the std of the motion since the last match with a "
                   "confirmed landmark exceeds this (default %(default)s)")


def _parser() -> argparse.ArgumentParser:
    ap = ArgumentParser(prog="natnav eval slam", description=__doc__,
                        formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, required=True,
                    help="dataset folder (odometry.csv, detections.csv, gps.csv; docs/slam.md)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--backend", choices=BACKENDS, default="isam2",
                    help="isam2: incremental smoothing on a factor graph (default); ekf: "
                    "EKF-SLAM (small maps)")
    ap.add_argument("--vehicle-profile", default=None,
                    help="vehicle profile NAME|PATH (default: dataset.toml's, else "
                    f"{DEFAULT_PROFILE})")
    ap.add_argument("--limit-s", type=float, default=0.0,
                    help="use only the first S seconds (0 = all)")
    ap.add_argument("--beam-spacing-deg", type=float,
                    default=math.degrees(DEFAULT_BEAM_SPACING_RAD),
                    help="laser beam spacing of the trunk detector (covariance model of "
                    "detections with a diameter; default %(default)s)")
    _add_noise_args(ap)
    ap.add_argument("--quiet", action="store_true", help="no progress on stderr")
    return ap


def options_from(args: argparse.Namespace, data: SlamData) -> SlamOptions:
    """SlamOptions from parsed arguments and the dataset's dataset.toml."""
    meta = data.meta
    profile = args.vehicle_profile or str(meta.get("vehicle_profile", DEFAULT_PROFILE))
    geom = load_profile(profile).geometry
    range_std = float(meta.get("range_std_m", args.range_std))  # type: ignore[arg-type]
    bearing_deg = float(meta.get("bearing_std_deg", args.bearing_std_deg))  # type: ignore[arg-type]
    if args.range_std != LocalizerConfig().observation_noise.range_std_m:
        range_std = args.range_std  # the command line wins over the file
    if args.bearing_std_deg != round(math.degrees(
            LocalizerConfig().observation_noise.bearing_std_rad), 6):
        bearing_deg = args.bearing_std_deg
    noise = ObservationNoise(range_std, math.radians(bearing_deg))
    pose0, cov0, known = start_of(meta, args.initial_std)
    cfg = LocalizerConfig(initial_pose=pose0, initial_cov=cov0,
        geometry=geom,
        process_noise=ProcessNoise(args.speed_std, args.speed_scale_std,
                                   math.radians(args.steer_std_deg)),
        observation_noise=noise, gate_probability=args.gate_probability,
        max_range_m=args.max_range, lost_pos_std_m=args.lost_std)
    return SlamOptions(cfg, args.backend, noise, math.radians(args.beam_spacing_deg),
                       args.limit_s, known)


def _printer(quiet: bool) -> Progress:
    t0 = time.monotonic()

    def progress(msg: str) -> None:
        if not quiet:
            print(f"[{time.monotonic() - t0:6.1f} s] {msg}", file=sys.stderr, flush=True)

    return progress


def _print(result: dict[str, Any], as_json: bool) -> None:
    if as_json:
        print(json.dumps(result, sort_keys=False, default=float))
        return
    width = max(len(k) for k in result)
    for k, v in result.items():
        vs = (f"{v:.4f}" if isinstance(v, float) else "n/a" if v is None
              else json.dumps(v) if isinstance(v, dict) else str(v))
        print(f"{k:<{width}}  {vs}")


@entry_point("eval slam")
def slam_cli(argv: list[str]) -> int:
    """``natnav eval slam``."""
    args = _parser().parse_args(argv)
    progress = _printer(args.quiet)
    data = slamcsv.load(args.data)
    progress(f"{args.data}: {len(data.odom_stamp_ns)} odometry samples, {len(data.scans)} "
             f"scans, {data.detections} detections, {len(data.gps_stamp_ns)} GPS fixes"
             + (f"; dropped {sum(data.dropped.values())} bad rows" if data.dropped else ""))
    options = options_from(args, data)
    t0 = time.monotonic()
    result = run(data, options, progress)
    out = summary(data, options, result)
    out["elapsed_s"] = round(time.monotonic() - t0, 2)
    _print(out, args.json)
    return 0


@entry_point("eval slam-sim")
def sim_cli(argv: list[str]) -> int:
    """``natnav eval slam-sim``: write a simulated park dataset."""
    from hw_sim.park import ParkParams, generate, odometry_errors  # noqa: PLC0415

    ap = ArgumentParser(prog="natnav eval slam-sim", description=sim_cli.__doc__)
    ap.add_argument("-o", "--out", type=Path, required=True, help="dataset folder to write")
    ap.add_argument("--length-km", type=float, default=4.0, help="route length (km)")
    ap.add_argument("--laps", type=int, default=2, help="laps of the loop")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--odometry", default="park",
                    help="odometry errors: park (the park's own: 1 %% encoder scale, 2 %% "
                    "steering gain, 0.3 deg bias) or a sensor block of hw_sim/sensors, e.g. "
                    "acfr_carpark_2001 (the real vehicle as natnav calibrate measured it)")
    args = ap.parse_args(argv)
    progress = _printer(False)
    errors = {} if args.odometry == "park" else odometry_errors(args.odometry)
    p = ParkParams(seed=args.seed, loop_length_m=1000.0 * args.length_km / args.laps,
                   laps=args.laps, **errors)
    park = generate(p)
    slamcsv.write(args.out, park.data)
    progress(f"{args.out}: {park.route_length_m:.0f} m, {len(park.trees_xy_m)} trunks/poles, "
             f"{len(park.data.scans)} scans, {park.data.detections} detections, "
             f"{len(park.data.gps_stamp_ns)} GPS fixes")
    return 0


@entry_point("eval slam-export")
def export_cli(argv: list[str]) -> int:
    """``natnav eval slam-export``: an ACFR car-park run in the SLAM dataset format."""
    from services.evaluation.slam_export import export_acfr  # noqa: PLC0415

    ap = ArgumentParser(prog="natnav eval slam-export", description=export_cli.__doc__)
    ap.add_argument("-o", "--out", type=Path, required=True, help="dataset folder to write")
    ap.add_argument("--data", type=Path, default=DATA_DIR, help="ACFR dataset folder")
    ap.add_argument("--run", type=int, default=1, help="run number")
    add_vehicle_profile_argument(ap)  # written into dataset.toml for natnav eval slam
    args = ap.parse_args(argv)
    data = export_acfr(args.data, args.run, profile=args.vehicle_profile)
    slamcsv.write(args.out, data)
    _printer(False)(f"{args.out}: {len(data.scans)} scans, {data.detections} detections, "
                    f"{len(data.gps_stamp_ns)} GPS fixes")
    return 0


COMMANDS: dict[str, Callable[[list[str]], int]] = {
    "slam": slam_cli, "slam-sim": sim_cli, "slam-export": export_cli}
