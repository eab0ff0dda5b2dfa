"""CSS extractor benchmark: scans per second (synthetic and real), the speed-up over the
reference implementation, and the real-data repeatability.

    python bench/extractor.py [--json] [--repeats R]

Keys of the JSON object (``--json``):
- ``scans_per_s``: ``extract`` on a typical synthetic 361-beam, 0.5 deg car-park scan
  (six parked 4.5 x 1.8 m cars and two poles, 1 cm range noise), one process, one
  BLAS thread, best of R batches, by CPU time (``scans_per_s_wall``: by wall time).
  Floor 2000, aim 5000.
- ``scans_per_s_real``: the same over all 975 scans of ACFR run 1.
- ``oracle_speedup``: time of ``tests/css_oracle.py`` over time of the core, same scans,
  same parameters (corner refinement off, as the oracle has none).
- ``repeatability``: share of run-1 landmarks (corners and poles, k-of-n persistent)
  re-observed within 0.30 m on a pass >= 20 s later (see docs/extractor.md), default
  parameters; ``repeatability_corners`` the same for corners only; ``*_normalised``
  with sigma in the paper's normalised path length.
- ``peak_kib_per_scan``: peak Python allocation while extracting one scan (tracemalloc).

``--sweep`` prints instead the table of docs/extractor.md comparing sigma in metres of
arc length with the paper's normalised path length on run 1 (and the defaults on run 2).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy: one process, one thread

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import tracemalloc  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]
sys.path.insert(0, str(_HERE.parent))

from navdata.acfr import load_run  # noqa: E402
from protocol.paths import DATA_DIR  # noqa: E402
from services.extractor import NORMALISED_DEFAULTS, CssParams, extract  # noqa: E402
from services.extractor.evaluate import posed_scans, run_repeatability  # noqa: E402
from services.extractor.synth import car_park, lms_angles, raycast  # noqa: E402


def _best_rate(fn: Callable[[], int], repeats: int, clock: Callable[[], float] = time.process_time) -> float:
    """Items per second of ``fn`` (which returns how many items it did), best batch.

    The default clock is this process's CPU time: the machine is shared, and wall time
    would also count the time other processes hold the cores."""
    best = 0.0
    for _ in range(repeats):
        t0 = clock()
        n = fn()
        dt = clock() - t0
        if dt > 0:
            best = max(best, n / dt)
    return best


def synthetic_scans(n: int = 20) -> tuple[list[np.ndarray], np.ndarray]:
    a = lms_angles(0.5)
    rng = np.random.default_rng(0)
    scans = [
        raycast(car_park(seed=i), (0.0, rng.uniform(-0.5, 0.5), rng.uniform(-0.2, 0.2)), a, range_noise_m=0.01, rng=rng)
        for i in range(n)
    ]
    return scans, a


def measure(repeats: int) -> dict[str, Any]:
    p = CssParams()
    scans, a = synthetic_scans()

    def synth_batch() -> int:
        for _ in range(10):
            for r in scans:
                extract(r, a, p)
        return 10 * len(scans)

    run = posed_scans(load_run(DATA_DIR, 1))

    def real_batch() -> int:
        for k in range(run.t_s.size):
            extract(run.ranges_m[k], run.angles_rad, p)
        return int(run.t_s.size)

    sys.path.insert(0, str(_HERE.parent / "tests"))
    from css_oracle import extract_oracle

    p_no_refine = p.with_(refine_corners=False)
    t_oracle = min(_timed(lambda: [extract_oracle(r, a, p_no_refine) for r in scans]) for _ in range(2))
    t_core = min(_timed(lambda: [extract(r, a, p_no_refine) for r in scans]) for _ in range(repeats))

    tracemalloc.start()
    extract(scans[0], a, p)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()

    rep = run_repeatability(run, p)
    rep_c = run_repeatability(run, p, kinds=("corner",))
    rep_n = run_repeatability(run, NORMALISED_DEFAULTS)
    rep_nc = run_repeatability(run, NORMALISED_DEFAULTS, kinds=("corner",))
    return {
        "scans_per_s": round(_best_rate(synth_batch, repeats), 1),
        "scans_per_s_real": round(_best_rate(real_batch, repeats), 1),
        "scans_per_s_wall": round(_best_rate(synth_batch, repeats, time.perf_counter), 1),
        "oracle_speedup": round(t_oracle / t_core, 2),
        "repeatability": round(rep.value, 4),
        "repeatability_corners": round(rep_c.value, 4),
        "repeatability_normalised": round(rep_n.value, 4),
        "repeatability_corners_normalised": round(rep_nc.value, 4),
        "reobservable": rep.n_reobservable,
        "reobservable_corners": rep_c.n_reobservable,
        "reobservable_corners_normalised": rep_nc.n_reobservable,
        "peak_kib_per_scan": round(peak / 1024.0, 1),
        "sigma_unit": p.sigma_unit,
    }


def _timed(fn: Callable[[], object]) -> float:
    t0 = time.process_time()
    fn()
    return time.process_time() - t0


def sweep() -> None:
    """Repeatability of both sigma units over end margin x min sigma|kappa| (run 1)."""
    print("| unit | end margin | min sigma|kappa| | corner repeatability | re-observable | observations | all landmarks |")
    print("|---|---|---|---|---|---|---|")
    run = posed_scans(load_run(DATA_DIR, 1))
    for em in (1.0, 2.0):
        for k in (0.3, 0.4):
            for name, p in (("arc_m", CssParams()), ("normalised", NORMALISED_DEFAULTS)):
                q = p.with_(end_margin_sigma=em, min_kappa_sigma=k)
                rc = run_repeatability(run, q, kinds=("corner",))
                ra = run_repeatability(run, q)
                print(f"| {name} | {em} | {k} | {rc.value:.3f} | {rc.n_reobservable} | {rc.n_observations} | {ra.value:.3f} |")
    run2 = posed_scans(load_run(DATA_DIR, 2))
    for name, p in (("arc_m", CssParams()), ("normalised", NORMALISED_DEFAULTS)):
        rc = run_repeatability(run2, p, kinds=("corner",))
        ra = run_repeatability(run2, p)
        print(f"run 2 {name}: corners {rc.value:.3f} ({rc.n_reobservable} re-observable), all {ra.value:.3f}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--repeats", type=int, default=5, help="timed batches (best is kept)")
    ap.add_argument("--sweep", action="store_true", help="print the sigma-unit comparison table")
    args = ap.parse_args(argv)
    if args.sweep:
        sweep()
        return 0
    res = measure(max(1, args.repeats))
    if args.json:
        print(json.dumps(res))
        return 0
    width = max(len(k) for k in res)
    print(f"{'metric':<{width}}  value")
    for k, v in res.items():
        print(f"{k:<{width}}  {v}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
