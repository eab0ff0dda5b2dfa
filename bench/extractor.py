"""CSS extractor benchmark: scans per second (synthetic and real) of the compiled kernel
and of the numpy reference, the time of every stage, and the real-data repeatability.

    python bench/extractor.py [--json] [--repeats R] [--stages-only] [--sweep]

Keys of the JSON object (``--json``):
- ``scans_per_s``: ``extract`` (default implementation: the compiled kernel when built)
  on a typical synthetic 361-beam, 0.5 deg car-park scan (six parked 4.5 x 1.8 m cars
  and two poles, 1 cm range noise), one process, one BLAS thread, best of R batches, by
  CPU time (``scans_per_s_wall``: by wall time). Target 6000.
- ``scans_per_s_real``: the same over all 975 scans of ACFR run 1. Target 10000.
- ``scans_per_s_numpy``, ``scans_per_s_real_numpy``: the numpy reference path.
- ``stages_us_real``, ``stages_us_synth``: microseconds per scan of every stage of the
  compiled path (segment, resample, convolve, curvature, extrema, track, refine, poles:
  inside the kernel, as differences of runs stopped after each stage; wrap: building the
  points in Python; persistence: ``PersistenceTracker.update``); ``stages_us_real_numpy``
  the same stages of the numpy path (each stage function timed over all scans).
- ``oracle_speedup``: time of the independent ``tests/css_oracle.py`` (closed-form
  convolutions on a 1 cm grid: slow by design) over the numpy core, 3 scans, corner
  refinement off (the oracle has none).
- ``repeatability``: share of run-1 landmarks (corners and poles, k-of-n persistent)
  re-observed within 0.30 m on a pass >= 20 s later (see docs/extractor.md), default
  parameters; ``repeatability_corners`` the same for corners only; ``*_normalised``
  with sigma in the paper's normalised path length.
- ``peak_kib_per_scan``: peak Python allocation while extracting one scan (tracemalloc).

``--stages-only`` prints only the stage tables (short: for ``valgrind --tool=callgrind``).
``--sweep`` prints instead the table of docs/extractor.md comparing sigma in metres of
arc length with the paper's normalised path length on run 1 (and the defaults on run 2);
``--sweep-choices [LABEL ...]`` the sweep of min sigma|kappa|, the segment-break rule and
the k-of-n persistence on runs 1-2 (repeatability and localization both ways, the live
service's persistence); with ``--suite [--duration S] [--scenarios NAME ...]`` the same
settings on the scenario suite of ``natnav bench suite`` (worst scenario).
"""

from __future__ import annotations

import _boot  # bench/_boot.py: one BLAS thread, the checkout first on sys.path

import argparse
import json
import math
import sys
import time
import tracemalloc
from collections.abc import Callable
from typing import Any

import numpy as np

from navdata.acfr import load_run
from protocol.paths import DATA_DIR
from services.extractor import (
    NORMALISED_DEFAULTS,
    CssParams,
    PersistenceTracker,
    compiled,
    core,
    css,
    extract,
)
from services.extractor.evaluate import posed_scans, run_repeatability
from services.extractor.segment import check_scan, segment_scan
from services.extractor.synth import car_park, lms_angles, raycast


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


def _best_s(fn: Callable[[], object], repeats: int) -> float:
    """Best CPU time (s) of ``repeats`` calls of ``fn``."""
    return min(_timed(fn) for _ in range(max(1, repeats)))


def stages_compiled(scans: list[np.ndarray], a: np.ndarray, p: CssParams, repeats: int) -> dict[str, float]:
    """us per scan of every stage of the compiled path (see the module docstring)."""
    chk = [check_scan(r, a) for r in scans]
    n = len(chk)
    out: dict[str, float] = {}
    prev = 0.0
    for k, name in enumerate(compiled.KERNEL_STAGES, start=1):
        pk = compiled._pack(p, stop_after=0 if k == len(compiled.KERNEL_STAGES) else k)
        t = _best_s(lambda pk=pk: [compiled.run_kernel(r, aa, pk) for r, aa in chk], repeats) / n * 1e6
        out[name] = round(max(t - prev, 0.0), 2)
        prev = max(prev, t)
    full = _best_s(lambda: [extract(r, a, p) for r in scans], repeats) / n * 1e6
    out["wrap"] = round(max(full - prev, 0.0), 2)
    pts = [extract(r, a, p).points for r in scans]

    def persist() -> None:
        tracker = PersistenceTracker(p)
        for q in pts:
            tracker.update(q)

    out["persistence"] = round(_best_s(persist, repeats) / n * 1e6, 2)
    out["total"] = round(full + out["persistence"], 2)
    return out


def stages_numpy(scans: list[np.ndarray], a: np.ndarray, p: CssParams, repeats: int) -> dict[str, float]:
    """us per scan of every stage of the numpy reference path, each stage function timed
    over all scans (inputs from the previous stage)."""
    n = len(scans)
    out: dict[str, float] = {}

    def timed(name: str, fn: Callable[[], list[Any]]) -> list[Any]:
        res: list[list[Any]] = []
        out[name] = round(_best_s(lambda: res.append(fn()), repeats) / n * 1e6, 2)
        return res[-1]

    chk = [check_scan(r, a) for r in scans]
    segs = timed("segment", lambda: [segment_scan(r, aa, p) for r, aa in chk])
    cls = [core.classify(sg, p) for sg in segs]
    rss = timed("resample", lambda: [css.resample(sg.x_m, sg.y_m, sg.step_m, sg.starts, sg.ends, c, p)
                                     if c.size else None for sg, (c, _) in zip(segs, cls, strict=True)])
    rss = [rs if rs is not None and rs.n.size else None for rs in rss]
    der = timed("convolve", lambda: [css.derivatives(rs, p) if rs is not None else None for rs in rss])
    kap = timed("curvature", lambda: [np.abs(css.curvature(*d)) if d is not None else None for d in der])
    ext = timed("extrema", lambda: [css.extrema_mask(k, rs, p, css.sigma_arc(rs, p)) if k is not None else None
                                    for k, rs in zip(kap, rss, strict=True)])

    def strong(k: np.ndarray, rs: css.Resampled) -> np.ndarray:
        return np.asarray(k * css.sigma_arc(rs, p) >= p.min_kappa_sigma)

    trk = timed("track", lambda: [css.track(e, k, strong(k, rs), rs.sseg, p, rs.sigma_samples) if e is not None else []
                                  for e, k, rs in zip(ext, kap, rss, strict=True)])
    timed("refine", lambda: [core._localise(sg, rs, k, t, p) if t else []
                             for sg, rs, k, t in zip(segs, rss, kap, trk, strict=True)])
    timed("poles", lambda: [core.small_points(r, aa, sg, sm.tolist(), p) if sm.size else []
                            for (r, aa), sg, (_, sm) in zip(chk, segs, cls, strict=True)])
    pts = [extract(r, a, p, impl="numpy").points for r in scans]

    def persist() -> None:
        tracker = PersistenceTracker(p)
        for q in pts:
            tracker.update(q)

    out["persistence"] = round(_best_s(persist, repeats) / n * 1e6, 2)
    out["total"] = round(_best_s(lambda: [extract(r, a, p, impl="numpy") for r in scans], repeats) / n * 1e6
                         + out["persistence"], 2)
    return out


def measure(repeats: int, stages_only: bool = False) -> dict[str, Any]:
    p = CssParams()
    scans, a = synthetic_scans()
    run = posed_scans(load_run(DATA_DIR, 1))
    real = [run.ranges_m[k] for k in range(run.t_s.size)]
    if stages_only:
        return {
            "stages_us_real": stages_compiled(real, run.angles_rad, p, repeats),
            "stages_us_synth": stages_compiled(scans, a, p, repeats),
            "stages_us_real_numpy": stages_numpy(real, run.angles_rad, p, repeats),
        }

    def batch(impl: core.Impl, rs: list[np.ndarray], ang: np.ndarray, times: int) -> Callable[[], int]:
        def run_batch() -> int:
            for _ in range(times):
                for r in rs:
                    extract(r, ang, p, impl=impl)
            return times * len(rs)

        return run_batch

    sys.path.insert(0, str(_boot.REPO_ROOT / "tests"))
    from css_oracle import extract_oracle

    p_no_refine = p.with_(refine_corners=False)
    t_oracle = _timed(lambda: [extract_oracle(r, a, p_no_refine) for r in scans[:3]])
    t_core = _best_s(lambda: [extract(r, a, p_no_refine, impl="numpy") for r in scans[:3]], repeats)

    tracemalloc.start()
    extract(scans[0], a, p)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()

    rep = run_repeatability(run, p)
    rep_c = run_repeatability(run, p, kinds=("corner",))
    rep_n = run_repeatability(run, NORMALISED_DEFAULTS)
    rep_nc = run_repeatability(run, NORMALISED_DEFAULTS, kinds=("corner",))
    return {
        "scans_per_s": round(_best_rate(batch("auto", scans, a, 10), repeats), 1),
        "scans_per_s_real": round(_best_rate(batch("auto", real, run.angles_rad, 1), repeats), 1),
        "scans_per_s_wall": round(_best_rate(batch("auto", scans, a, 10), repeats, time.perf_counter), 1),
        "scans_per_s_numpy": round(_best_rate(batch("numpy", scans, a, 3), repeats), 1),
        "scans_per_s_real_numpy": round(_best_rate(batch("numpy", real, run.angles_rad, 1), repeats), 1),
        "compiled": compiled.available(),
        "stages_us_real": stages_compiled(real, run.angles_rad, p, repeats),
        "stages_us_synth": stages_compiled(scans, a, p, repeats),
        "stages_us_real_numpy": stages_numpy(real, run.angles_rad, p, repeats),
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


#: the settings of ``--sweep-choices``: (label, changes to the defaults)
CHOICE_SWEEP: list[tuple[str, dict[str, Any]]] = [
    ("defaults", {}),
    *[(f"min_kappa_sigma {k}", {"min_kappa_sigma": k}) for k in (0.15, 0.20, 0.25, 0.30, 0.50)],
    *[(f"seg_abs_m {a} seg_rel {r}", {"seg_abs_m": a, "seg_rel": r})
      for a, r in ((0.15, 0.03), (0.50, 0.03), (0.30, 0.0), (0.30, 0.06))],
    ("max_gap_beams 1", {"max_gap_beams": 1}),
    *[(f"persist {k} of {n}", {"persist_k": k, "persist_n": n})
      for k, n in ((1, 1), (2, 2), (2, 3), (2, 4), (3, 3), (3, 4), (3, 5))],
    *[(f"corner_fit_split_p {a:g}", {"corner_fit_split_p": a}) for a in (0.0, 1e-4, 0.05)],
    *[(f"corner_fit_noise_m {s:g}", {"corner_fit_noise_m": s}) for s in (0.005, 0.02)],
]


def localization(map_run: Any, target: Any, p: CssParams) -> dict[str, Any]:
    """``natnav eval acfr``'s pipeline with its own defaults (the deployed localizer and
    eval's lost-match ratio, ``BuildParams()``, the ute's profile) and the extractor
    SERVICE at parameters ``p`` (its persistence and odometry motion, as live): map from
    ``map_run``, localise ``target``."""
    from protocol.vehicle import load_profile
    from services.evaluation.cli import _parser, localizer_config
    from services.evaluation.pipeline import for_mapping, localize_run, run_features, score_run
    from services.mapper.build import BuildParams
    from services.mapper.survey import map_from_runs
    from services.scoring.metrics import score
    from services.scoring.replay import ExtractorChoice

    args = _parser().parse_args(["acfr"])
    geom = load_profile(args.vehicle_profile).geometry
    cfg = localizer_config(args, "css", geom)
    ex = ExtractorChoice("css", persistence=True, params=p)
    lms = map_from_runs([(map_run, for_mapping(run_features(map_run, ex)))], geom, BuildParams())
    done = localize_run(target, lms.to_view(), run_features(target, ex), cfg)
    res = score_run(done, score(done.record))
    res["map_landmarks"] = len(lms)
    return res


def sweep_choices(labels: list[str] | None = None) -> None:
    """The measured choices of docs/extractor.md: min sigma|kappa|, the segment-break rule
    and k-of-n persistence, each on ACFR runs 1 and 2: repeatability (corners and all)
    and localization both ways (map from one run, localise the other), with the live
    service's persistence. Prints a markdown table; the worst of the two splits counts."""
    runs = {n: load_run(DATA_DIR, n) for n in (1, 2)}
    posed = {n: posed_scans(r) for n, r in runs.items()}
    print("| setting | rep. all r1 / r2 | rep. corners r1 / r2 (re-obs.) | loc 2 on 1: RMS / max m | loc 1 on 2: RMS / max m | worst max m |")
    print("|---|---|---|---|---|---|")
    for label, changes in CHOICE_SWEEP:
        if labels and label not in labels:
            continue
        p = CssParams().with_(**changes)
        ra = {n: run_repeatability(posed[n], p) for n in runs}
        rc = {n: run_repeatability(posed[n], p, kinds=("corner",)) for n in runs}
        l21 = localization(runs[1], runs[2], p)
        l12 = localization(runs[2], runs[1], p)
        worst = max(float(l21["max_pos_m"]), float(l12["max_pos_m"]))
        print(f"| {label} | {ra[1].value:.3f} / {ra[2].value:.3f} "
              f"| {rc[1].value:.3f} / {rc[2].value:.3f} ({rc[1].n_reobservable}, {rc[2].n_reobservable}) "
              f"| {l21['rms_pos_m']:.3f} / {l21['max_pos_m']:.3f} | {l12['rms_pos_m']:.3f} / {l12['max_pos_m']:.3f} "
              f"| {worst:.3f} |", flush=True)


def sweep_choices_suite(labels: list[str] | None = None, duration_s: float | None = None,
                        scenarios: list[str] | None = None) -> None:
    """The same settings on the scenario suite (``natnav bench suite``: map from a mapping
    run with ground truth, localise a second run in the changed world, the live
    extractor's persistence): per setting the worst scenario's peak and RMS, the worst
    peak while landmarks are in view, the mean landmarks matched per scan, and how many
    scenarios miss a threshold of the suite. Prints a markdown table."""
    from hw_sim.scenario import load_scenario
    from hw_sim.sim import vehicle_geometry
    from protocol.vehicle import load_profile
    from services.scoring.replay import ExtractorChoice
    from services.suite.core import SUITE, run_scenario

    names = list(scenarios or SUITE)
    print(f"suite: {len(names)} scenarios" + (f", first {duration_s:g} s" if duration_s else ""), file=sys.stderr)
    print("| setting | worst peak cm (scenario) | median peak cm | worst peak in view cm | median peak in view cm "
          "| median RMS cm | matched/scan (mean) | scenarios missing a threshold |")
    print("|---|---|---|---|---|---|---|---|")
    for label, changes in CHOICE_SWEEP:
        if labels and label not in labels:
            continue
        p = CssParams().with_(**changes)
        rows = []
        for name in names:
            sc = load_scenario(name)
            geom = vehicle_geometry(load_profile(sc.profile), sc.encoder_wheel)
            rows.append(run_scenario(name, duration_s, extractor=ExtractorChoice(
                "css", persistence=True, params=p, geometry=geom)))
        peak = max(rows, key=lambda r: r.values["max_pos_m"])
        view = [r.values["max_pos_in_view_m"] for r in rows if math.isfinite(r.values["max_pos_in_view_m"])]

        def med(key: str, rows: list[Any] = rows) -> float:
            return float(np.median([r.values[key] for r in rows])) * 100

        matched = float(np.mean([r.values["matched_per_scan"] for r in rows]))
        misses = sum(bool(r.misses) for r in rows)
        print(f"| {label} | {peak.values['max_pos_m'] * 100:.1f} ({peak.name}) | {med('max_pos_m'):.1f} "
              f"| {max(view, default=math.nan) * 100:.1f} | {float(np.median(view)) * 100 if view else math.nan:.1f} "
              f"| {med('rms_pos_m'):.1f} | {matched:.2f} | {misses} of {len(rows)} |", flush=True)
        for r in rows:
            print(f"  {label} | {r.name}: peak {r.values['max_pos_m'] * 100:.1f} cm, in view "
                  f"{r.values['max_pos_in_view_m'] * 100:.1f} cm, matched {r.values['matched_per_scan']:.2f}, "
                  f"misses {', '.join(r.misses) or '-'}", file=sys.stderr, flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--repeats", type=int, default=5, help="timed batches (best is kept)")
    ap.add_argument("--sweep", action="store_true", help="print the sigma-unit comparison table")
    ap.add_argument("--stages-only", action="store_true", help="only the stage tables (for callgrind)")
    ap.add_argument("--suite", action="store_true",
                    help="with --sweep-choices: on the scenario suite (natnav bench suite) instead of ACFR")
    ap.add_argument("--duration", type=float, default=None, metavar="S",
                    help="with --suite: cut every scenario's runs to their first S seconds")
    ap.add_argument("--scenarios", nargs="+", default=None, metavar="NAME",
                    help="with --suite: these scenarios (default: the whole suite)")
    ap.add_argument("--sweep-choices", nargs="*", metavar="LABEL", default=None,
                    help="print the sweep of min sigma|kappa|, segment breaks and persistence on runs 1-2 "
                         "(optionally only the settings with these labels)")
    args = ap.parse_args(argv)
    if args.sweep:
        sweep()
        return 0
    if args.sweep_choices is not None:
        if args.suite:
            sweep_choices_suite(args.sweep_choices or None, args.duration, args.scenarios)
        else:
            sweep_choices(args.sweep_choices or None)
        return 0
    res = measure(max(1, args.repeats), args.stages_only)
    if args.json:
        print(json.dumps(res))
        return 0
    tables = {k: v for k, v in res.items() if isinstance(v, dict)}
    width = max(len(k) for k in res)
    print(f"{'metric':<{width}}  value")
    for k, v in res.items():
        if k not in tables:
            print(f"{k:<{width}}  {v}")
    if tables:
        names = list(next(iter(tables.values())))
        print(f"\n{'stage (us per scan)':<20}" + "".join(f"{k:>22}" for k in tables))
        for name in names:
            print(f"{name:<20}" + "".join(f"{t.get(name, float('nan')):>22.2f}" for t in tables.values()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
