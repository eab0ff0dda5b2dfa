"""The iSAM2 smoothing backend: pre-integration equals the EKF's prediction, landmark
management (tentative, confirmed, pruned), SLAM-mode status, and loop closure on a
simulated park of 2 km with more than 1,000 trunks and poles."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hw_sim.park import ParkParams, generate
from protocol.kinematics import laser_euler_step
from protocol.pose2d import wrap_angle
from protocol.vehicle import load_profile
from services.evaluation.slam import SlamOptions, run, start_of, summary
from services.localizer.core import LandmarksInput, Localizer, LocalizerConfig, OdometryInput
from services.localizer.ekf import predict
from services.localizer.smoother import SmootherParams, SmootherSlam, _compose, _Preint

UTE = load_profile("acfr_ute").geometry
Q = np.diag([0.05**2, math.radians(2.0) ** 2])


def test_preintegration_is_the_ekf_prediction_from_the_keyframe() -> None:
    """d, P pre-integrated from the identity, composed with the keyframe pose, equal the
    EKF's step-by-step prediction of pose and covariance (P0 = 0): one kinematics."""
    pre = _Preint()
    x = np.array([3.0, -2.0, 2.5])
    P = np.zeros((3, 3))
    rng = np.random.default_rng(3)
    for _ in range(40):
        v, g, dt = rng.uniform(0.5, 4.0), rng.uniform(-0.4, 0.4), rng.uniform(0.01, 0.04)
        pre.step(v, g, dt, UTE, Q)
        x, P = predict(x, P, v, g, dt, UTE, Q)
    composed, _, Jd = _compose(np.array([3.0, -2.0, 2.5]), pre.d)
    np.testing.assert_allclose(composed[:2], x[:2], atol=1e-9)
    assert wrap_angle(float(composed[2] - x[2])) == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose(Jd @ pre.P @ Jd.T, P, rtol=1e-9, atol=1e-14)
    # and the pose itself is the Euler chain of the one kinematics
    y = np.array([3.0, -2.0, 2.5])
    rng = np.random.default_rng(3)
    for _ in range(40):
        v, g, dt = rng.uniform(0.5, 4.0), rng.uniform(-0.4, 0.4), rng.uniform(0.01, 0.04)
        y = laser_euler_step(y, v, g, dt, UTE)
    np.testing.assert_allclose(y[:2], x[:2], atol=1e-12)


def drive(loc: Localizer, trees: np.ndarray, seconds: float, speed: float = 2.0,
          detect: bool = True, clutter: np.random.Generator | None = None,
          t0: float = 0.0) -> list:
    """Straight drive along x at ``speed``; exact detections of ``trees`` (world) in front
    within 25 m at 5 Hz, odometry at 40 Hz; with ``clutter``, one spurious detection at a
    random place in every scan. Returns the scan estimates."""
    out = []
    n = int(seconds * 40)
    for i in range(1, n + 1):
        t = t0 + i / 40.0
        ts = int(round(t * 1e9))
        loc.handle(ts, "odometry", OdometryInput(ts, speed, 0.0, is_encoder_wheel=False))
        if i % 8:
            continue
        pose = np.array([speed * t, 0.0, 0.0])
        d = trees - pose[:2]
        r = np.hypot(d[:, 0], d[:, 1])
        b = np.arctan2(d[:, 1], d[:, 0])
        vis = (r < 25.0) & (np.abs(b) < 1.4) & detect
        rr, bb = r[vis], b[vis]
        if clutter is not None:
            rr = np.concatenate([rr, [clutter.uniform(3.0, 20.0)]])
            bb = np.concatenate([bb, [clutter.uniform(-1.2, 1.2)]])
        out += loc.handle(ts, "landmarks", LandmarksInput(ts, rr, bb))
    return out


def corridor(n: int = 30, spacing: float = 6.0) -> np.ndarray:
    x = np.arange(n) * spacing + 5.0
    return np.column_stack([x, np.where(np.arange(n) % 2, 6.0, -6.0)])


def make(cfg: LocalizerConfig | None = None, params: SmootherParams | None = None
         ) -> tuple[Localizer, SmootherSlam]:
    cfg = cfg or LocalizerConfig(geometry=UTE, initial_pose=(0.0, 0.0, 0.0))
    be = SmootherSlam(np.zeros(3), np.diag(cfg.initial_cov), params=params)
    return Localizer(cfg, backend=be), be


def test_landmarks_are_confirmed_spurious_ones_never() -> None:
    loc, be = make()
    trees = corridor()
    rng = np.random.default_rng(0)
    out = drive(loc, trees, 20.0, clutter=rng)
    seen = trees[trees[:, 0] < 2.0 * 20 + 25]
    assert be.n_landmarks == pytest.approx(len(seen), abs=1)  # every tree in view, once
    assert be.confirmed == be.n_landmarks  # no spurious detection was confirmed
    lm = be.landmarks()
    d = np.min(np.hypot(lm.xy_m[:, None, 0] - trees[None, :, 0],
                        lm.xy_m[:, None, 1] - trees[None, :, 1]), axis=1)
    assert d.max() < 0.3
    # unmatched detections (the spurious ones, new trees) do not make the status lost
    assert {e.status for e in out[40:]} == {"tracking"}


def test_a_landmark_that_leaves_is_pruned() -> None:
    loc, be = make(params=SmootherParams(keep_sightings=50))
    trees = corridor(4, 3.0) + [10.0, 0.0]  # x 15..24 m: ahead, in view all the drive
    drive(loc, trees, 2.0, speed=1.0)  # 10 scans
    n0 = be.n_landmarks
    assert n0 == len(trees)
    gone = trees[1:]  # the first one leaves (a car that drove off), in view all along
    drive(loc, gone, 2.8, speed=1.0, t0=2.0)  # 14 scans predicted visible, unmatched
    assert be.pruned == 0  # prune_expected is 15
    drive(loc, gone, 0.2, speed=1.0, t0=4.8)
    assert be.pruned == 1 and be.n_landmarks == n0 - 1
    assert not np.any(np.hypot(*(be.landmarks().xy_m - trees[0]).T) < 1.0)


def test_lost_means_drift_since_the_last_match_not_unmatched_detections() -> None:
    cfg = LocalizerConfig(geometry=UTE, initial_pose=(0.0, 0.0, 0.0), lost_pos_std_m=1.0)
    loc, be = make(cfg)
    trees = corridor()
    out = drive(loc, trees, 10.0)
    assert out[-1].status == "tracking"
    # drive on with no detection at all: the drift std grows past 1 m -> lost
    out = drive(loc, trees, 60.0, detect=False, t0=10.0, clutter=np.random.default_rng(1))
    reasons = [e.status_reason for e in out]
    assert "motion_std" in reasons
    first = reasons.index("motion_std")
    assert first > 5  # not at once: the std has to grow first
    assert be.motion_std_since_match_m() > 1.0


@pytest.mark.slow
def test_loop_closure_on_a_2km_park_with_1000_landmarks() -> None:
    """2 km loop, > 1,000 trunks/poles, realistic detection noise (radius-dependent,
    view-dependent centre offsets, misses, occlusion, spurious), odometry with scale,
    gain and bias errors: the final error after the loop closes is under 1 m, the truth
    is within 2 sigma >= 90 % of the time, and the covariance is neither overconfident
    (mean position NEES at most 4 = 2x its ideal 2) nor inflated beyond half the measured
    0.475 (seed 1: final 0.028 m, within 2 sigma 100 %, truth RMS 2.47 m; seeds 1-5 NEES
    0.35-1.63, docs/slam.md, bench/slam.py). With the localizer's 2 deg start heading std
    instead of the park's exact start the NEES was 0.07: 13 m of std for 2.5 m of error."""
    park = generate(ParkParams(seed=1, loop_length_m=2000.0, laps=1))
    assert len(park.trees_xy_m) >= 1000 and park.route_length_m >= 2000.0
    pose0, cov0, known = start_of(park.data.meta)
    assert known
    opt = SlamOptions(config=LocalizerConfig(geometry=UTE, initial_pose=pose0,
                                             initial_cov=cov0), start_in_truth_frame=True)
    res = run(park.data, opt)
    s = summary(park.data, opt, res)
    print("loop 2 km:", {k: s[k] for k in ("landmarks", "loop_closures", "scan_cpu_ms_mean")},
          s["truth"])
    assert s["loop_closures"] >= 1
    assert s["landmarks"] >= 0.6 * len(park.trees_xy_m)  # measured 0.73 (972 of 1,327)
    assert s["truth"]["final_pos_m"] < 1.0
    assert s["truth"]["within_2sigma_xy"] >= 0.9
    assert 0.24 <= s["truth"]["mean_nees_pos"] <= 4.0


def test_calibration_jacobian_of_the_preintegration_is_the_numerical_one() -> None:
    """Jc = d(d)/d(calibration): pre-integrating with a calibration c0 + e moves d by
    Jc e to first order (scale error, steering gain error, steering bias)."""
    rng = np.random.default_rng(5)
    steps = [(rng.uniform(0.5, 4.0), rng.uniform(-0.4, 0.4), 0.025) for _ in range(60)]
    c0 = np.array([0.01, -0.03, math.radians(0.5)])

    def integrate(c: np.ndarray) -> _Preint:
        pre = _Preint(c0=c.copy())
        for v, g, dt in steps:
            pre.step(v, g, dt, UTE, Q)
        return pre

    base = integrate(c0)
    for i, h in enumerate((1e-6, 1e-6, 1e-7)):
        e = np.zeros(3)
        e[i] = h
        num = (integrate(c0 + e).d - integrate(c0 - e).d) / (2 * h)
        np.testing.assert_allclose(base.Jc[:, i], num, rtol=1e-5, atol=1e-8)
