"""SLAM over kilometres: the loop table and the per-scan cost table (docs/slam.md).

Runs ``natnav eval slam``'s loop (services.evaluation.slam) on simulated parks
(hw_sim.park: trunks and poles, odometry with scale/gain/bias errors (the park's own, and
the real vehicle's as ``natnav calibrate`` measured them: ``--odometry``), detection noise
that grows with the trunk and moves with the view, misses, occlusion, clutter, GPS with
gaps) and prints, per park: route length, trunks, landmarks, final error after the loop
closes, RMS / max against the truth and against the GPS (after the rigid alignment),
share within 2 sigma, and the per-scan CPU time of the localizer (mean, p99, max; one
thread: BLAS and the solver are single-threaded). ``--json`` prints one object.

Asserted here (not in a timed unit test): mean < 10 ms and p99 < 50 ms per scan on
every park (the target of issue [8/8]); exit status 1 when a target fails.

    python bench/slam.py                    # 2 km loop, and the 4 km / 2 laps park
    python bench/slam.py --parks 2:1 --seeds 1 --json
"""

from __future__ import annotations

import _boot  # noqa: F401  (bench/_boot.py: one BLAS thread, the checkout first on sys.path)

import argparse
import json
import math
import sys

import numpy as np

from hw_sim.park import ParkParams, generate, odometry_errors
from navdata.slamcsv import SlamData
from services.evaluation.slam import SlamOptions, run, start_of, summary
from services.localizer.types import LocalizerConfig

MEAN_MS = 10.0
P99_MS = 50.0


def gps_own_rms_m(data: SlamData) -> float:
    """RMS of the simulated GPS itself against the truth (m): the floor under every
    ``gps_rms_m`` (noise, bias, multipath outliers)."""
    t = data.truth_stamp_ns.astype(float)
    tg = data.gps_stamp_ns.astype(float)
    ok = (tg >= t[0]) & (tg <= t[-1])
    ex = data.gps_xy_m[ok, 0] - np.interp(tg[ok], t, data.truth_pose[:, 0])
    ey = data.gps_xy_m[ok, 1] - np.interp(tg[ok], t, data.truth_pose[:, 1])
    return float(np.sqrt(np.mean(ex * ex + ey * ey)))


def one(km: float, laps: int, seed: int, backend: str, odometry: str
        ) -> dict[str, float | int | str]:
    errors = {} if odometry == "park" else odometry_errors(odometry)
    park = generate(ParkParams(seed=seed, loop_length_m=1000.0 * km / laps, laps=laps,
                               **errors))
    pose0, cov0, _ = start_of(park.data.meta)
    opt = SlamOptions(config=LocalizerConfig(initial_pose=pose0, initial_cov=cov0),
                      backend=backend, start_in_truth_frame=True)
    res = run(park.data, opt)
    s = summary(park.data, opt, res)
    t = s["truth"]
    cal = s.get("odometry_calibration") or {}
    return {
        "park": f"{km:g} km / {laps} lap(s), seed {seed}", "odometry": odometry,
        "backend": backend,
        "route_m": round(park.route_length_m), "trunks": len(park.trees_xy_m),
        "scans": int(s["scans"]), "detections": int(s["detections"]),
        "landmarks": int(s["landmarks"]), "loop_closures": int(s.get("loop_closures", 0)),
        "final_m": round(t["final_pos_m"], 3), "truth_rms_m": round(t["rms_pos_m"], 3),
        "truth_max_m": round(t["max_pos_m"], 3),
        "truth_within_2sigma": round(t["within_2sigma_xy"], 3),
        "truth_nees_pos": round(t["mean_nees_pos"], 2),
        "gps_rms_m": round(s["rms_pos_m"], 3), "gps_p95_m": round(s["p95_pos_m"], 3),
        "gps_max_m": round(s["max_pos_m"], 3),
        "gps_within_2sigma": round(s["within_2sigma_xy"], 3),
        "gps_own_rms_m": round(gps_own_rms_m(park.data), 3),
        "scan_ms_mean": round(s["scan_cpu_ms_mean"], 2),
        "scan_ms_p99": round(s["scan_cpu_ms_p99"], 2),
        "scan_ms_max": round(s["scan_cpu_ms_max"], 2),
        "scan_wall_ms_mean": round(s["scan_wall_ms_mean"], 2),
        "speed_scale": round(float(cal.get("speed_scale", math.nan)), 4),
        "steer_gain": round(float(cal.get("steer_gain", math.nan)), 4),
        "steer_bias_deg": round(math.degrees(float(cal.get("steer_bias_rad", math.nan))), 3),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--parks", nargs="+", default=["2:1", "4:2"],
                    help="KM:LAPS of each park (default: 2 km in one lap, 4 km in two)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3],
                    help="park seeds (each park is run with each; the worst is reported)")
    ap.add_argument("--backend", default="isam2", choices=("isam2", "ekf"))
    ap.add_argument("--odometry", nargs="+", default=["park", "acfr_carpark_2001"],
                    help="odometry errors: park (ParkParams' own: 1 %% scale, 2 %% steering "
                    "gain, 0.3 deg bias) and/or a sensor block of hw_sim/sensors (the "
                    "calibrated real vehicle: acfr_carpark_2001); default both")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    rows = []
    for spec in args.parks:
        km, laps = spec.split(":")
        for odometry in args.odometry:
            for seed in args.seeds:
                rows.append(one(float(km), int(laps), seed, args.backend, odometry))
                print(f"done {spec} {odometry} seed {seed}: {rows[-1]}", file=sys.stderr,
                      flush=True)
    failed = [r["park"] for r in rows
              if not (float(r["scan_ms_mean"]) < MEAN_MS and float(r["scan_ms_p99"]) < P99_MS)]
    if args.json:
        print(json.dumps({"parks": rows, "cost_targets_ms": {"mean": MEAN_MS, "p99": P99_MS},
                          "cost_failed": failed}))
    else:
        keys = list(rows[0])
        print("| " + " | ".join(keys) + " |")
        print("|" + "---|" * len(keys))
        for r in rows:
            print("| " + " | ".join(str(r[k]) for k in keys) + " |")
        print(f"cost target (mean < {MEAN_MS} ms, p99 < {P99_MS} ms per scan): "
              + ("met" if not failed else f"FAILED on {failed}"))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
