"""Synthetic trials for filter tests and benchmarks (pure: a function of its inputs).

The truth is integrated with the filter's own motion model (Eq. 2, controls held
between samples), the odometry is the true control plus white noise drawn from the
filter's ``Q``, and each scan observes the landmarks in range and field of view with
noise drawn from ``R``. A filter that is implemented correctly is then consistent
(NEES / NIS chi-square), which is what the Monte Carlo tests check.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from protocol.kinematics import laser_euler_step
from protocol.vehicle import VehicleGeometry
from services.localizer.ekf import observe_many
from services.localizer.model import ObservationNoise, ProcessNoise

DriveFn = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]
NS_PER_S = 1_000_000_000


@dataclass(frozen=True)
class SyntheticTrial:
    """A trial of odometry and range/bearing scans with its truth.

    Attributes:
        odom_t_ns: (K,) odometry stamps; speed_mps: (K,) measured rear-axle speed;
        steer_rad: (K,) measured steering; truth_odom: (K, 3) true pose at odom_t_ns.
        scan_t_ns: (S,) scan stamps; truth_scan: (S, 3) true pose at scan_t_ns.
        obs_range_m, obs_bearing_rad, obs_landmark: per scan, (M_s,) arrays.
        landmarks_xy: (N, 2) true landmarks.
    """

    odom_t_ns: np.ndarray
    speed_mps: np.ndarray
    steer_rad: np.ndarray
    truth_odom: np.ndarray
    scan_t_ns: np.ndarray
    truth_scan: np.ndarray
    obs_range_m: list[np.ndarray]
    obs_bearing_rad: list[np.ndarray]
    obs_landmark: list[np.ndarray]
    landmarks_xy: np.ndarray


def make_trial(
    rng: np.random.Generator,
    landmarks_xy: np.ndarray,
    drive: DriveFn,
    duration_s: float,
    x0: np.ndarray,
    geom: VehicleGeometry,
    process_noise: ProcessNoise,
    obs_noise: ObservationNoise,
    odom_rate_hz: float = 40.0,
    scan_rate_hz: float = 5.0,
    max_range_m: float = 30.0,
    half_fov_rad: float = math.pi / 2,
    scan_offset_s: float = 0.0123,
) -> SyntheticTrial:
    """Simulate a trial.

    Args:
        rng: random generator; landmarks_xy: (N, 2); drive: ``t_s (K,) -> (v (K,),
        steer (K,))`` true rear-axle speed and steering; duration_s; x0: (3,) start pose;
        geom; process_noise / obs_noise: the noise drawn (and later assumed by the filter).
        odom_rate_hz, scan_rate_hz: sample rates; scans are offset by ``scan_offset_s``
        so they fall between odometry samples.
    """
    odom_t = np.arange(0.0, duration_s, 1.0 / odom_rate_hz)
    scan_t = np.arange(scan_offset_s, duration_s, 1.0 / scan_rate_hz)
    v_true, g_true = drive(odom_t)
    dt_odom = 1.0 / odom_rate_hz
    v_meas = np.empty_like(v_true)
    g_meas = np.empty_like(g_true)
    for k in range(len(odom_t)):
        Q = process_noise.q(float(v_true[k]), dt_odom)
        v_meas[k] = v_true[k] + rng.normal(0.0, math.sqrt(Q[0, 0]))
        g_meas[k] = g_true[k] + rng.normal(0.0, math.sqrt(Q[1, 1]))
    # truth over the union of event times, controls held from the last odometry sample
    ev = np.concatenate([odom_t, scan_t])
    kind = np.concatenate([np.zeros(len(odom_t), int), np.ones(len(scan_t), int)])
    order = np.lexsort((kind, ev))
    x = np.asarray(x0, dtype=float).copy()
    t_prev = 0.0
    u = (0.0, 0.0)
    truth_odom = np.zeros((len(odom_t), 3))
    truth_scan = np.zeros((len(scan_t), 3))
    io = isc = 0
    for j in order:
        t = float(ev[j])
        if t > t_prev:
            x = laser_euler_step(x, u[0], u[1], t - t_prev, geom)
            t_prev = t
        if kind[j] == 0:
            truth_odom[io] = x
            u = (float(v_true[io]), float(g_true[io]))
            io += 1
        else:
            truth_scan[isc] = x
            isc += 1
    sr = obs_noise.range_std_m
    sb = obs_noise.bearing_std_rad
    rr, bb, ll = [], [], []
    for k in range(len(scan_t)):
        z, _ = observe_many(truth_scan[k], landmarks_xy)
        vis = np.flatnonzero((z[:, 0] <= max_range_m) & (np.abs(z[:, 1]) <= half_fov_rad)
                             & (z[:, 0] > 0.5))
        rr.append(z[vis, 0] + rng.normal(0.0, sr, len(vis)))
        bb.append(z[vis, 1] + rng.normal(0.0, sb, len(vis)))
        ll.append(vis)
    return SyntheticTrial(
        np.round(odom_t * NS_PER_S).astype(np.int64), v_meas, g_meas, truth_odom,
        np.round(scan_t * NS_PER_S).astype(np.int64), truth_scan, rr, bb, ll,
        np.asarray(landmarks_xy, dtype=float),
    )
