"""``natnav map``: build, inspect and query landmark maps.

Subcommands::

    natnav map build --data DIR --runs 1 [2 ...] -o MAP.sqlite [--vehicle-profile NAME]
    natnav map info MAP.sqlite
    natnav map query MAP.sqlite --x 0 --y 0 --radius 10 [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from protocol.paths import DATA_DIR
from protocol.vehicle import add_vehicle_profile_argument, load_profile
from services.extractor.features import FEATURE_CHOICES
from services.mapper.build import BuildParams
from services.mapper.store import MapStore
from services.runtime.command import entry_point
from services.runtime.config import ArgumentParser


def _parser() -> argparse.ArgumentParser:
    ap = ArgumentParser(prog="natnav map", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("build", help="build a map from runs with RTK GPS (ACFR layout)")
    b.add_argument("--data", type=Path, default=DATA_DIR, help="dataset folder")
    b.add_argument("--runs", type=int, nargs="+", default=[1], help="run numbers")
    add_vehicle_profile_argument(b)
    b.add_argument("-o", "--output", type=Path, required=True, help="SQLite file to write")
    b.add_argument("--features", choices=FEATURE_CHOICES, default="auto",
                   help="feature extractor (auto: css)")
    b.add_argument("--cluster-radius", type=float, default=BuildParams.cluster_radius_m,
                   help="m")
    b.add_argument("--min-sightings", type=int, default=BuildParams.min_sightings)
    b.add_argument("--replace", action="store_true", help="clear an existing map first")
    i = sub.add_parser("info", help="print landmark count, bounds, version and metadata")
    i.add_argument("map", type=Path)
    q = sub.add_parser("query", help="landmarks within a radius")
    q.add_argument("map", type=Path)
    q.add_argument("--x", type=float, required=True, help="centre east (m)")
    q.add_argument("--y", type=float, required=True, help="centre north (m)")
    q.add_argument("--radius", type=float, required=True, help="m")
    q.add_argument("--json", action="store_true")
    return ap


def _build(args: argparse.Namespace) -> int:
    from navdata.acfr import load_run  # noqa: PLC0415 - heavy, only here
    from services.extractor.features import extract_run, feature_fn  # noqa: PLC0415
    from services.mapper.survey import map_from_runs  # noqa: PLC0415

    t0 = time.monotonic()

    def progress(msg: str) -> None:
        print(f"[{time.monotonic() - t0:6.1f} s] {msg}", file=sys.stderr, flush=True)

    profile = load_profile(args.vehicle_profile)
    fn, name = feature_fn(args.features)
    runs = []
    for n in args.runs:
        run = load_run(args.data, n)
        runs.append((run, extract_run(run, fn, progress)))
    lms = map_from_runs(runs, profile.geometry,
                        BuildParams(cluster_radius_m=args.cluster_radius,
                                    min_sightings=args.min_sightings))
    with MapStore(args.output) as store:
        if args.replace:
            store.clear()
        version = store.upsert(lms)
        store.set_meta("source", f"{args.data} runs {args.runs}")
        store.set_meta("features", name)
        store.set_meta("vehicle_profile", profile.name)
    print(f"{args.output}: {len(lms)} landmarks, version {version}")
    return 0


@entry_point("map")
def cli(argv: list[str]) -> int:
    """Entry point of ``natnav map``; returns the exit code."""
    args = _parser().parse_args(argv)
    if args.cmd == "build":
        return _build(args)
    if not args.map.exists():
        print(f"natnav map: no such map {args.map}", file=sys.stderr)
        return 2
    with MapStore(args.map, readonly=True) as store:
        if args.cmd == "info":
            print(json.dumps({"landmarks": store.count(), "version": store.version,
                              "bounds_m": store.bounds(), "meta": store.meta()}))
            return 0
        got = store.query_radius(args.x, args.y, args.radius)
        if args.json:
            print(json.dumps({"version": store.version, "ids": got.ids.tolist(),
                              "xy_m": got.xy_m.round(4).tolist(),
                              "sightings": got.sightings.tolist()}))
        else:
            for i, p, s in zip(got.ids, got.xy_m, got.sightings, strict=True):
                print(f"{i:8d}  {p[0]:9.3f} {p[1]:9.3f}  seen {s}")
    return 0
