"""Benchmarks of the localizer and the map store; prints numbers (``--json``: one object).

- ``ekf_step_us``: one prediction plus one landmark update of the 3-state EKF
  (:class:`services.localizer.filters.MapFilter`: association against 20 candidate
  landmarks, Joseph-form update), median per step.
- ``slam_update_ms``: one EKF-SLAM update of one observation of a state landmark
  (partitioned H, in-place rank-2 BLAS update of P) with 10, 100 and 500 landmarks
  in the state; median. ``slam_joint_update_ms`` the same joint update for 5 matched
  observations (only ``_joint_update``, fixed innovation).
- ``slam_scan_ms``: one whole scan through ``SlamFilter.correct`` with 10, 100 and 500
  state landmarks: association of 7 observations (5 of state landmarks 5-25 m ahead,
  2 of nothing known) against every state landmark in range, the joint update, and
  landmark management (visibility bookkeeping, 2 new tentative landmarks per scan, the
  tentative list expiring after 3 s of 5 Hz scans); median over 100 consecutive scans.
- ``replay_scan_ms``: the offline replay loop (:mod:`services.scoring.replay`) over
  the first 10 s of the simulated paper trial, per scan: CSS features of the scan plus
  the localizer's odometry steps and update (map from the world's landmarks);
  ``score_ms``: the one scorer on that run record (every metric).
- ``map_query_ms_1e6``: a 30 m radius query (R*Tree box, exact circle) on an SQLite
  map of 10^6 landmarks spread over 10 km x 10 km, median over random centres.

BLAS is limited to one thread (set before numpy loads) as on the shared target.
"""

from __future__ import annotations

import _boot  # noqa: F401  (bench/_boot.py: one BLAS thread, the checkout first on sys.path)

import argparse
import json
import math
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from protocol.vehicle import default_geometry
from services.localizer.ekf import gate_threshold, observe
from services.localizer.filters import MapFilter, MatchParams
from services.localizer.mapview import MapIndex, MapView
from services.localizer.model import ObservationNoise, ProcessNoise
from services.localizer.slam import SlamFilter, SlamParams
from services.mapper.store import Landmarks, MapStore

R = ObservationNoise(0.05, math.radians(0.5)).r()


def bench_ekf_step(n: int = 3000) -> float:
    rng = np.random.default_rng(0)
    lms = np.column_stack([rng.uniform(2, 28, 20), rng.uniform(-14, 14, 20)])
    index = MapIndex(MapView.from_arrays(lms))
    mp = MatchParams(gate=gate_threshold(0.99))
    f = MapFilter(np.zeros(3), np.diag([0.01, 0.01, 1e-4]))
    noise = ProcessNoise()
    geom = default_geometry()
    z, _ = observe(np.zeros(3), lms[3])
    zz = z[None]
    RR = R[None]
    times = []
    for _ in range(n):
        f.reset(np.zeros(3), np.diag([0.01, 0.01, 1e-4]))
        t0 = time.perf_counter()
        f.predict(2.0, 0.05, 0.025, geom, noise.q(2.0, 0.025))
        f.correct(0, zz, RR, index, mp)
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e6


def slam_filter(n_lm: int) -> tuple[SlamFilter, np.ndarray]:
    rng = np.random.default_rng(1)
    f = SlamFilter(np.zeros(3), np.diag([0.01, 0.01, 1e-4]),
                   params=SlamParams(max_landmarks=n_lm + 10))
    lms = np.column_stack([rng.uniform(-200, 200, n_lm), rng.uniform(-200, 200, n_lm)])
    for lm in lms:
        d = lm - f.x[:2]
        f._augment(np.array([math.hypot(*d), math.atan2(d[1], d[0])]), R)
    return f, lms


def bench_slam_update(n_lm: int, n_obs: int, reps: int) -> float:
    f, lms = slam_filter(n_lm)
    times = []
    for _ in range(reps):
        ys, hs, rs, cols = [], [], [], []
        for j in range(n_obs):
            col = (7 * j) % n_lm
            zp, Hv = observe(f.x[:3], f.x[3 + 2 * col: 5 + 2 * col])
            ys.append(np.array([0.01, 0.001]))
            hs.append(Hv)
            rs.append(R)
            cols.append(col)
        t0 = time.perf_counter()
        f._joint_update(ys, hs, rs, cols)
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e3


def bench_slam_scan(n_lm: int, reps: int = 100, n_seen: int = 5, n_new: int = 2) -> float:
    """Median ms of ``SlamFilter.correct`` for one scan (see the module docstring)."""
    rng = np.random.default_rng(3)
    near = np.column_stack([rng.uniform(5.0, 25.0, n_seen), rng.uniform(-8.0, 8.0, n_seen)])
    far = np.column_stack([rng.uniform(-200, 200, n_lm - n_seen), rng.uniform(-200, 200, n_lm - n_seen)])
    params = SlamParams(max_landmarks=n_lm + 10)
    f = SlamFilter(np.zeros(3), np.diag([0.01, 0.01, 1e-4]), params=params)
    for lm in np.vstack([near, far]):
        d = lm - f.x[:2]
        f._augment(np.array([math.hypot(*d), math.atan2(d[1], d[0])]), R)
    f._meta.hits[:] = [params.keep_sightings] * n_lm  # established: never pruned here
    index = MapIndex(MapView.from_arrays(np.zeros((0, 2))))
    mp = MatchParams(gate=gate_threshold(0.99))
    RR = np.repeat(R[None], n_seen + n_new, axis=0)
    times = []
    for k in range(reps):
        xv = f.x[:3]
        lxy = f.x[3:].reshape(-1, 2)[:n_seen]
        d = lxy - xv[:2]
        seen = np.column_stack([np.hypot(d[:, 0], d[:, 1]), np.arctan2(d[:, 1], d[:, 0]) - xv[2]])
        new = np.column_stack([rng.uniform(5.0, 15.0, n_new), rng.uniform(-1.0, 1.0, n_new)])
        z = np.vstack([seen + rng.normal(0.0, [0.01, 0.001], seen.shape), new])
        t0 = time.perf_counter()
        f.correct(k * 200_000_000, z, RR, index, mp)
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e3


def bench_map_query(n: int = 1_000_000, side_m: float = 10_000.0, radius_m: float = 30.0,
                    queries: int = 300) -> tuple[float, float, float]:
    """(median query ms, mean landmarks returned, build s)."""
    rng = np.random.default_rng(2)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "map.sqlite"
        t0 = time.perf_counter()
        with MapStore(path) as store:
            step = 200_000
            for i in range(0, n, step):
                m = min(step, n - i)
                xy = rng.uniform(0.0, side_m, (m, 2))
                store.upsert(Landmarks.make(xy, ids=np.arange(i + 1, i + m + 1)))
        build_s = time.perf_counter() - t0
        times, counts = [], []
        with MapStore(path, readonly=True) as store:
            for _ in range(queries):
                cx, cy = rng.uniform(100.0, side_m - 100.0, 2)
                t1 = time.perf_counter()
                got = store.query_radius(float(cx), float(cy), radius_m)
                times.append(time.perf_counter() - t1)
                counts.append(len(got))
    return statistics.median(times) * 1e3, float(np.mean(counts)), build_s


def bench_replay(duration_s: float = 10.0) -> tuple[float, float]:
    """(ms per scan of the offline replay, ms of scoring its record)."""
    from dataclasses import replace

    from hw_sim.scenario import load_scenario
    from hw_sim.sim import simulate
    from services.localizer.core import Localizer, LocalizerConfig
    from services.scoring.metrics import Truth, score
    from services.scoring.replay import ExtractorChoice, RunInputs, extract_features, replay

    sc = load_scenario()
    run = simulate(replace(sc, duration_s=duration_s))
    view = MapView.from_arrays(np.vstack([sc.world.corners_xy(), sc.world.point_landmarks_xy()]))
    x0 = run.odom_pose[0]
    cfg = LocalizerConfig(initial_pose=(float(x0[0]), float(x0[1]), float(x0[2])),
                          reorder_window_s=0.0)
    inputs = RunInputs.from_sim(run)
    t0 = time.perf_counter()
    feats = extract_features(inputs, ExtractorChoice().make())
    rec = replay(inputs, Localizer(cfg, map_view=view), feats,
                 truth=Truth.from_poses(run.gps_t_ns, run.gps_true))
    t1 = time.perf_counter()
    score(rec)
    t2 = time.perf_counter()
    return 1e3 * (t1 - t0) / max(inputs.scans, 1), 1e3 * (t2 - t1)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--quick", action="store_true", help="10^5 landmarks map (smoke run)")
    args = ap.parse_args(argv)
    out: dict[str, object] = {}
    out["ekf_step_us"] = round(bench_ekf_step(), 2)
    out["slam_update_ms"] = {str(n): round(bench_slam_update(n, 1, 200), 4) for n in (10, 100, 500)}
    out["slam_joint_update_ms"] = {str(n): round(bench_slam_update(n, 5, 100), 4) for n in (10, 100, 500)}
    out["slam_scan_ms"] = {str(n): round(bench_slam_scan(n), 4) for n in (10, 100, 500)}
    replay_ms, score_ms = bench_replay()
    out["replay_scan_ms"] = round(replay_ms, 3)
    out["score_ms"] = round(score_ms, 2)
    n_map = 100_000 if args.quick else 1_000_000
    q_ms, q_n, build_s = bench_map_query(n_map, side_m=10_000.0 * math.sqrt(n_map / 1e6))
    out["map_query_ms_1e6" if not args.quick else "map_query_ms_1e5"] = round(q_ms, 4)
    out["map_query_mean_hits"] = round(q_n, 1)
    out["map_build_s"] = round(build_s, 1)
    if args.json:
        print(json.dumps(out))
    else:
        for k, v in out.items():
            print(f"{k:22s} {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
