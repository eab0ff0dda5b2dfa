"""Scenario fault injection (openpilot style): laser dropout, occlusion tunnel, spikes.

Each scenario runs the Localizer over the simulated paper trial (hw_sim's drive and
world landmarks, synthetic observations) with a fault injected, and asserts both the
pose tolerance and when the status flips.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import pytest

from hw_sim.scenario import load_scenario
from protocol.vehicle import load_profile
from services.localizer.core import (
    LandmarksInput,
    Localizer,
    LocalizerConfig,
    OdometryInput,
)
from services.localizer.mapview import MapView
from services.localizer.model import ObservationNoise, ProcessNoise
from services.localizer.synthetic import SyntheticTrial, make_trial

UTE = load_profile("acfr_ute").geometry


NS = 1_000_000_000
PROCESS = ProcessNoise(speed_std_mps=0.05, speed_scale_std=0.02, steer_std_rad=math.radians(1.0))
OBS = ObservationNoise(range_std_m=0.05, bearing_std_rad=math.radians(0.5))
DURATION_S = 45.0


@dataclass
class Trace:
    """Per-output time (s), status, position error (m), plus per-scan matched/rejected."""

    t_s: list[float] = field(default_factory=list)
    status: list[str] = field(default_factory=list)
    err_m: list[float] = field(default_factory=list)
    scan_t_s: list[float] = field(default_factory=list)
    rejected: list[int] = field(default_factory=list)

    def status_at(self, t_s: float) -> str:
        i = int(np.searchsorted(self.t_s, t_s))
        return self.status[min(i, len(self.status) - 1)]

    def first(self, status: str, after_s: float) -> float:
        for t, s in zip(self.t_s, self.status, strict=True):
            if t >= after_s and s == status:
                return t
        return math.inf

    def max_err(self, t0_s: float, t1_s: float) -> float:
        t = np.array(self.t_s)
        e = np.array(self.err_m)
        return float(e[(t >= t0_s) & (t <= t1_s)].max())


@pytest.fixture(scope="module")
def trial() -> SyntheticTrial:
    sc = load_scenario()
    lms = np.vstack([sc.world.corners_xy()[::3], sc.world.point_landmarks_xy()])
    return make_trial(np.random.default_rng(7), lms, sc.drive.inputs_at, DURATION_S,
                      np.array(sc.start_laser_pose), UTE, PROCESS, OBS)


Fault = Callable[[float, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray] | None]


def run(trial: SyntheticTrial, scan_fault: Fault | None = None,
        odom_fault: Callable[[float, float], float] | None = None) -> Trace:
    """Run the localizer; ``scan_fault(t, r, b)`` may drop (None) or alter a scan;
    ``odom_fault(t, v)`` may alter the speed."""
    x0 = trial.truth_odom[0]
    cfg = LocalizerConfig(process_noise=PROCESS, observation_noise=OBS,
                          initial_pose=(float(x0[0]), float(x0[1]), float(x0[2])),
                          reorder_window_s=0.0, tracking_timeout_s=1.5, lost_after_s=6.0)
    loc = Localizer(cfg, map_view=MapView.from_arrays(trial.landmarks_xy))
    events = sorted([(int(t), 0, k) for k, t in enumerate(trial.odom_t_ns)]
                    + [(int(t), 1, k) for k, t in enumerate(trial.scan_t_ns)])
    tr = Trace()
    for t, kind, k in events:
        ts = t / NS
        if kind == 0:
            v = float(trial.speed_mps[k])
            if odom_fault is not None:
                v = odom_fault(ts, v)
            out = loc.handle(t, "odometry", OdometryInput(t, v, float(trial.steer_rad[k]), False))
            truth = trial.truth_odom[k]
        else:
            r, b = trial.obs_range_m[k], trial.obs_bearing_rad[k]
            if scan_fault is not None:
                got = scan_fault(ts, r, b)
                if got is None:
                    continue
                r, b = got
            out = loc.handle(t, "landmarks", LandmarksInput(t, r, b))
            truth = trial.truth_scan[k]
            tr.scan_t_s.append(ts)
            tr.rejected.append(out[-1].rejected)
        e = out[-1]
        tr.t_s.append(ts)
        tr.status.append(e.status)
        tr.err_m.append(float(np.hypot(*(e.pose[:2] - truth[:2]))))
    return tr


def test_nominal_run_tracks_throughout(trial: SyntheticTrial) -> None:
    tr = run(trial)
    assert tr.first("dead_reckoning", 1.0) == math.inf
    assert tr.first("lost", 0.0) == math.inf
    assert tr.max_err(0.0, DURATION_S) < 0.15


def test_laser_dropout(trial: SyntheticTrial) -> None:
    """No scans from 10 s to 14 s: dead reckoning after 1.5 s of motion, tracking again
    at the first scan after the dropout, pose within tolerance all along."""
    tr = run(trial, scan_fault=lambda t, r, b: None if 10.0 <= t < 14.0 else (r, b))
    assert tr.status_at(11.0) == "tracking"
    flip = tr.first("dead_reckoning", 10.0)
    assert 11.3 <= flip <= 11.8, flip  # last scan ~9.81 s + 1.5 s of motion
    assert tr.first("lost", 0.0) == math.inf
    back = tr.first("tracking", 14.0)
    assert back <= 14.25, back
    assert tr.max_err(10.0, 14.0) < 0.5
    assert tr.max_err(16.0, DURATION_S) < 0.15


def test_occlusion_tunnel(trial: SyntheticTrial) -> None:
    """Scans arrive but see nothing from 15 s to 25 s: dead reckoning then lost, and
    tracking again after the tunnel."""
    empty = (np.zeros(0), np.zeros(0))
    tr = run(trial, scan_fault=lambda t, r, b: empty if 15.0 <= t < 25.0 else (r, b))
    dr = tr.first("dead_reckoning", 15.0)
    lost = tr.first("lost", 15.0)
    assert 16.3 <= dr <= 16.8, dr
    assert 20.8 <= lost <= 21.3, lost  # 6 s of motion without a match
    assert tr.status_at(24.9) == "lost"
    back = tr.first("tracking", 25.0)
    assert back <= 25.3, back
    assert tr.max_err(15.0, 25.2) < 1.5
    assert tr.max_err(28.0, DURATION_S) < 0.15


@pytest.mark.parametrize("spike_mps", [40.0, 9.0])
def test_odometry_spike(trial: SyntheticTrial, spike_mps: float) -> None:
    """One speed sample of 40 m/s (out of range) or 9 m/s (a jump from ~3 m/s) at 20 s
    would move the pose by 0.2-1 m; it is rejected and the pose stays in tolerance."""
    tr = run(trial, odom_fault=lambda t, v: spike_mps if abs(t - 20.0) < 0.0125 else v)
    assert tr.max_err(19.0, DURATION_S) < 0.15
    assert tr.first("lost", 0.0) == math.inf
    assert tr.first("dead_reckoning", 1.0) == math.inf


def test_spurious_observation_spike(trial: SyntheticTrial) -> None:
    """From 20 s to 22 s every scan also carries landmarks pushed 2 m out: they are
    rejected by the gate and the pose is not disturbed."""
    def fault(t: float, r: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if 20.0 <= t < 22.0 and len(r):
            return np.concatenate([r, r[:3] + 2.0]), np.concatenate([b, b[:3]])
        return r, b

    nominal = run(trial)
    tr = run(trial, scan_fault=fault)
    spiked = [j for j, t in enumerate(tr.scan_t_s) if 20.0 <= t < 22.0]
    assert all(tr.rejected[j] >= min(3, 1) for j in spiked)
    assert sum(tr.rejected[j] for j in spiked) > sum(nominal.rejected[j] for j in spiked)
    assert tr.max_err(20.0, 24.0) < nominal.max_err(20.0, 24.0) + 0.05
    assert tr.first("lost", 0.0) == math.inf
