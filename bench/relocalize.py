"""Benchmark of global relocalization: time to relocalize and wrong acceptances.

For each case (ACFR map of run 1 -> run 2 and map of run 2 -> run 1; every shipped
hw_sim scenario: map of its mapping run -> its localization run) it draws random
starts (a random time of the run, a random pose anywhere in the map's bounding box
and any heading, not trusted) and replays odometry and CSS landmarks only (no GPS, no
set-pose) until the localizer reports ``tracking`` (services/evaluation/relocalize.py
says exactly what is measured). Prints one row per case:

- ``drive_s_p50 / p90 / max``: seconds of driving until ``tracking`` (target <= 5 s);
- ``within_5s``: starts relocalized within 5 s of driving;
- ``wrong``: starts whose ``tracking`` poses in the 10 s after acceptance were more than
  1 m off the truth (target 0);
- ``worst_m``: the largest error of a ``tracking`` pose in those 10 s, any start;
- ``out_of_reach``: starts whose first 5 s of driving show fewer than 3 distinct
  landmarks (what the extractor reported): the 5 s target cannot be met from them;
  ``within_5s_in_reach``: starts in reach relocalized within 5 s;
- ``closest_wrong_margin``: the largest margin a wrong place ever had in a search
  (the bound is ``reloc_margin_inliers``, 1.5); ``closest_wrong_llr``: the same for the
  bank's test (``--set bank=true``; bound ``reloc_bank_llr_bound``).

``--json``: one object ``{"cases": [...], "total": {...}}``. ``--starts N`` per case
(default 100), ``--cases acfr12,acfr21,paper_trial,...`` (default all), ``--seed``,
``--bank`` (the hypothesis bank on).
BLAS is limited to one thread (set before numpy loads) as on the shared target.
"""

from __future__ import annotations

import _boot  # noqa: F401  (bench/_boot.py: one BLAS thread, the checkout first on sys.path)

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from hw_sim.scenario import SCENARIOS_DIR
from protocol.paths import DATA_DIR
from protocol.vehicle import VehicleProfile, add_vehicle_profile_argument, load_profile
from services.evaluation.relocalize import (
    Case,
    StartResult,
    acfr_case,
    random_starts,
    run_start,
    sim_case,
    summarize,
)
from services.localizer.relocalize import RelocParams

ACFR_CASES = {"acfr12": (1, 2), "acfr21": (2, 1)}


def all_case_names() -> list[str]:
    return [*ACFR_CASES, *sorted(p.stem for p in SCENARIOS_DIR.glob("*.toml"))]


def make_case(name: str, data_dir: Path, profile: VehicleProfile | None = None) -> Case:
    if name in ACFR_CASES:
        return acfr_case(data_dir, *ACFR_CASES[name], profile=profile)
    return sim_case(name)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--starts", type=int, default=100, help="random starts per case")
    ap.add_argument("--cases", default=",".join(all_case_names()),
                    help=f"comma-separated (default all: {','.join(all_case_names())})")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--data", type=Path, default=DATA_DIR, help="ACFR data folder")
    ap.add_argument("--json", action="store_true", help="one JSON object on stdout")
    ap.add_argument("--bank", action="store_true",
                    help="with the hypothesis bank (reloc_bank = true; off by default)")
    add_vehicle_profile_argument(ap)  # the ACFR cases' (a calibrated one's offsets)
    args = ap.parse_args(argv)
    params = RelocParams(bank=True) if args.bank else None
    profile = load_profile(args.vehicle_profile)
    rows = []
    everything: list[StartResult] = []
    for name in [c for c in args.cases.split(",") if c]:
        t = time.monotonic()
        case = make_case(name, args.data, profile)
        rng = np.random.default_rng(args.seed)
        results = [run_start(case, int(t0), rng, params=params)
                   for t0 in random_starts(case, args.starts, rng)]
        everything += results
        row = summarize(case.name, results).to_json()
        row["elapsed_s"] = round(time.monotonic() - t, 1)
        rows.append(row)
        if not args.json:
            print(_line(row), flush=True)
        else:
            print(f"bench/relocalize.py: {_line(row)}", file=sys.stderr, flush=True)
    total = summarize("total", everything).to_json()
    if args.json:
        print(json.dumps({"cases": rows, "total": total}))
    else:
        print(_line(total))
    return 0


def _line(r: dict[str, object]) -> str:
    def f(v: object) -> str:
        return "n/a" if v is None else f"{v:.1f}" if isinstance(v, float) else str(v)

    worst = r["worst_m"]
    return (f"{r['name']:<28} starts {r['starts']:>3}  relocalized {r['relocalized']:>3}  "
            f"drive s p50 {f(r['drive_s_p50'])} p90 {f(r['drive_s_p90'])} max "
            f"{f(r['drive_s_max'])}  within 5 s {r['within_5s']:>3}  wrong {r['wrong']}  "
            f"worst {('n/a' if worst is None else f'{worst:.2f} m')}  "
            f"verify failed {r['verify_failed']}  out of reach {r['out_of_reach']}  "
            f"within 5 s in reach {r['within_5s_in_reach']}/{int(r['starts']) - int(r['out_of_reach'])}  "
            f"closest wrong margin {f(r['closest_wrong_margin'])} llr {f(r['closest_wrong_llr'])}")


if __name__ == "__main__":
    sys.exit(main())

