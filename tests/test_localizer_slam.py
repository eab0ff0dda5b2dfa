"""EKF-SLAM: partitioned updates equal the dense EKF, landmark management, and SLAM on
the simulated figure-eight trial with no prior map."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hw_sim.scenario import SCENARIOS_DIR, load_scenario
from hw_sim.sim import Run, simulate
from protocol.vehicle import load_profile
from services.localizer.core import Localizer, LocalizerConfig
from services.localizer.ekf import gate_threshold, observe, update
from services.localizer.filters import MatchParams
from services.localizer.mapview import MapIndex, MapView
from services.localizer.model import ObservationNoise, ProcessNoise
from services.localizer.slam import SlamFilter, SlamParams
from services.scoring.replay import ExtractorChoice, RunInputs, extract_features, replay_steps

UTE = load_profile("acfr_ute").geometry


R2 = np.diag([0.05**2, math.radians(0.5) ** 2])


def seeded_filter(n: int, seed: int = 0) -> tuple[SlamFilter, np.ndarray]:
    """A filter with n landmarks augmented from exact observations at the origin."""
    rng = np.random.default_rng(seed)
    f = SlamFilter(np.zeros(3), np.diag([0.04, 0.04, 0.003]),
                   params=SlamParams(confirm_sightings=1, max_landmarks=n))
    lms = np.column_stack([rng.uniform(3, 25, n), rng.uniform(-15, 15, n)])
    for lm in lms:
        z, _ = observe(np.zeros(3), lm)
        f._augment(z, R2)
    return f, lms


def test_augmentation_covariance_by_hand() -> None:
    f = SlamFilter(np.zeros(3), np.diag([0.01, 0.02, 0.001]))
    f._augment(np.array([10.0, 0.0]), R2)  # straight ahead at 10 m
    assert f.n_landmarks == 1
    np.testing.assert_allclose(f.x[3:], [10.0, 0.0])
    # Gv = [[1, 0, 0], [0, 1, 10]], Gz = [[1, 0], [0, 10]]
    np.testing.assert_allclose(f.P[3:, 3:], [[0.01 + R2[0, 0], 0.0],
                                             [0.0, 0.02 + 100 * 0.001 + 100 * R2[1, 1]]])
    np.testing.assert_allclose(f.P[3:, :3], [[0.01, 0, 0], [0, 0.02, 0.01]])


def test_partitioned_update_equals_dense_ekf() -> None:
    f, lms = seeded_filter(6)
    f.predict(2.0, 0.1, 0.5, UTE, np.diag([0.01, 1e-3]))
    x, P = f.x.copy(), f.P.copy()
    # two observations of state landmarks 1 and 4, made from a slightly different pose
    true_pose = f.x[:3] + np.array([0.05, -0.03, 0.01])
    rows = []
    for j in (1, 4):
        z_true, _ = observe(true_pose, lms[j] + 0.01)
        zp, Hv = observe(f.x[:3], f.x[3 + 2 * j: 5 + 2 * j])
        y = z_true - zp
        rows.append((j, y, Hv))
    nis = f._joint_update([r[1] for r in rows], [r[2] for r in rows], [R2, R2],
                          [r[0] for r in rows])
    # dense reference: full H (4, n), Joseph update
    n = x.shape[0]
    H = np.zeros((4, n))
    y = np.zeros(4)
    for k, (j, yk, Hv) in enumerate(rows):
        H[2 * k: 2 * k + 2, :3] = Hv
        H[2 * k: 2 * k + 2, 3 + 2 * j: 5 + 2 * j] = -Hv[:, :2]
        y[2 * k: 2 * k + 2] = yk
    ref = update(x, P, y, H, np.kron(np.eye(2), R2))
    np.testing.assert_allclose(f.x, ref.x, atol=1e-10)
    np.testing.assert_allclose(f.P, ref.P, atol=1e-10)
    assert len(nis) == 2 and all(q >= 0 for q in nis)


def test_prediction_touches_only_vehicle_rows() -> None:
    f, _ = seeded_filter(5)
    before = f.P[3:, 3:].copy()
    f.predict(3.0, -0.2, 0.2, UTE, np.diag([0.01, 1e-3]))
    np.testing.assert_array_equal(f.P[3:, 3:], before)
    np.testing.assert_allclose(f.P, f.P.T, atol=1e-14)


def test_tentative_confirm_and_prune() -> None:
    params = SlamParams(confirm_sightings=3, prune_expected=4, keep_sightings=10)
    f = SlamFilter(np.zeros(3), np.diag([1e-4, 1e-4, 1e-6]), params=params)
    mp = MatchParams(gate=gate_threshold(0.99))
    empty = MapIndex(MapView.empty())
    lm = np.array([8.0, 2.0])
    z, _ = observe(np.zeros(3), lm)
    for k in range(2):
        c = f.correct(k, z[None], R2[None], empty, mp)
        assert c.added == 0 and f.n_tentative == 1 and f.n_landmarks == 0
    c = f.correct(2, z[None], R2[None], empty, mp)
    assert c.added == 1 and f.n_landmarks == 1 and f.n_tentative == 0
    c = f.correct(3, z[None], R2[None], empty, mp)
    assert c.matched == 1 and c.added == 0  # now it is matched, not added again
    for k in range(4, 8):  # visible but not seen: pruned after 4 misses
        f.correct(k, np.zeros((0, 2)), np.zeros((0, 2, 2)), empty, mp)
    assert f.n_landmarks == 0 and f.pruned == 1


def test_tentative_landmarks_time_out() -> None:
    f = SlamFilter(np.zeros(3), np.eye(3) * 1e-4, params=SlamParams(tentative_timeout_s=1.0))
    mp = MatchParams(gate=gate_threshold(0.99))
    z, _ = observe(np.zeros(3), np.array([8.0, 2.0]))
    f.correct(0, z[None], R2[None], MapIndex(MapView.empty()), mp)
    assert f.n_tentative == 1
    f.correct(2_000_000_000, np.zeros((0, 2)), np.zeros((0, 2, 2)), MapIndex(MapView.empty()), mp)
    assert f.n_tentative == 0


def test_reset_keeps_finite_landmarks_decorrelated() -> None:
    f, _ = seeded_filter(3)
    f.reset(np.array([1.0, 1.0, 0.1]), np.eye(3))
    assert f.n_landmarks == 3
    np.testing.assert_array_equal(f.P[:3, 3:], 0.0)
    f.x[5] = np.nan
    f.reset(np.zeros(3), np.eye(3))
    assert f.n_landmarks == 0 and f.healthy()


@pytest.fixture(scope="module")
def figure_eight() -> Run:
    return simulate(load_scenario(SCENARIOS_DIR / "figure_eight.toml"))


def run_localizer(run: Run, slam: bool) -> np.ndarray:
    """Position errors at the scans; SLAM from an empty map, or dead reckoning."""
    x0 = run.odom_pose[0]
    cfg = LocalizerConfig(process_noise=ProcessNoise(),
                          observation_noise=ObservationNoise(0.05, math.radians(0.5)),
                          initial_pose=(float(x0[0]), float(x0[1]), float(x0[2])),
                          reorder_window_s=0.0)
    backend = SlamFilter(np.array(x0), np.diag(cfg.initial_cov)) if slam else None
    loc = Localizer(cfg, map_view=MapView.empty(), backend=backend)
    errs = []
    inputs = RunInputs.from_sim(run)
    for step in replay_steps(inputs, loc, extract_features(inputs, ExtractorChoice().make())):
        k, e = step.index, step.estimates[-1]
        errs.append(float(np.hypot(*(e.pose[:2] - run.scan_pose[k][:2]))))
    if slam:
        assert isinstance(loc.filter, SlamFilter)
        assert loc.filter.n_landmarks > 30
    return np.array(errs)


def test_slam_on_simulated_figure_eight_without_a_map(figure_eight: Run) -> None:
    dr = run_localizer(figure_eight, slam=False)
    sl = run_localizer(figure_eight, slam=True)
    rms_dr = float(np.sqrt(np.mean(dr**2)))
    rms_sl = float(np.sqrt(np.mean(sl**2)))
    # reached when written: SLAM RMS 0.32 m, final 0.61 m; dead reckoning RMS 1.59 m, final 2.2 m
    assert rms_sl <= 0.5, rms_sl
    assert sl[-1] <= 1.0, sl[-1]
    assert rms_sl < 0.5 * rms_dr, (rms_sl, rms_dr)
