"""``natnav eval acfr``: build a map from GPS runs, localise another run, score it.

Usage::

    natnav eval acfr --data DIR --map-runs 1 --run 2 [--slam] [--json] [--figures DIR]

The metrics are the one scorer's (docs/scoring.md), with the eval's earlier keys
(``gps_fixes_scored``, ``updates``, ``status_s``, ...) kept.

Progress goes to stderr; the result (a table, or one JSON object with ``--json``)
to stdout.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np

from navdata.acfr import AcfrRun, check_runs, load_profiled_run, run_numbers
from protocol.paths import DATA_DIR
from protocol.vehicle import VehicleGeometry, add_vehicle_profile_argument, load_profile
from services.evaluation.pipeline import (
    for_mapping,
    localize_run,
    map_view,
    run_features,
    score_run,
)
from services.extractor.features import FEATURE_CHOICES, feature_fn
from services.localizer.core import LocalizerConfig
from services.localizer.filters import FilterBackend
from services.localizer.slam import SlamFilter
from services.mapper.build import BuildParams
from services.mapper.store import Landmarks, MapStore
from services.mapper.survey import map_from_runs
from services.runtime.command import entry_point
from services.runtime.config import ArgumentParser, parse_sets
from services.runtime.params import build, format_value
from services.runtime.params import defaults as schema_defaults
from services.scoring.metrics import score
from services.scoring.replay import DEFAULT_PERSISTENCE, ExtractorChoice

#: The flags kept for the localizer keys they set (``--set KEY=VALUE`` takes any key).
#: Unset, every key is the deployed filter's default (``LocalizerConfig()``, tuned on
#: run 2 against a run-1 map: docs/localizer.md lists the sweep).
LOCALIZER_FLAGS = {"gate_probability": "gate_probability", "speed_std": "speed_std_mps",
                   "speed_scale_std": "speed_scale_std", "steer_std_deg": "steer_std_deg",
                   "range_std": "range_std_m", "bearing_std_deg": "bearing_std_deg",
                   "lost_match_ratio": "lost_match_ratio"}
#: Lost below this matched/observed ratio over 10 s. It depends on the extractor: on run
#: 2 a healthy filter matches >= 75 % of CSS points (a diverged one ~30 %), but only
#: >= 20 % of the simple extractor's (diverged ~7 %). css: the localizer's default.
DEFAULT_LOST_MATCH_RATIO = {"css": LocalizerConfig().lost_match_ratio, "simple": 0.1}


def _localizer_default(key: str) -> str:
    return format_value(schema_defaults(LocalizerConfig)[key])


def localizer_config(args: argparse.Namespace, feature_name: str,
                     geometry: VehicleGeometry) -> LocalizerConfig:
    """The filter of the run: the deployed defaults, then ``--set`` and the legacy flags
    (which win), with the vehicle profile's geometry.

    Raises:
        ConfigError: an unknown key or a bad value, naming it.
    """
    values, sources = parse_sets("localizer", LocalizerConfig, args.sets)
    for dest, key in LOCALIZER_FLAGS.items():
        value = getattr(args, dest)
        if value is not None:
            values[key] = value
            sources[key] = "--" + dest.replace("_", "-")
    values.setdefault("lost_match_ratio", DEFAULT_LOST_MATCH_RATIO[feature_name])
    cfg: LocalizerConfig = build(LocalizerConfig, values, sources=sources)
    return replace(cfg, geometry=geometry)


def _parser() -> argparse.ArgumentParser:
    ap = ArgumentParser(prog="natnav eval", description=__doc__,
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
    a.add_argument("--figures", type=Path, default=None, metavar="DIR",
                   help="also draw the paper's figures of the localised run into DIR"
                   " (path, heading, errors with 2-sigma bounds, NIS)")
    a.add_argument("--features", choices=FEATURE_CHOICES, default="auto",
                   help="feature extractor: the CSS extractor, the simple geometric one, or"
                   " css when available (default)")
    a.add_argument("--persistence", action=argparse.BooleanOptionalAction,
                   default=None,
                   help="run the extractor service's k-of-n persistence over consecutive scans"
                   " (as the live extractor node; css only; default: "
                   + ("on" if DEFAULT_PERSISTENCE else "off") + " for css)")
    a.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                   help="any localizer key, as natnav localizer takes it (its --help lists "
                        "them), e.g. --set late_tolerance_s=0; repeatable. Unset keys are "
                        "the deployed filter's defaults")
    _key = _localizer_default
    a.add_argument("--gate-probability", type=float, default=None,
                   help=f"= --set gate_probability (default {_key('gate_probability')})")
    a.add_argument("--speed-std", type=float, default=None,
                   help=f"m/s, = --set speed_std_mps (default {_key('speed_std_mps')})")
    a.add_argument("--speed-scale-std", type=float, default=None,
                   help=f"fraction of speed, = --set speed_scale_std (default "
                        f"{_key('speed_scale_std')})")
    a.add_argument("--steer-std-deg", type=float, default=None,
                   help=f"= --set steer_std_deg (default {_key('steer_std_deg')})")
    a.add_argument("--range-std", type=float, default=None,
                   help=f"m, = --set range_std_m (default {_key('range_std_m')})")
    a.add_argument("--bearing-std-deg", type=float, default=None,
                   help=f"= --set bearing_std_deg (default {_key('bearing_std_deg')})")
    a.add_argument("--cluster-radius", type=float, default=BuildParams.cluster_radius_m, help="m")
    a.add_argument("--min-sightings", type=int, default=BuildParams.min_sightings)
    a.add_argument("--lost-match-ratio", type=float, default=None,
                   help="lost below this windowed matched/observed ratio (default: 0.4 for"
                   " css, 0.1 for simple; 0 disables)")
    a.add_argument("--cv", action="store_true",
                   help="also cross-validate: every split of the runs in --data (map from one run"
                   " localising another; both runs with the scored stretch held out; region-out"
                   " splits scored in and out of the map); one table, --json adds 'cv'")
    a.add_argument("--cv-duration", type=float, default=None, metavar="S",
                   help="with --cv: localise each run only up to S seconds after it starts to move"
                   " (quick checks; the maps use the whole runs)")
    a.add_argument("--quiet", action="store_true", help="no progress on stderr")
    return ap


def _slam_backend(lms: Landmarks) -> Callable[[np.ndarray, np.ndarray], FilterBackend]:
    """The ``--slam`` backend, starting from the map ``lms``."""
    prior = map_view(lms)

    def slam_factory(x0: np.ndarray, P0: np.ndarray) -> FilterBackend:
        return SlamFilter(x0, P0, prior=prior)

    return slam_factory


@entry_point("eval")
def cli(argv: list[str]) -> int:
    """Entry point of ``natnav eval``; returns the exit code."""
    if argv and argv[0] in ("slam", "slam-sim", "slam-export"):  # docs/slam.md
        from services.evaluation.slam import COMMANDS  # noqa: PLC0415 - gtsam, hw_sim

        return COMMANDS[argv[0]](argv[1:])
    args = _parser().parse_args(argv)
    t_start = time.monotonic()

    def progress(msg: str) -> None:
        if not args.quiet:
            print(f"[{time.monotonic() - t_start:6.1f} s] {msg}", file=sys.stderr, flush=True)

    if args.run in args.map_runs:
        print("natnav eval: --run must not be one of --map-runs", file=sys.stderr)
        return 2
    _, feature_name = feature_fn(args.features)
    if args.persistence and feature_name != "css":
        print("natnav eval: --persistence needs the css features", file=sys.stderr)
        return 2
    persistence = (DEFAULT_PERSISTENCE and feature_name == "css") if args.persistence is None else args.persistence
    extractor = ExtractorChoice(feature_name, persistence=persistence)
    profile = load_profile(args.vehicle_profile)
    geom = profile.geometry
    cfg = localizer_config(args, feature_name, geom)  # checked before any data is read

    def load(number: int) -> AcfrRun:
        """Run ``number`` as the profile reads it (a calibrated profile's steering,
        wheel scale and laser time offset)."""
        return load_profiled_run(args.data, number, profile)

    map_runs = [r for r in args.map_runs if r > 0] if args.map is None else []
    check_runs(args.data, [*map_runs, args.run])
    progress(f"features: {feature_name}" + (" with persistence" if persistence else ""))
    runs = []
    for n in map_runs:
        run = load(n)
        runs.append((run, for_mapping(run_features(run, extractor, progress))))
    build = BuildParams(cluster_radius_m=args.cluster_radius, min_sightings=args.min_sightings)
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
    target = load(args.run)
    feats = run_features(target, extractor, progress)
    backend_for = _slam_backend if args.slam else None
    factory = backend_for(lms) if backend_for else None
    done = localize_run(target, map_view(lms), feats, cfg, backend_factory=factory,
                        progress=progress, start_std_from_gps=True)
    result: dict[str, object] = {
        "run": args.run, "map_runs": map_runs, "slam": bool(args.slam),
        "features": feature_name, "persistence": bool(persistence),
        "map_landmarks": len(lms),
    }
    done.record = replace(done.record, map_xy_m=lms.xy_m, map_cov=lms.cov_m2)
    scored = score(done.record)
    result.update(score_run(done, scored))
    if args.figures is not None:
        from services.scoring.figures import write_figures  # noqa: PLC0415 - matplotlib

        files = write_figures(args.figures, done.record, scored, paper_names=True,
                              title=f"ACFR run {args.run}, map of runs {map_runs or args.map}")
        progress(f"figures: {', '.join(str(f) for f in files)}")
    if args.slam:
        backend = done.localizer.filter
        result["slam_landmarks"] = int(getattr(backend, "n_landmarks", 0))
    cv_table = ""
    if args.cv:
        from services.evaluation import cv  # noqa: PLC0415 - only with --cv

        numbers = run_numbers(args.data)
        if len(numbers) < 2:
            print(f"natnav eval: --cv needs two runs or more in {args.data}", file=sys.stderr)
            return 2
        data = {}
        for n in numbers:
            run = target if n == args.run else load(n)
            data[n] = cv.RunData.make(run, feats if n == args.run
                                      else run_features(run, extractor, progress), geom)
        results = cv.run_cv(data, cfg, build, backend_for=backend_for,
                            duration_s=args.cv_duration, progress=progress)
        summary = cv.summarize(results)
        result["cv"] = summary
        cv_table = cv.format_table(summary)
    result["elapsed_s"] = round(time.monotonic() - t_start, 2)
    if args.json:
        print(json.dumps(result, sort_keys=False))
    else:
        width = max(len(k) for k in result)
        for k, v in result.items():
            if k == "cv":
                continue
            vs = f"{v:.4f}" if isinstance(v, float) else "n/a" if v is None else str(v)
            print(f"{k:<{width}}  {vs}")
        if cv_table:
            print()
            print(cv_table)
    return 0
