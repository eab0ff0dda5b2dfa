"""The live real-data run next to the offline one (issue [3/8]): ``natnav demo --dataset``
against ``natnav eval acfr`` on the same runs, scored by the one scorer.

Runs ``natnav demo --dataset DIR --map-run M --run R`` (hw_sim's dataset source, every
service a process over Zenoh, at real time or ``--clock scaled:N``), then localises the
same span of run R offline (``natnav eval acfr``'s path: the logged values, the same
extractor service with its persistence, the eval's localizer config) twice: in the
demo's own map (the same map: the live path's only difference is then the gateway, the
transport and the stamps), and in the map ``natnav eval acfr`` builds itself. Prints one
table (or one JSON object).

    python bench/live_offline.py [--clock scaled:4] [--duration S] [--json]

The issue's bounds (tests/test_live_offline.py checks them): live RMS and peak within 15 %
of offline in the same map, NEES within 2x.
"""

from __future__ import annotations

import _boot  # noqa: F401  (bench/_boot.py: one BLAS thread, the checkout first on sys.path)

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from navdata.acfr import load_run
from protocol.paths import DATA_DIR
from protocol.vehicle import default_geometry
from services.demo.run import Demo, DemoOptions
from services.evaluation.pipeline import for_mapping, run_features
from services.mapper.build import BuildParams
from services.mapper.store import MapStore
from services.mapper.survey import map_from_runs
from services.scoring.replay import ExtractorChoice
from tests import live_offline as lo

#: Metrics of the table: (demo result key, offline score key, label, scale, unit).
ROWS = (("rms_pos_m", "rms_pos_m", "RMS position", 100.0, "cm"),
        ("peak_pos_m", "max_pos_m", "peak position", 100.0, "cm"),
        ("rms_heading_deg", "rms_heading_deg", "RMS heading", 1.0, "deg"),
        ("peak_heading_deg", "max_heading_deg", "peak heading", 1.0, "deg"),
        ("nees_mean", "nees_mean", "mean NEES", 1.0, ""),
        ("matched_per_scan", "matched_per_scan", "matched / scan", 1.0, ""))


def main(argv: list[str] | None = None) -> int:
    """Run the comparison; prints a table, or one JSON object with ``--json``."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DATA_DIR, help="dataset folder")
    ap.add_argument("--map-run", type=int, default=1)
    ap.add_argument("--run", type=int, default=2)
    ap.add_argument("--clock", default="realtime", help="realtime (default) or scaled:N")
    ap.add_argument("--duration", type=float, default=None, metavar="S",
                    help="cut each run to its first S seconds (default: whole runs)")
    ap.add_argument("--out", type=Path, default=None, help="demo output folder (default: temp)")
    ap.add_argument("--json", action="store_true", help="one JSON object on stdout")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="natnav-live-offline-") as tmp:
        out = args.out or Path(tmp)
        t0 = time.monotonic()
        live = Demo(DemoOptions(dataset=str(args.data), map_run=args.map_run, run=args.run,
                                out=out, clock=args.clock, duration_s=args.duration,
                                figures=False), log=sys.stderr).run()
        wall_s = time.monotonic() - t0
        with MapStore(Path(live["map"]["path"]), readonly=True) as store:
            demo_map = store.all()
    until = None if args.duration is None else int(args.duration * 1e9)
    target = load_run(args.data, args.run)
    same_map = lo.scored(lo.localize_offline(target, demo_map.to_view(), until)).values
    mrun = load_run(args.data, args.map_run)
    if until is not None:
        mrun = lo.truncate(mrun, until)
    feats = for_mapping(run_features(mrun, ExtractorChoice("css", persistence=True)))
    eval_map = map_from_runs([(mrun, feats)], default_geometry(), BuildParams())
    own_map = lo.scored(lo.localize_offline(target, eval_map.to_view(), until)).values
    lost = float((live.get("status_s") or {}).get("lost", 0.0))
    summary: dict[str, Any] = {
        "clock": args.clock, "map_run": args.map_run, "run": args.run,
        "duration_s": args.duration, "demo_wall_s": round(wall_s, 1),
        "map_landmarks": {"live": len(demo_map), "eval": len(eval_map)},
        "lost_s": {"live": lost, "offline_same_map": same_map["lost_s"],
                   "offline_eval_map": own_map["lost_s"]},
        "live": {k: live.get(k) for k, *_ in ROWS},
        "offline_same_map": {k: same_map.get(o) for k, o, *_ in ROWS},
        "offline_eval_map": {k: own_map.get(o) for k, o, *_ in ROWS},
    }
    rel = {k: (summary["live"][k] - summary["offline_same_map"][k])
           / summary["offline_same_map"][k] for k in ("rms_pos_m", "peak_pos_m")}
    nees = summary["live"]["nees_mean"] / summary["offline_same_map"]["nees_mean"]
    summary["live_vs_offline"] = {"rms_rel": rel["rms_pos_m"], "peak_rel": rel["peak_pos_m"],
                                  "nees_ratio": nees,
                                  "within_bounds": all(abs(v) <= 0.15 for v in rel.values())
                                  and 0.5 <= nees <= 2.0}
    if args.json:
        print(json.dumps(summary))
        return 0
    span = "whole runs" if args.duration is None else f"first {args.duration:g} s"
    print(f"ACFR map run {args.map_run} -> run {args.run}, {span}, live clock {args.clock} "
          f"(natnav demo took {wall_s:.0f} s)")
    print(f"{'':16} {'live (demo)':>12} {'offline, same map':>18} {'offline, eval map':>18}")
    for key, _, label, scale, unit in ROWS:
        vals = [summary[c][key] for c in ("live", "offline_same_map", "offline_eval_map")]
        cells = [f"{v * scale:.2f} {unit}".strip() if isinstance(v, float) else "n/a"
                 for v in vals]
        print(f"{label:16} {cells[0]:>12} {cells[1]:>18} {cells[2]:>18}")
    ml = summary["map_landmarks"]
    print(f"{'map landmarks':16} {ml['live']:>12} {ml['live']:>18} {ml['eval']:>18}")
    ls = summary["lost_s"]
    print(f"{'time lost':16} {ls['live']:>10.0f} s {ls['offline_same_map']:>16.0f} s "
          f"{ls['offline_eval_map']:>16.0f} s")
    lv = summary["live_vs_offline"]
    print(f"live vs offline (same map): RMS {lv['rms_rel']:+.1%}, peak {lv['peak_rel']:+.1%}, "
          f"NEES x{lv['nees_ratio']:.2f}: "
          + ("within the issue's bounds" if lv["within_bounds"] else "NOT within the bounds"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
