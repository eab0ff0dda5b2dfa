"""Filter consistency: Monte Carlo NEES and NIS on the simulated trial (>= 50 runs).

The drive and the landmarks (car corners, poles) are hw_sim's paper trial; odometry
and observation noise are drawn from the filter's own Q and R (see
services/localizer/synthetic.py), so a correct filter is chi-square consistent.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import chi2

from hw_sim.scenario import load_scenario
from protocol.pose2d import wrap_angle
from protocol.vehicle import load_profile
from services.localizer.core import (
    LandmarksInput,
    Localizer,
    LocalizerConfig,
    OdometryInput,
    PoseEstimate,
)
from services.localizer.mapview import MapView
from services.localizer.model import ObservationNoise, ProcessNoise
from services.localizer.synthetic import SyntheticTrial, make_trial
from services.scoring.replay import ExtractorChoice, RunInputs, extract_features, replay_steps

UTE = load_profile("acfr_ute").geometry


RUNS = 50
DURATION_S = 20.0
PROCESS = ProcessNoise(speed_std_mps=0.05, speed_scale_std=0.0, steer_std_rad=math.radians(1.0))
OBS = ObservationNoise(range_std_m=0.05, bearing_std_rad=math.radians(0.5))
P0_DIAG = (0.05**2, 0.05**2, math.radians(1.0) ** 2)


@pytest.fixture(scope="module")
def world() -> tuple[object, np.ndarray]:
    sc = load_scenario()
    lms = np.vstack([sc.world.corners_xy()[::4], sc.world.point_landmarks_xy()])
    return sc, lms


def run_once(seed: int, sc: object, lms: np.ndarray) -> tuple[list[float], list[float]]:
    """One Monte Carlo run: (NEES at each scan, NIS of each update)."""
    rng = np.random.default_rng(seed)
    x0_true = np.array(sc.start_laser_pose, dtype=float)  # type: ignore[attr-defined]
    trial: SyntheticTrial = make_trial(
        rng, lms, sc.drive.inputs_at, DURATION_S, x0_true, UTE, PROCESS, OBS,  # type: ignore[attr-defined]
    )
    x0 = x0_true + rng.normal(0.0, np.sqrt(P0_DIAG))
    cfg = LocalizerConfig(process_noise=PROCESS, observation_noise=OBS, gate_probability=0.9999,
                          initial_pose=tuple(x0), initial_cov=P0_DIAG, reorder_window_s=0.0)
    loc = Localizer(cfg, map_view=MapView.from_arrays(lms))
    events = [(int(t), 0, k) for k, t in enumerate(trial.odom_t_ns)]
    events += [(int(t), 1, k) for k, t in enumerate(trial.scan_t_ns)]
    nees: list[float] = []
    nis: list[float] = []
    for t, kind, k in sorted(events):
        if kind == 0:
            loc.handle(t, "odometry", OdometryInput(t, float(trial.speed_mps[k]),
                                                    float(trial.steer_rad[k]), False))
            continue
        out: list[PoseEstimate] = loc.handle(
            t, "landmarks", LandmarksInput(t, trial.obs_range_m[k], trial.obs_bearing_rad[k]))
        e = out[-1]
        err = e.pose - trial.truth_scan[k]
        err[2] = wrap_angle(float(err[2]))
        nees.append(float(err @ np.linalg.solve(e.cov, err)))
        nis.extend(e.nis)
    return nees, nis


def test_monte_carlo_nees_and_nis(world: tuple[object, np.ndarray]) -> None:
    sc, lms = world
    all_nees = []
    all_nis: list[float] = []
    for seed in range(RUNS):
        nees, nis = run_once(seed, sc, lms)
        all_nees.append(nees)
        all_nis.extend(nis)
    A = np.array(all_nees)  # (runs, scans)
    # per scan, the mean NEES over the runs must be in the 95 % interval of chi2(3 N)/N
    lo, hi = chi2.ppf([0.025, 0.975], 3 * RUNS) / RUNS
    per_scan = A.mean(axis=0)
    inside = float(np.mean((per_scan >= lo) & (per_scan <= hi)))
    assert inside >= 0.90, f"only {inside:.2%} of scans consistent (mean NEES {per_scan.mean():.2f})"
    assert lo <= per_scan.mean() <= hi
    # NIS (2 dof): the innovations of a consistent filter are white, so the mean of all
    # K of them lies in the 95 % interval of chi2(2 K) / K (about +-0.6 % for K ~ 6e4)
    k = len(all_nis)
    nis_lo, nis_hi = chi2.ppf([0.025, 0.975], 2 * k) / k
    assert nis_lo <= float(np.mean(all_nis)) <= nis_hi, (np.mean(all_nis), nis_lo, nis_hi, k)


def test_overconfident_filter_fails_the_nees_check(world: tuple[object, np.ndarray]) -> None:
    """The check can fail: a filter assuming 10x less odometry noise is inconsistent."""
    sc, lms = world
    rng = np.random.default_rng(99)
    x0 = np.array(sc.start_laser_pose, dtype=float)  # type: ignore[attr-defined]
    trial = make_trial(rng, lms, sc.drive.inputs_at, DURATION_S, x0, UTE,  # type: ignore[attr-defined]
                       ProcessNoise(0.5, 0.0, math.radians(10.0)), OBS)
    cfg = LocalizerConfig(process_noise=PROCESS, observation_noise=OBS, gate_probability=0.9999,
                          initial_pose=tuple(x0), initial_cov=P0_DIAG, reorder_window_s=0.0)
    loc = Localizer(cfg, map_view=MapView.from_arrays(lms))
    events = sorted([(int(t), 0, k) for k, t in enumerate(trial.odom_t_ns)]
                    + [(int(t), 1, k) for k, t in enumerate(trial.scan_t_ns)])
    nees = []
    for t, kind, k in events:
        if kind == 0:
            loc.handle(t, "odometry", OdometryInput(t, float(trial.speed_mps[k]),
                                                    float(trial.steer_rad[k]), False))
        else:
            e = loc.handle(t, "landmarks", LandmarksInput(t, trial.obs_range_m[k],
                                                          trial.obs_bearing_rad[k]))[-1]
            err = e.pose - trial.truth_scan[k]
            err[2] = wrap_angle(float(err[2]))
            nees.append(float(err @ np.linalg.solve(e.cov, err)))
    assert np.mean(nees) > chi2.ppf(0.975, 3 * len(nees)) / len(nees)


HW_RUNS = 16
HW_DURATION_S = 15.0


def test_monte_carlo_on_full_hw_sim_runs() -> None:
    """Realism check on hw_sim's offline runs (ray-cast laser, CSS extractor, encoder
    and LVDT models with bias): with the default process noise reduced to the
    simulator's level and R = (5 cm, 0.5 deg), the mean NEES over 16 seeds is inside
    the chi2(3N)/N 95 % interval. The NIS is below 2 (0.4 when written): CSS points
    scatter less than R but not white (viewpoint effects), and a smaller R makes the
    NEES blow up, so R stays conservative."""
    import dataclasses

    # The sensor models this process noise matches: the format's own small white noise
    # (EncoderSpec(), SteeringSpec() and the old laser), not the calibrated ACFR block the
    # default scenario now uses (its steering gain and nonlinearity are biases a filter
    # with white noise of this size cannot be consistent with; the suite measures that).
    from hw_sim.scenario import EncoderSpec, SteeringSpec
    from hw_sim.sim import simulate

    sc0 = load_scenario()
    sc0 = dataclasses.replace(
        sc0, encoder=EncoderSpec(slip_std=0.002), steering=SteeringSpec(bias_rad=0.002),
        laser=dataclasses.replace(sc0.laser, range_noise_m=0.01, dropout_prob=0.005,
                                  mixed_pixel_prob=0.3))
    lms = np.vstack([sc0.world.corners_xy(), sc0.world.point_landmarks_xy()])
    view = MapView.from_arrays(lms, np.tile(np.eye(2) * 1e-6, (len(lms), 1, 1)))
    pn = ProcessNoise(0.02, 0.01, math.radians(0.5))
    on = ObservationNoise(0.05, math.radians(0.5))
    nees_runs, nis_all = [], []
    for seed in range(HW_RUNS):
        run = simulate(dataclasses.replace(sc0, seed=seed, duration_s=HW_DURATION_S))
        x0 = run.odom_pose[0]
        cfg = LocalizerConfig(process_noise=pn, observation_noise=on,
                              initial_pose=(float(x0[0]), float(x0[1]), float(x0[2])),
                              initial_cov=P0_DIAG, reorder_window_s=0.0)
        loc = Localizer(cfg, map_view=view)
        nees = []
        inputs = RunInputs.from_sim(run)
        for step in replay_steps(inputs, loc, extract_features(inputs, ExtractorChoice().make())):
            k, e = step.index, step.estimates[-1]
            err = e.pose - run.scan_pose[k]
            err[2] = wrap_angle(float(err[2]))
            nees.append(float(err @ np.linalg.solve(e.cov, err)))
            nis_all.extend(e.nis)
        nees_runs.append(nees)
    mean_nees = float(np.mean(nees_runs))
    lo, hi = chi2.ppf([0.025, 0.975], 3 * HW_RUNS) / HW_RUNS
    assert lo <= mean_nees <= hi, (mean_nees, lo, hi)
    assert 0.1 <= float(np.mean(nis_all)) <= 2.0
