"""The Localizer class: input ordering, gaps, set-pose, divergence guard, status."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.localizer.core import (
    LandmarksInput,
    Localizer,
    LocalizerConfig,
    OdometryInput,
    PoseEstimate,
    SetPoseInput,
)
from services.localizer.ekf import observe_many
from services.localizer.mapaided import MapAidedParams
from services.localizer.mapview import MapView
from services.localizer.model import ObservationNoise

MS = 1_000_000
LMS = np.array([[10.0, 3.0], [12.0, -4.0], [20.0, 1.0], [15.0, 6.0]])


def odo(t_ms: int, v: float = 1.0, steer: float = 0.0) -> OdometryInput:
    return OdometryInput(t_ms * MS, v, steer, is_encoder_wheel=False)


def scan_from(pose: np.ndarray, t_ms: int, lms: np.ndarray = LMS) -> LandmarksInput:
    z, _ = observe_many(pose, lms)
    return LandmarksInput(t_ms * MS, z[:, 0], z[:, 1])


def make(**kw: object) -> Localizer:
    cfg = LocalizerConfig(**kw)  # type: ignore[arg-type]
    return Localizer(cfg, map_view=MapView.from_arrays(LMS))


def test_reorder_window_sorts_and_drops_late_inputs() -> None:
    loc = make(reorder_window_s=0.1)
    out: list[PoseEstimate] = []
    out += loc.handle(0, "odometry", odo(0))
    out += loc.handle(1, "odometry", odo(50))
    out += loc.handle(2, "odometry", odo(25))  # out of order, inside the window
    assert out == []  # nothing is older than newest - window yet
    out += loc.handle(3, "odometry", odo(200))
    assert [e.stamp_ns // MS for e in out] == [0, 25, 50]
    out += loc.handle(4, "odometry", odo(10))  # older than what was processed
    assert loc.stats.dropped_late == 1
    rest = loc.flush()
    assert [e.stamp_ns // MS for e in rest] == [200]


def test_prediction_holds_controls_and_flags_gaps() -> None:
    loc = make(reorder_window_s=0.0, initial_pose=(0.0, 0.0, 0.0))
    loc.handle(0, "odometry", odo(0, v=2.0))
    e = loc.handle(500 * MS, "odometry", odo(500, v=2.0))[-1]  # 0.5 s gap: flagged
    assert "odometry_gap" in e.flags and loc.stats.odometry_gaps == 1
    assert e.pose[0] == pytest.approx(1.0)
    e = loc.handle(2000 * MS, "odometry", odo(2000, v=0.0))[-1]
    assert "odometry_timeout" in e.flags and loc.stats.odometry_timeouts == 1
    # the 1.5 s nobody saw: the speed interpolated from 2 to 0 m/s (1.5 m), not held
    assert e.pose[0] == pytest.approx(1.0 + 1.5)
    assert "blind_prediction" in e.flags
    assert loc.check_timeouts(2000 * MS + 600 * MS) == ["odometry_timeout"]
    assert loc.check_timeouts(2000 * MS + 100 * MS) == []


def _drive_with_gap(loc: Localizer, speed: object, steer: object, gap: tuple[float, float],
                    end_s: float) -> tuple[np.ndarray, PoseEstimate]:
    """Drive the truth (laser point, Eq. 2 in 5 ms steps) with ``speed(t)`` /
    ``steer(t)``, feeding odometry every 25 ms except in ``gap`` (s); the truth and the
    estimate at the first sample after the gap."""
    from protocol.kinematics import laser_euler_step

    geom = loc.config.geometry
    x = np.zeros(3)
    first_after: PoseEstimate | None = None
    truth_after = x
    for k in range(int(end_s / 0.005) + 1):
        t = k * 0.005
        if k % 5 == 0 and not gap[0] < t < gap[1]:
            out = loc.handle(k * 5 * MS, "odometry", odo(k * 5, v=speed(t), steer=steer(t)))  # type: ignore[operator]
            if t >= gap[1] and first_after is None:
                first_after, truth_after = out[-1], x.copy()
        x = laser_euler_step(x, speed(t), steer(t), 0.005, geom)  # type: ignore[operator]
    assert first_after is not None
    return truth_after, first_after


def _v_shape(t: float, t0: float, t1: float, top: float, rate: float) -> float:
    """``top`` outside ``[t0, t1]``, down at ``rate`` to the middle and back up."""
    if not t0 < t < t1:
        return top
    return top - rate * min(t - t0, t1 - t)


@pytest.mark.parametrize("backend", ["map", "map_aided"])
@pytest.mark.parametrize("case", ["steady", "step_at_start", "brake_and_go", "swerve"])
def test_an_odometry_gap_grows_the_covariance_over_the_motion_it_missed(
        case: str, backend: str) -> None:
    """A gateway restart: no odometry for seconds while the vehicle drives on. The pose
    at the first sample after the gap must be within 3 sigma of where the vehicle got
    to, for motions the interpolation between the samples around the gap gets wrong
    (a speed step at the gap's start, braking at 2x accel_std and going again, steering
    out and back at steer_rate_std): before, the prediction was clamped to 1 s of held
    controls with their ordinary noise (the campaign's 3.2 m, 80 sigma)."""
    gap = (2.0, 5.0) if case == "steady" else (2.0, 4.0)
    speeds = {"steady": lambda t: 5.0,
              "step_at_start": lambda t: 5.0 if t <= 2.0 else 3.0,
              "brake_and_go": lambda t: _v_shape(t, 2.0, 4.0, 5.0, 1.0),
              "swerve": lambda t: 4.0}
    steers = {"swerve": lambda t: _v_shape(t, 2.0, 4.0, 0.0, math.radians(5.0))}
    loc = make(reorder_window_s=0.0, reorder_measured=False,
               map_aided=MapAidedParams(backend=backend))
    truth, e = _drive_with_gap(loc, speeds[case], steers.get(case, lambda t: 0.0), gap,
                               gap[1] + 0.1)
    err = e.pose[:2] - truth[:2]
    d = math.sqrt(float(err @ np.linalg.solve(e.cov[:2, :2], err)))
    assert "blind_prediction" in e.flags
    assert d <= 3.0, (case, err, e.cov[:2, :2])
    if case == "steady":  # along track: the model's bound, 0.05 T + 0.25 T^2 m (T = 2.9 s)
        blind = gap[1] - gap[0] - loc.config.odometry_gap_s
        bound = 0.05 * blind + 0.5 * 0.5 * blind**2
        assert bound <= math.sqrt(e.cov[0, 0]) <= 1.05 * bound


def test_set_pose_reinitialises() -> None:
    loc = make(reorder_window_s=0.0)
    loc.handle(0, "odometry", odo(0))
    e = loc.handle(0, "set_pose", SetPoseInput(10 * MS, np.array([5.0, 6.0, 1.0]),
                                               np.diag([1.0, 1.0, 0.1])))[-1]
    np.testing.assert_allclose(e.pose, [5.0, 6.0, 1.0])
    np.testing.assert_allclose(e.cov, np.diag([1.0, 1.0, 0.1]))
    assert "set_pose" in e.flags


def test_updates_correct_a_bad_pose_and_report_nis() -> None:
    truth = np.array([0.0, 0.0, 0.0])
    loc = make(reorder_window_s=0.0, initial_pose=(0.3, -0.2, 0.02),
               initial_cov=(0.3**2, 0.3**2, 0.03**2))
    loc.handle(0, "odometry", odo(0, v=0.0))
    e = None
    for k in range(1, 6):
        loc.handle(0, "odometry", odo(200 * k - 100, v=0.0))
        e = loc.handle(0, "landmarks", scan_from(truth, 200 * k))[-1]
        assert e.source == "update" and e.matched == 4 and len(e.nis) == 4
    assert e is not None
    assert np.hypot(*e.pose[:2]) < 0.05 and abs(e.pose[2]) < 0.005  # from 0.36 m, 0.02 rad
    assert e.status == "tracking"


def test_implausible_odometry_is_rejected_and_counted() -> None:
    loc = make(reorder_window_s=0.0, initial_pose=(0.0, 0.0, 0.0))
    loc.handle(0, "odometry", odo(0, v=2.0))
    flags = []
    for t, v in ((25, float("nan")), (50, 40.0), (75, 9.0), (100, 2.1)):
        flags.append(loc.handle(0, "odometry", odo(t, v=v))[-1].flags)
    assert "odometry_nonfinite" in flags[0]
    assert "odometry_out_of_range" in flags[1]
    assert "odometry_spike" in flags[2]  # 2 -> 9 m/s in 75 ms
    assert flags[3] == ()
    assert loc.stats.odometry_rejected == 3 and loc.stats.resets == 0
    e = loc.handle(0, "odometry", odo(125, v=2.1))[-1]
    assert e.pose[0] == pytest.approx(0.125 * 2.0 + 0.0, abs=0.01)  # 2 m/s held throughout


def test_divergence_guard_resets_and_flags() -> None:
    loc = make(reorder_window_s=0.0, initial_pose=(1.0, 2.0, 0.5))
    loc.handle(0, "odometry", odo(0, v=1.0))
    loc.handle(0, "odometry", odo(25, v=1.0))
    loc.filter.P[0, 0] = float("nan")  # numerical blow-up inside the filter
    e = loc.handle(0, "odometry", odo(50, v=1.0))[-1]
    assert "diverged_reset" in e.flags
    assert loc.stats.resets == 1
    assert np.all(np.isfinite(e.pose)) and np.all(np.isfinite(e.cov))
    assert e.status == "lost" and e.status_reason == "diverged_reset"
    assert e.cov[0, 0] == pytest.approx(25.0)  # reset covariance (5 m std)
    # with 5 m std every observation gates with several landmarks: none is used
    e2 = loc.handle(0, "landmarks", scan_from(e.pose, 100))[-1]
    assert e2.matched == 0 and e2.status == "lost"
    # a set-pose request brings it back; the next matched scan is tracking
    loc.handle(0, "set_pose", SetPoseInput(150 * MS, e.pose, np.diag([0.01, 0.01, 1e-4])))
    e3 = loc.handle(0, "landmarks", scan_from(e.pose, 200))[-1]
    assert e3.matched == 4 and e3.status == "tracking"


def test_status_flips_on_no_match_while_moving() -> None:
    loc = make(reorder_window_s=0.0, tracking_timeout_s=1.0, lost_after_s=3.0,
               initial_pose=(0.0, 0.0, 0.0))
    pose = np.zeros(3)
    loc.handle(0, "odometry", odo(0, v=0.0))
    assert loc.handle(0, "landmarks", scan_from(pose, 100))[-1].status == "tracking"
    statuses = {}
    # drive away from the map's direction at 1 m/s with scans that see nothing
    for t in range(125, 5000, 25):
        e = loc.handle(0, "odometry", odo(t, v=1.0))[-1]
        statuses[t] = e.status
    assert statuses[1000] == "tracking"
    assert statuses[1200] == "dead_reckoning"
    assert statuses[3000] == "dead_reckoning"
    assert statuses[3200] == "lost"


def test_standing_still_is_not_lost() -> None:
    loc = make(reorder_window_s=0.0, lost_after_s=2.0)
    for t in range(0, 10000, 25):
        e = loc.handle(0, "odometry", odo(t, v=0.0))[-1]
    assert e.status == "dead_reckoning" and e.status_reason == "no_match_yet"


def test_windowed_nis_marks_lost_when_inconsistent() -> None:
    # range std 1 cm while the observations are 6 cm off: every NIS ~ 36 / ... > bound
    loc = Localizer(LocalizerConfig(reorder_window_s=0.0, gate_probability=0.999999,
                                    nis_window_min=5, initial_cov=(1e-6, 1e-6, 1e-8),
                                    observation_noise=ObservationNoise(0.01, 1e-3)),
                    map_view=MapView.from_arrays(LMS))
    loc.handle(0, "odometry", odo(0, v=0.0))
    biased = LMS * 1.004
    e = None
    for k in range(1, 6):
        e = loc.handle(0, "landmarks", scan_from(np.zeros(3), 200 * k, biased))[-1]
    assert e is not None and e.matched > 0
    assert e.status == "lost" and e.status_reason == "nis_window"


def test_map_provider_is_asked_and_version_followed() -> None:
    calls = []
    views = {1: MapView.from_arrays(LMS[:2], version=1), 2: MapView.from_arrays(LMS, version=2)}
    current = {"v": 1}

    def provider(pose: np.ndarray) -> MapView:
        calls.append(pose.copy())
        return views[current["v"]]

    loc = Localizer(LocalizerConfig(reorder_window_s=0.0), map_provider=provider)
    loc.handle(0, "odometry", odo(0, v=0.0))
    e = loc.handle(0, "landmarks", scan_from(np.zeros(3), 100))[-1]
    assert e.matched == 2 and loc.map_version == 1
    current["v"] = 2
    e = loc.handle(0, "landmarks", scan_from(np.zeros(3), 300))[-1]
    assert e.matched == 4 and loc.map_version == 2
    assert len(calls) == 2


def test_far_and_invalid_observations_are_ignored() -> None:
    loc = make(reorder_window_s=0.0, max_range_m=15.0)
    loc.handle(0, "odometry", odo(0, v=0.0))
    z, _ = observe_many(np.zeros(3), LMS)
    r = np.concatenate([z[:, 0], [np.nan, -1.0]])
    b = np.concatenate([z[:, 1], [0.0, 0.0]])
    e = loc.handle(0, "landmarks", LandmarksInput(100 * MS, r, b))[-1]
    # landmarks at 20.0 and 16.2 m are beyond max_range_m; NaN and negative ranges dropped
    assert e.matched == 2 and e.rejected == 0


def test_encoder_wheel_speed_is_converted() -> None:
    loc = make(reorder_window_s=0.0, initial_pose=(0.0, 0.0, 0.0))
    steer = math.radians(10.0)
    loc.handle(0, "odometry", OdometryInput(0, 1.0, steer, is_encoder_wheel=True))
    e = loc.handle(0, "odometry", OdometryInput(25 * MS, 1.0, steer, True))[-1]
    vc = 1.0 / (1.0 - math.tan(steer) * 0.76 / 2.83)
    assert e.pose[2] == pytest.approx(0.025 * vc * math.tan(steer) / 2.83)


def test_unknown_kind_raises() -> None:
    with pytest.raises(ValueError):
        make().handle(0, "gps", odo(0))  # type: ignore[arg-type]


def test_low_match_ratio_marks_lost() -> None:
    """A filter that matches only 1 of 4 observations for 10 s is lost (match_ratio).
    (The paper's fixed-map filter: the map-aided one makes landmarks of what it sees
    again and again, see tests/test_localizer_mapaided.py.)"""
    loc = make(reorder_window_s=0.0, lost_after_s=100.0,
               map_aided=MapAidedParams(backend="map"))
    loc.handle(0, "odometry", odo(0, v=0.0))
    good = scan_from(np.zeros(3), 0, LMS[:1])
    junk = scan_from(np.zeros(3), 0, np.array([[5.0, -9.0], [25.0, 12.0], [7.0, 9.0]]))
    reasons = []
    for k in range(1, 80):
        t = 200 * k * MS
        loc.handle(0, "odometry", odo(200 * k - 10, v=0.0))
        e = loc.handle(0, "landmarks", LandmarksInput(
            t, np.concatenate([good.range_m, junk.range_m]),
            np.concatenate([good.bearing_rad, junk.bearing_rad])))[-1]
        assert e.matched == 1 and e.rejected == 3
        reasons.append(e.status_reason)
    assert reasons[3] == "matching"  # fewer than 20 observations in the window yet
    assert reasons[-1] == "match_ratio" and e.status == "lost"


def _late_run(late_tolerance_s: float, measured: bool = False
              ) -> tuple[Localizer, list[PoseEstimate], np.ndarray]:
    """Drive east at 3 m/s; each scan is delivered 150 ms after its stamp."""
    lms = np.array([[x, y] for x in range(5, 60, 6) for y in (-6.0, 6.0)], dtype=float)
    cfg = LocalizerConfig(reorder_window_s=0.0, late_tolerance_s=late_tolerance_s,
                          initial_pose=(0.0, 0.0, 0.0), reorder_measured=measured)
    loc = Localizer(cfg, map_view=MapView.from_arrays(lms))
    updates: list[PoseEstimate] = []
    pending: list[tuple[int, LandmarksInput]] = []
    for k in range(0, 400):  # 10 s at 40 Hz
        t = k * 25 * MS
        loc.handle(t, "odometry", odo(k * 25, v=3.0))
        if k % 8 == 3:  # scan stamped now, seen at x = 3 t
            truth = np.array([3.0 * t / 1e9, 0.0, 0.0])
            pending.append((t + 150 * MS, scan_from(truth, k * 25, lms)))
        while pending and pending[0][0] <= t:
            updates += loc.handle(t, "landmarks", pending.pop(0)[1])
    return loc, updates, lms


def test_late_scans_are_compensated_by_odometry() -> None:
    loc, updates, _ = _late_run(0.3)
    assert loc.stats.late_compensated == len(updates) > 40 and loc.stats.dropped_late == 0
    assert all("late_scan_compensated" in e.flags for e in updates)
    last = updates[-1]
    assert all(e.matched >= 4 for e in updates)
    # the update refers to "now" (150 ms after the scan): truth x = 3 * t
    assert abs(last.pose[0] - 3.0 * last.stamp_ns / 1e9) < 0.02 and abs(last.pose[1]) < 0.02
    loc0, updates0, _ = _late_run(0.0)
    assert updates0 == [] and loc0.stats.dropped_late > 40


def test_set_pose_now_applies_at_once_even_when_late() -> None:
    loc = make(reorder_window_s=0.5)
    for t in range(0, 2000, 25):
        loc.handle(0, "odometry", odo(t, v=1.0))
    out = loc.set_pose_now(SetPoseInput(100 * MS, np.array([7.0, 8.0, 0.0]), np.eye(3) * 0.01))
    assert out[-1].source == "set_pose" and out[-1].stamp_ns == 1975 * MS  # after the held ones
    np.testing.assert_allclose(out[-1].pose, [7.0, 8.0, 0.0])
    assert loc.stats.dropped_late == 0 and loc.stats.set_poses == 1


def test_a_scan_ahead_of_its_odometry_waits_for_it() -> None:
    """A CAN path slower than the laser path: a scan arrives before the odometry up to its
    stamp. It waits (the odometry behind it is not dropped as late) and goes once the
    odometry is within one period of it; ``release_held`` frees it if odometry stops."""
    cfg = LocalizerConfig(reorder_window_s=0.0)
    loc = Localizer(cfg)
    period = 25_000_000
    for k in range(8):
        loc.handle(k * period, "odometry", OdometryInput(k * period, 1.0, 0.0))
    scan_t = 12 * period + 5_000_000
    assert loc.handle(scan_t, "landmarks", LandmarksInput(scan_t, np.zeros(0), np.zeros(0))) == []
    out = []
    for k in range(8, 13):
        out += loc.handle(k * period, "odometry", OdometryInput(k * period, 1.0, 0.0))
    assert loc.stats.dropped_late == 0
    assert [e.source for e in out] == ["odometry"] * 4 + ["odometry", "update"]
    assert out[-1].stamp_ns == scan_t
    # the odometry stops: a scan far ahead is released after scan_hold_s of arrival time
    late_t = 40 * period
    assert loc.handle(0, "landmarks", LandmarksInput(late_t, np.zeros(0), np.zeros(0))) == []
    assert loc.release_held(int(0.4e9)) == []
    (e,) = loc.release_held(int(0.6e9))
    assert e.source == "update" and e.stamp_ns == late_t and loc.stats.held_released == 1


def test_a_measured_reorder_window_uses_late_scans_in_stamp_order() -> None:
    """The same 150 ms late scans with the window sized from their measured lateness:
    after the first few, they are held for and used at their own stamp."""
    loc, updates, _ = _late_run(0.3, measured=True)
    assert loc.reorder_window_ns() == 150 * MS
    assert loc.stats.dropped_late == 0 and loc.stats.late_compensated <= 8
    in_order = [e for e in updates if "late_scan_compensated" not in e.flags]
    assert len(in_order) > 40
    # each refers to its scan's stamp (k * 25 ms with k % 8 == 3), and sits on the truth
    assert all((e.stamp_ns // MS) % 200 == 75 for e in in_order)
    assert all(abs(e.pose[0] - 3.0 * e.stamp_ns / 1e9) < 0.05 for e in in_order[5:])


def test_a_scan_goes_at_its_arrival_and_in_stamp_order() -> None:
    """40 Hz odometry arriving at its stamp, scans 15 ms after theirs (the laser path:
    telegram bytes and extraction), with the window measured from that lateness (at
    least 20 ms): every
    scan is used at its arrival (it waits for its odometry, not for the window; it held
    them 0-25 ms for the next odometry before), and the updates are those of a replay in
    stamp order, to the bit."""
    lms = np.array([[x, y] for x in range(5, 60, 6) for y in (-6.0, 6.0)], dtype=float)
    cfg = LocalizerConfig(initial_pose=(0.0, 0.0, 0.0), reorder_measured=True,
                          reorder_window_s=0.02)  # until the lateness is measured
    inputs: list[tuple[int, str, object]] = []  # (arrival, kind, input)
    for k in range(400):
        inputs.append((k * 25 * MS, "odometry", odo(k * 25, v=3.0)))
    for j in range(1, 370):  # 37.5 Hz: every phase to the odometry
        s_ms = j * 80 // 3
        inputs.append(((s_ms + 15) * MS, "landmarks",
                       scan_from(np.array([3.0 * s_ms / 1e3, 0.0, 0.0]), s_ms, lms)))
    inputs.sort(key=lambda a: a[0])
    live = Localizer(cfg, map_view=MapView.from_arrays(lms))
    updates: list[PoseEstimate] = []
    for arrival, kind, inp in inputs:
        out = live.handle(arrival, kind, inp)  # type: ignore[arg-type]
        got = [e for e in out if e.source == "update"]
        if kind == "landmarks":
            assert [e.stamp_ns for e in got] == [inp.stamp_ns]  # type: ignore[attr-defined]
        updates += got
    assert live.reorder_window_ns() >= 10 * MS and live.stats.late_compensated == 0
    replay = Localizer(cfg, map_view=MapView.from_arrays(lms))
    ref = [e for _, kind, inp in sorted(inputs, key=lambda a: a[2].stamp_ns)  # type: ignore[attr-defined]
           for e in replay.handle(0, kind, inp) + [] if e.source == "update"]  # type: ignore[arg-type]
    ref += [e for e in replay.flush() if e.source == "update"]
    assert len(updates) == len(ref) > 360
    for a, b in zip(updates, ref, strict=True):
        assert a.stamp_ns == b.stamp_ns
        np.testing.assert_array_equal(a.pose, b.pose)
        np.testing.assert_array_equal(a.cov, b.cov)
