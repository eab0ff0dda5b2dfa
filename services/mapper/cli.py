"""``natnav map``: build, merge, inspect and query landmark maps.

Subcommands::

    natnav map build --data DIR --runs 1 [2 ...] -o MAP.sqlite [--vehicle-profile NAME]
    natnav map merge MAP.sqlite --data DIR --run N [--poses gps|localized] [--json]
    natnav map merge MAP.sqlite --from OTHER.sqlite [--json]
    natnav map info MAP.sqlite [--table]
    natnav map query MAP.sqlite --x 0 --y 0 --radius 10 [--json]
    natnav map view-bias --data DIR --runs 1 2 [--json]

A map from several runs is built run by run: each run is mapped alone, aligned to the
map (a per-run offset; the first run defines the frame), and its landmarks fused with
their covariance; every landmark keeps how often it was in view and seen, and its
existence probability (docs/localizer.md, "Maps from several runs"). ``merge`` adds one
more run to an existing map the same way: a run located by its GPS (``--poses gps``) or
by the localizer on this map (``--poses localized``), or every run of another map.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from protocol.errors import BadFileError, UsageError
from protocol.paths import DATA_DIR
from protocol.vehicle import VehicleGeometry, add_vehicle_profile_argument, load_profile
from services.extractor.features import FEATURE_CHOICES, ScanFeatures
from services.mapper.build import BuildParams, PosedScan
from services.mapper.store import CONFIRMED, KIND_NAMES, PROVISIONAL, Landmarks, MapStore
from services.runtime.command import entry_point
from services.runtime.config import ArgumentParser

#: Existence-probability bins of ``natnav map info`` (lower edges, descending).
EXIST_BINS = ((0.9, ">=0.9"), (0.5, "0.5-0.9"), (0.0, "<0.5"))
#: ``--poses localized``: ``(run, features, map landmarks, geometry) -> (S, 3) laser poses``
#: (given by the command layer above, which can run the localizer over a logged run).
Localize = Callable[[Any, list[ScanFeatures], Landmarks, VehicleGeometry], np.ndarray]
Progress = Callable[[str], None]
#: ``(run, --features choice, progress) -> features of every scan`` (the command layer
#: above gives the live extractor's, persistence included, so that a built map is the
#: map ``natnav eval acfr`` and its ``--cv`` score; alone: the per-scan extractor).
Extract = Callable[[Any, str, Progress], list[ScanFeatures]]


def _build_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--features", choices=FEATURE_CHOICES, default="auto",
                   help="feature extractor (auto: css)")
    p.add_argument("--cluster-radius", type=float, default=BuildParams.cluster_radius_m,
                   help="m")
    p.add_argument("--min-sightings", type=int, default=BuildParams.min_sightings)
    p.add_argument("--no-scans", action="store_true",
                   help="do not keep the runs' posed scans in the map (smaller file; landmarks "
                        "found by later runs are then not judged on these runs' passes)")
    add_vehicle_profile_argument(p)


def _parser() -> argparse.ArgumentParser:
    ap = ArgumentParser(prog="natnav map", description=__doc__,
                        formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("build", help="build a map from runs with RTK GPS (ACFR layout)")
    b.add_argument("--data", type=Path, default=DATA_DIR, help="dataset folder")
    b.add_argument("--runs", type=int, nargs="+", default=[1], help="run numbers")
    b.add_argument("-o", "--output", type=Path, required=True, help="SQLite file to write")
    b.add_argument("--replace", action="store_true",
                   help="clear an existing map first (else the runs are merged into it)")
    _build_args(b)
    m = sub.add_parser("merge", help="add a located run's landmarks (or another map) to a map")
    m.add_argument("map", type=Path, help="the map to add to (created when missing)")
    src = m.add_mutually_exclusive_group(required=True)
    src.add_argument("--run", type=int, help="run number in --data")
    src.add_argument("--from", dest="other", type=Path, metavar="OTHER.sqlite",
                     help="merge every run of another map")
    m.add_argument("--data", type=Path, default=DATA_DIR, help="dataset folder")
    m.add_argument("--poses", choices=("gps", "localized"), default="gps",
                   help="where the run's scans were: its RTK GPS (a survey run) or the "
                        "localizer's poses on this map (a run without GPS)")
    m.add_argument("--json", action="store_true", help="print what the merge did as JSON")
    _build_args(m)
    i = sub.add_parser("info", help="landmark counts (by kind, by existence), bounds, version, "
                                    "runs and metadata, as JSON")
    i.add_argument("map", type=Path)
    i.add_argument("--table", action="store_true", help="print a table instead of JSON")
    q = sub.add_parser("query", help="landmarks within a radius")
    q.add_argument("map", type=Path)
    q.add_argument("--x", type=float, required=True, help="centre east (m)")
    q.add_argument("--y", type=float, required=True, help="centre north (m)")
    q.add_argument("--radius", type=float, required=True, help="m")
    q.add_argument("--json", action="store_true")
    v = sub.add_parser("view-bias", help="do the landmarks move with the viewpoint? the "
                                         "cross-run test of the laser's range scale and "
                                         "bearing against the GPS poses (docs/maps.md)")
    v.add_argument("--data", type=Path, default=DATA_DIR, help="dataset folder")
    v.add_argument("--runs", type=int, nargs="+", default=[1, 2],
                   help="run numbers (two or more)")
    v.add_argument("--min-per-run", type=int, default=8,
                   help="a landmark is used when every run saw it this often")
    v.add_argument("--json", action="store_true", help="print the result as JSON")
    _build_args(v)
    return ap


def _progress() -> Progress:
    t0 = time.monotonic()

    def progress(msg: str) -> None:
        print(f"[{time.monotonic() - t0:6.1f} s] {msg}", file=sys.stderr, flush=True)

    return progress


def _build_params(args: argparse.Namespace) -> BuildParams:
    if args.cluster_radius <= 0.0:
        raise UsageError(f"--cluster-radius must be > 0, got {args.cluster_radius}")
    if args.min_sightings < 1:
        raise UsageError(f"--min-sightings must be >= 1, got {args.min_sightings}")
    return BuildParams(cluster_radius_m=args.cluster_radius, min_sightings=args.min_sightings)


def _located(args: argparse.Namespace, numbers: list[int], progress: Progress,
             localize: Localize | None = None, base: Landmarks | None = None,
             extract: Extract | None = None) -> list[tuple[str, list[PosedScan]]]:
    from navdata.acfr import load_profiled_run  # noqa: PLC0415 - heavy, only here
    from services.extractor.features import extract_run, feature_fn  # noqa: PLC0415
    from services.mapper.survey import located_scans  # noqa: PLC0415

    profile = load_profile(args.vehicle_profile)
    geom = profile.geometry
    fn, _ = feature_fn(args.features)
    out = []
    for n in numbers:
        run = load_profiled_run(args.data, n, profile)
        feats = (extract(run, args.features, progress) if extract is not None
                 else extract_run(run, fn, progress))
        poses = None
        if getattr(args, "poses", "gps") == "localized":
            if localize is None:
                raise UsageError("--poses localized needs the localizer: run it as "
                                 "'natnav map merge' (not services.mapper.cli)")
            assert base is not None
            progress(f"run {n}: localizing on the map ({len(base)} landmarks)")
            poses = localize(run, feats, base, geom)
        out.append((f"{args.data} run {n}", located_scans(run, feats, geom, poses)))
    return out


def _merge_report(reports: list[Any], store: MapStore) -> dict[str, Any]:
    return {
        "map": store.path, "version": store.version,
        "runs": [{"run_id": r.run.run_id, "name": r.run.name, "source": r.run.source,
                  "offset_m": [round(float(v), 4) for v in r.offset.offset_m],
                  "offset_std_m": [round(float(v), 4) for v in np.sqrt(np.diag(r.offset.cov_m2))],
                  "aligned": bool(r.offset.aligned), "align_pairs": r.offset.pairs,
                  "matched": r.matched, "added": r.added} for r in reports],
        "landmarks": store.count(),
    }


def _build(args: argparse.Namespace, extract: Extract | None = None) -> int:
    from services.mapper.merge import load_state, merge_run, save_state  # noqa: PLC0415

    progress = _progress()
    profile = load_profile(args.vehicle_profile)
    params = _build_params(args)
    located = _located(args, list(args.runs), progress, extract=extract)
    from services.extractor.features import feature_fn  # noqa: PLC0415

    _, name = feature_fn(args.features)
    with MapStore(args.output) as store:
        if args.replace:
            store.clear()
        state = load_state(store)
        for label, scans in located:
            merge_run(state, scans, label, "gps", params)
        version = save_state(store, state, keep_scans=not args.no_scans)
        store.set_meta("source", f"{args.data} runs {args.runs}")
        store.set_meta("features", name)
        store.set_meta("vehicle_profile", profile.name)
        n = store.count()
    print(f"{args.output}: {n} landmarks, version {version}")
    return 0


def merge(args: argparse.Namespace, localize: Localize | None = None,
          extract: Extract | None = None) -> int:
    """``natnav map merge`` (``localize``: how to locate a run by the localizer;
    ``extract``: its features)."""
    from services.mapper.merge import load_state, merge_run, save_state  # noqa: PLC0415

    progress = _progress()
    params = _build_params(args)
    reports = []
    with MapStore(args.map) as store:
        state = load_state(store)
        if args.other is not None:
            with MapStore(args.other, readonly=True) as other:
                runs = other.runs()
                if not runs:
                    raise BadFileError("this map keeps no runs to merge (built before map "
                                       "schema 2 or with --no-scans)", where=str(args.other))
                for r in runs:
                    blob = other.run_scans(r.run_id)
                    if blob is None:
                        raise BadFileError(f"run {r.run_id} ({r.name}) was stored without its "
                                           "scans (--no-scans): it cannot be merged",
                                           where=str(args.other))
                    from services.mapper.merge import scans_from_bytes  # noqa: PLC0415

                    # its scans are in the other map's frame: merging re-aligns them
                    reports.append(merge_run(state, scans_from_bytes(blob), r.name, r.source,
                                             params))
        else:
            base = state.landmarks.take(state.landmarks.status == CONFIRMED)
            if args.poses == "localized" and len(base) == 0:
                raise UsageError("--poses localized needs a map with landmarks to localize on")
            for label, scans in _located(args, [args.run], progress, localize, base, extract):
                reports.append(merge_run(state, scans, label, args.poses, params))
        save_state(store, state, keep_scans=not args.no_scans)
        out = _merge_report(reports, store)
    if args.json:
        print(json.dumps(out))
    else:
        for r in out["runs"]:
            print(f"{args.map}: merged {r['name']} ({r['source']}): offset "
                  f"{r['offset_m'][0]:+.3f} {r['offset_m'][1]:+.3f} m "
                  f"(std {r['offset_std_m'][0]:.3f} {r['offset_std_m'][1]:.3f}, "
                  f"{r['align_pairs']} pairs{'' if r['aligned'] else ', NOT aligned'}), "
                  f"{r['matched']} matched, {r['added']} new")
        print(f"{args.map}: {out['landmarks']} landmarks, version {out['version']}")
    return 0


def info(store: MapStore) -> dict[str, Any]:
    """``natnav map info``'s JSON: the original keys (landmarks, version, bounds_m, meta)
    and schema, by_kind, by_exist, provisional, runs."""
    lms = store.all()
    by_kind: dict[str, int] = {}
    for k in sorted(set(lms.kind.tolist())):
        by_kind[KIND_NAMES.get(int(k), f"kind_{k}")] = int((lms.kind == k).sum())
    by_exist: dict[str, int] = {}
    left = np.ones(len(lms), dtype=bool)
    for lo, label in EXIST_BINS:
        m = left & (lms.exist_prob >= lo)
        by_exist[label] = int(m.sum())
        left &= ~m
    kind_exist = {KIND_NAMES.get(int(k), f"kind_{k}"): {
        label: int(((lms.kind == k) & (lms.exist_prob >= lo) & (lms.exist_prob < hi)).sum())
        for (lo, label), hi in zip(EXIST_BINS, (2.0, 0.9, 0.5), strict=True)}
        for k in sorted(set(lms.kind.tolist()))}
    return {
        "landmarks": store.count(), "version": store.version, "bounds_m": store.bounds(),
        "meta": store.meta(), "schema": store.schema, "by_kind": by_kind, "by_exist": by_exist,
        "by_kind_exist": kind_exist, "provisional": store.count(provisional=True),
        "runs": [{"run_id": r.run_id, "name": r.name, "source": r.source,
                  "added_version": r.added_version,
                  "offset_m": [round(float(v), 4) for v in r.offset_m],
                  "matched": r.matched, "added": r.added} for r in store.runs()],
    }


def _table(d: dict[str, Any]) -> str:
    lines = [f"schema {d['schema']}, version {d['version']}: {d['landmarks']} landmarks "
             f"(+{d['provisional']} provisional), bounds {d['bounds_m']}", "",
             f"{'kind':<12} {'total':>6} " + " ".join(f"{lb:>8}" for _, lb in EXIST_BINS)]
    for kind, n in d["by_kind"].items():
        row = d["by_kind_exist"][kind]
        lines.append(f"{kind:<12} {n:>6} " + " ".join(f"{row[lb]:>8}" for _, lb in EXIST_BINS))
    lines.append(f"{'all':<12} {d['landmarks']:>6} "
                 + " ".join(f"{d['by_exist'][lb]:>8}" for _, lb in EXIST_BINS))
    if d["runs"]:
        lines += ["", "runs:"]
        lines += [f"  {r['run_id']:>3}  v{r['added_version']:<4} {r['source']:<9} "
                  f"offset {r['offset_m'][0]:+.3f} {r['offset_m'][1]:+.3f} m  "
                  f"{r['matched']} matched, {r['added']} new  {r['name']}" for r in d["runs"]]
    return "\n".join(lines)


def view_bias(args: argparse.Namespace, extract: Extract | None = None) -> int:
    """``natnav map view-bias``: each model of :data:`services.mapper.viewbias.MODELS`
    fitted on one run and tested on the others."""
    from services.mapper import viewbias  # noqa: PLC0415
    from services.mapper.merge import map_from_posed_runs  # noqa: PLC0415

    if len(set(args.runs)) < 2:
        raise UsageError(f"--runs needs two runs or more, got {args.runs}")
    if args.min_per_run < 1:
        raise UsageError(f"--min-per-run must be >= 1, got {args.min_per_run}")
    params = _build_params(args)
    progress = _progress()
    located = _located(args, list(dict.fromkeys(args.runs)), progress, extract=extract)
    runs = [scans for _, scans in located]
    lms = map_from_posed_runs(runs, params)
    seen = viewbias.sightings(runs, lms, params.cluster_radius_m)
    try:
        models = {name: viewbias.cross_run(seen, terms, args.min_per_run)
                  for name, terms in viewbias.MODELS.items()}
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    base = models["centre only"].mse_m2
    rows: list[dict[str, Any]] = [
        {"model": name, "terms": list(m.terms),
         "cross_run_rms_m": round(float(np.sqrt(m.mse_m2)), 4),
         "cross_run_mse_vs_centre": round(m.mse_m2 / base, 3),
         "per_run": [{k: round(v, 5) for k, v in c.items()} for c in m.coef]}
        for name, m in models.items()]
    out: dict[str, Any] = {"runs": list(dict.fromkeys(args.runs)), "landmarks": len(lms),
                           "sightings": len(seen),
                           "landmarks_tested": models["centre only"].landmarks, "models": rows}
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"runs {out['runs']}: {out['landmarks']} landmarks, {out['sightings']} sightings; "
          f"{out['landmarks_tested']} landmarks seen >= {args.min_per_run} times in every run")
    print(f"{'model':<16} {'cross-run RMS':>13} {'MSE / centre':>12}  fitted per run")
    for m in rows:
        per = "; ".join(", ".join(f"{k} {v:+.4f}" for k, v in c.items()) or "-"
                        for c in m["per_run"])
        print(f"{m['model']:<16} {m['cross_run_rms_m'] * 100:>10.1f} cm "
              f"{m['cross_run_mse_vs_centre']:>12.2f}  {per}")
    return 0


def run(argv: list[str], localize: Localize | None = None,
        extract: Extract | None = None) -> int:
    """``natnav map`` with an optional way to localize a run (``merge --poses
    localized``) and to extract its features; returns the exit code."""
    args = _parser().parse_args(argv)
    if args.cmd == "build":
        return _build(args, extract)
    if args.cmd == "merge":
        return merge(args, localize, extract)
    if args.cmd == "view-bias":
        return view_bias(args, extract)
    with MapStore(args.map, readonly=True) as store:
        if args.cmd == "info":
            d = info(store)
            print(_table(d) if args.table else json.dumps(d))
            return 0
        got = store.query_radius(args.x, args.y, args.radius)
        if args.json:
            print(json.dumps({"version": store.version, "ids": got.ids.tolist(),
                              "xy_m": got.xy_m.round(4).tolist(),
                              "sightings": got.sightings.tolist(),
                              "kind": got.kind.tolist(),
                              "exist_prob": got.exist_prob.round(4).tolist()}))
        else:
            for i, p, s, k, e in zip(got.ids, got.xy_m, got.sightings, got.kind, got.exist_prob,
                                     strict=True):
                print(f"{i:8d}  {p[0]:9.3f} {p[1]:9.3f}  seen {s}  "
                      f"{KIND_NAMES.get(int(k), k)}  exist {e:.2f}")
    return 0


@entry_point("map")
def cli(argv: list[str]) -> int:
    """Entry point of ``natnav map``; returns the exit code."""
    return run(argv)


__all__ = ["PROVISIONAL", "cli", "info", "merge", "run", "view_bias"]
