"""``natnav eval acfr``: build a map from GPS runs, localise another run, score it.

Usage::

    natnav eval acfr --data DIR --map-runs 1 --run 2 [--slam] [--json]

Progress goes to stderr; the result (a table, or one JSON object with ``--json``)
to stdout.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from datasets.acfr import load_run
from protocol.paths import DATA_DIR
from protocol.vehicle import add_vehicle_profile_argument
from services.evaluation.pipeline import localize_run, score
from services.extractor.features import FEATURE_CHOICES, extract_run, feature_fn
from services.localizer.core import LocalizerConfig
from services.localizer.filters import FilterBackend
from services.localizer.model import ObservationNoise, ProcessNoise
from services.localizer.slam import SlamFilter
from services.mapper.build import BuildParams
from services.mapper.store import Landmarks, MapStore
from services.mapper.survey import map_from_runs

#: Tuned on run 2 against a run-1 map (docs/localizer.md lists the sweep).
DEFAULT_SPEED_STD_MPS = 0.05
DEFAULT_SPEED_SCALE_STD = 0.05
DEFAULT_STEER_STD_DEG = 5.0
DEFAULT_RANGE_STD_M = 0.07
DEFAULT_BEARING_STD_DEG = 0.7
DEFAULT_GATE_PROBABILITY = 0.99
DEFAULT_CLUSTER_RADIUS_M = 0.6
DEFAULT_MIN_SIGHTINGS = 3
#: Lost below this matched/observed ratio over 10 s. It depends on the extractor: on run
#: 2 a healthy filter matches >= 75 % of CSS points (a diverged one ~30 %), but only
#: >= 20 % of the simple extractor's (diverged ~7 %).
DEFAULT_LOST_MATCH_RATIO = {"css": 0.4, "simple": 0.1}


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="natnav eval", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="dataset", required=True)
    a = sub.add_parser("acfr", help="ACFR car-park runs (data/acfr-carpark-2001 layout)")
    a.add_argument("--data", type=Path, default=DATA_DIR, help="dataset folder")
    a.add_argument("--map-runs", type=int, nargs="+", default=[1],
                   help="runs whose GPS-located features build the map")
    a.add_argument("--run", type=int, default=2, help="run to localise (without GPS)")
    add_vehicle_profile_argument(a)
    a.add_argument("--slam", action="store_true",
                   help="EKF-SLAM: start from the map of --map-runs (none with --map-runs 0)"
                   " and add landmarks")
    a.add_argument("--map", type=Path, default=None,
                   help="use this map file (natnav map build -o) instead of building one")
    a.add_argument("--json", action="store_true", help="print one JSON object")
    a.add_argument("--features", choices=FEATURE_CHOICES, default="auto",
                   help="feature extractor: the CSS extractor, the simple geometric one, or"
                   " css when available (default)")
    a.add_argument("--gate-probability", type=float, default=DEFAULT_GATE_PROBABILITY)
    a.add_argument("--speed-std", type=float, default=DEFAULT_SPEED_STD_MPS, help="m/s")
    a.add_argument("--speed-scale-std", type=float, default=DEFAULT_SPEED_SCALE_STD,
                   help="fraction of speed")
    a.add_argument("--steer-std-deg", type=float, default=DEFAULT_STEER_STD_DEG)
    a.add_argument("--range-std", type=float, default=DEFAULT_RANGE_STD_M, help="m")
    a.add_argument("--bearing-std-deg", type=float, default=DEFAULT_BEARING_STD_DEG)
    a.add_argument("--cluster-radius", type=float, default=DEFAULT_CLUSTER_RADIUS_M, help="m")
    a.add_argument("--min-sightings", type=int, default=DEFAULT_MIN_SIGHTINGS)
    a.add_argument("--lost-match-ratio", type=float, default=None,
                   help="lost below this windowed matched/observed ratio (default: 0.4 for"
                   " css, 0.1 for simple; 0 disables)")
    a.add_argument("--quiet", action="store_true", help="no progress on stderr")
    return ap


def cli(argv: list[str]) -> int:
    """Entry point of ``natnav eval``; returns the exit code."""
    args = _parser().parse_args(argv)
    t_start = time.monotonic()

    def progress(msg: str) -> None:
        if not args.quiet:
            print(f"[{time.monotonic() - t_start:6.1f} s] {msg}", file=sys.stderr, flush=True)

    if args.run in args.map_runs:
        print("natnav eval: --run must not be one of --map-runs", file=sys.stderr)
        return 2
    features, feature_name = feature_fn(args.features)
    progress(f"features: {feature_name}")
    geom = args.vehicle_profile.geometry
    map_runs = [r for r in args.map_runs if r > 0] if args.map is None else []
    runs = []
    for n in map_runs:
        run = load_run(args.data, n)
        runs.append((run, extract_run(run, features, progress)))
    build = BuildParams(cluster_radius_m=args.cluster_radius, min_sightings=args.min_sightings,
                        cov_of_mean=False)
    if args.map is not None:
        if not args.map.exists():
            print(f"natnav eval: no such map {args.map}", file=sys.stderr)
            return 2
        with MapStore(args.map, readonly=True) as store:
            lms = store.all()
        map_runs = []
        progress(f"map: {len(lms)} landmarks from {args.map}")
    else:
        lms = map_from_runs(runs, geom, build) if runs else Landmarks.make(np.zeros((0, 2)))
        progress(f"map: {len(lms)} landmarks from runs {map_runs}")
    target = load_run(args.data, args.run)
    feats = extract_run(target, features, progress)
    cfg = LocalizerConfig(
        geometry=geom,
        process_noise=ProcessNoise(args.speed_std, args.speed_scale_std,
                                   math.radians(args.steer_std_deg)),
        observation_noise=ObservationNoise(args.range_std, math.radians(args.bearing_std_deg)),
        gate_probability=args.gate_probability,
        lost_match_ratio=(DEFAULT_LOST_MATCH_RATIO[feature_name] if args.lost_match_ratio is None
                          else args.lost_match_ratio),
    )
    factory: Callable[[np.ndarray, np.ndarray], FilterBackend] | None = None
    if args.slam:
        prior = lms.to_view()

        def slam_factory(x0: np.ndarray, P0: np.ndarray) -> FilterBackend:
            return SlamFilter(x0, P0, prior=prior)

        factory = slam_factory

    traj = localize_run(target, lms.to_view(), feats, cfg, backend_factory=factory,
                        progress=progress)
    result: dict[str, object] = {
        "run": args.run, "map_runs": map_runs, "slam": bool(args.slam),
        "features": feature_name, "map_landmarks": len(lms),
    }
    result.update(score(target, traj, geom))
    if args.slam:
        backend = traj.localizer.filter
        result["slam_landmarks"] = int(getattr(backend, "n_landmarks", 0))
    result["elapsed_s"] = round(time.monotonic() - t_start, 2)
    if args.json:
        print(json.dumps(result, sort_keys=False))
    else:
        width = max(len(k) for k in result)
        for k, v in result.items():
            vs = f"{v:.4f}" if isinstance(v, float) else str(v)
            print(f"{k:<{width}}  {vs}")
    return 0
