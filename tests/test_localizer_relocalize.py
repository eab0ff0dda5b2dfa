"""Global relocalization: the pure search, its guard against aliasing, the Localizer's
untrusted start and EKF verification, and the short form of bench/relocalize.py."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from protocol.pose2d import wrap_angle
from protocol.vehicle import default_geometry
from services.localizer.core import LandmarksInput, Localizer, LocalizerConfig, OdometryInput
from services.localizer.mapview import MapView
from services.localizer.model import ObservationNoise, ProcessNoise
from services.localizer.relocalize import PairTable, Relocalizer, RelocParams, rigid_fit
from services.localizer.synthetic import SyntheticTrial, make_trial

GEOM = default_geometry()
PROCESS = ProcessNoise(speed_std_mps=0.05, speed_scale_std=0.02, steer_std_rad=math.radians(1.0))
OBS = ObservationNoise(range_std_m=0.05, bearing_std_rad=math.radians(0.5))


def straight(speed_mps: float):  # type: ignore[no-untyped-def]
    def drive(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.full(len(t), speed_mps), np.zeros(len(t))
    return drive


def car_rows(x0: float, n_cars: int, pitch_m: float = 2.7, gap: int = -1) -> np.ndarray:
    """Two rows of identical parked cars (4 corners each) along x, either side of an
    aisle at y = 0: a perfectly repetitive constellation (but for car ``gap``, missing
    on one side)."""
    out = []
    for k in range(n_cars):
        cx = x0 + k * pitch_m
        for y in (5.0, -5.0):
            if k == gap and y > 0:
                continue
            s = 1.0 if y > 0 else -1.0
            out += [(cx - 0.9, y), (cx + 0.9, y), (cx - 0.9, y + s * 4.5), (cx + 0.9, y + s * 4.5)]
    return np.array(out)


def detections(trial: SyntheticTrial, rng: np.random.Generator, p_detect: float
               ) -> list[tuple[np.ndarray, np.ndarray]]:
    """Each scan's observations, each kept with probability ``p_detect`` (the CSS
    extractor sees a few of the corners in view, not all of them)."""
    out = []
    for r, b in zip(trial.obs_range_m, trial.obs_bearing_rad, strict=True):
        keep = rng.random(len(r)) < p_detect
        out.append((r[keep], b[keep]))
    return out


def dead_reckoned(trial: SyntheticTrial) -> np.ndarray:
    """(S, 3) odometry-frame pose at each scan (the trial's measured controls)."""
    from protocol.kinematics import laser_euler_step

    x = np.zeros(3)
    out = np.zeros((len(trial.scan_t_ns), 3))
    k = 0
    t_prev = int(trial.odom_t_ns[0])
    u = (0.0, 0.0)
    for s, ts in enumerate(trial.scan_t_ns):
        while k < len(trial.odom_t_ns) and trial.odom_t_ns[k] <= ts:
            x = laser_euler_step(x, u[0], u[1], (trial.odom_t_ns[k] - t_prev) / 1e9, GEOM)
            t_prev = int(trial.odom_t_ns[k])
            u = (float(trial.speed_mps[k]), float(trial.steer_rad[k]))
            k += 1
        out[s] = laser_euler_step(x, u[0], u[1], (ts - t_prev) / 1e9, GEOM)
    return out


def test_rigid_fit_recovers_a_transform_and_pair_table_finds_lengths() -> None:
    rng = np.random.default_rng(1)
    src = rng.uniform(-10, 10, (12, 2))
    th, t = 0.7, np.array([3.0, -2.0])
    c, s = math.cos(th), math.sin(th)
    dst = src @ np.array([[c, s], [-s, c]]) + t
    th_fit, t_fit = rigid_fit(src, dst, np.ones(12))
    assert th_fit == pytest.approx(th, abs=1e-12) and np.allclose(t_fit, t, atol=1e-12)
    table = PairTable(MapView.from_arrays(src), max_pair_m=40.0, min_pair_m=0.0)
    assert len(table) == 12 * 11 // 2
    d01 = float(np.hypot(*(src[0] - src[1])))
    i, j = table.matching(d01, 1e-9)
    assert {(int(a), int(b)) for a, b in zip(i, j, strict=True)} == {(0, 1)}


def test_search_finds_the_pose_in_a_random_map_from_an_arbitrary_odometry_frame() -> None:
    """Any odometry origin: the transform found puts the vehicle at its true pose."""
    rng = np.random.default_rng(3)
    lms = rng.uniform([-60, -40], [60, 40], (150, 2))
    x0 = np.array([-30.0, 4.0, 0.3])
    trial = make_trial(rng, lms, straight(3.0), 8.0, x0, GEOM, PROCESS, OBS)
    obs = detections(trial, rng, 0.4)
    odo = dead_reckoned(trial)
    shift = np.array([123.0, -77.0, 2.0])  # the odometry frame is anywhere
    c, s = math.cos(shift[2]), math.sin(shift[2])
    odo_f = np.column_stack([c * odo[:, 0] - s * odo[:, 1] + shift[0],
                             s * odo[:, 0] + c * odo[:, 1] + shift[1], odo[:, 2] + shift[2]])
    rl = Relocalizer()
    rl.set_map(MapView.from_arrays(lms, version=1))
    fix = None
    for k, (r, b) in enumerate(obs):
        fix = rl.observe(int(trial.scan_t_ns[k]), odo_f[k], np.column_stack([r, b]))
        if fix is not None:
            break
    assert fix is not None, rl.stats
    truth = trial.truth_scan[k]
    assert float(np.hypot(*(fix.pose[:2] - truth[:2]))) < 0.3
    assert abs(wrap_angle(float(fix.pose[2] - truth[2]))) < math.radians(2.0)
    assert trial.scan_t_ns[k] / 1e9 < 5.0  # within 5 s of driving
    # the covariance it offers covers the error (3 sigma)
    assert float(np.hypot(*(fix.pose[:2] - truth[:2]))) < 3.0 * math.sqrt(fix.cov[0, 0])


def test_repetitive_rows_of_cars_are_refused_until_something_differs() -> None:
    """Rows of identical cars: a shift by a multiple of the car pitch explains the
    constellation as well as the truth, so no fix is offered along them (20 m range:
    the row ends stay out of view); three poles in the aisle break the symmetry, and
    the fix offered once they are in view is the true place."""
    rng = np.random.default_rng(5)
    poles = np.array([[70.0, 2.0], [72.5, -1.5], [75.0, 1.0]])
    lms = np.vstack([car_rows(0.0, 50), poles])  # 135 m of identical cars, then poles
    x0 = np.array([40.0, 0.0, 0.0])
    trial = make_trial(rng, lms, straight(4.0), 10.0, x0, GEOM, PROCESS, OBS, max_range_m=20.0)
    obs = detections(trial, rng, 0.12)
    odo = dead_reckoned(trial)
    rl = Relocalizer()
    rl.set_map(MapView.from_arrays(lms, version=1))
    first = None
    for k, (r, b) in enumerate(obs):
        fix = rl.observe(int(trial.scan_t_ns[k]), odo[k], np.column_stack([r, b]))
        if fix is not None:
            first = (k, fix)
            break
    assert rl.stats.rejected_margin > 10  # the aliases were seen and refused
    assert first is not None, "never relocalized, even with the poles in view"
    k, fix = first
    truth = trial.truth_scan[k]
    assert truth[0] > poles[0, 0] - 20.0  # not before the poles came within range
    assert float(np.hypot(*(fix.pose[:2] - truth[:2]))) < 0.5


def synthetic_localizer(lms: np.ndarray, **kw: object) -> Localizer:
    cfg = LocalizerConfig(geometry=GEOM, process_noise=PROCESS, observation_noise=OBS,
                          reorder_window_s=0.0, start_trusted=False, initial_pose=(0.0, 0.0, 0.0),
                          **kw)  # type: ignore[arg-type]
    return Localizer(cfg, map_view=MapView.from_arrays(lms, version=1), relocalizer=Relocalizer())


def feed(loc: Localizer, trial: SyntheticTrial, obs: list[tuple[np.ndarray, np.ndarray]]
         ) -> list[tuple[float, str, str, float, tuple[str, ...]]]:
    """(t_s, status, reason, position error, flags) after each scan."""
    out = []
    k = 0
    for s, ts in enumerate(trial.scan_t_ns):
        while k < len(trial.odom_t_ns) and trial.odom_t_ns[k] <= ts:
            loc.handle(int(trial.odom_t_ns[k]), "odometry", OdometryInput(
                int(trial.odom_t_ns[k]), float(trial.speed_mps[k]), float(trial.steer_rad[k]),
                is_encoder_wheel=False))
            k += 1
        r, b = obs[s]
        e = loc.handle(int(ts), "landmarks", LandmarksInput(int(ts), r, b))[-1]
        err = float(np.hypot(*(e.pose[:2] - trial.truth_scan[s][:2])))
        out.append((ts / 1e9, e.status, e.status_reason, err, e.flags))
    return out


def test_untrusted_start_is_lost_then_relocalizing_then_verified_tracking() -> None:
    rng = np.random.default_rng(11)
    lms = rng.uniform([-60, -40], [60, 40], (150, 2))
    trial = make_trial(rng, lms, straight(3.0), 10.0, np.array([-30.0, 4.0, 0.3]), GEOM,
                       PROCESS, OBS)
    obs = detections(trial, rng, 0.4)
    # without a map it cannot search: lost, never tracking
    blind = Localizer(replace(synthetic_localizer(lms).config), relocalizer=Relocalizer())
    assert blind.status == "lost" and blind.status_reason == "no_trusted_pose"
    trace = feed(blind, trial, obs)
    assert {s for _, s, _, _, _ in trace} == {"lost"}
    loc = synthetic_localizer(lms)
    trace = feed(loc, trial, obs)
    statuses = [s for _, s, _, _, _ in trace]
    first_track = statuses.index("tracking")
    assert set(statuses[:first_track]) == {"relocalizing"}
    found = next(i for i, t in enumerate(trace) if "relocalized" in t[4])
    verified = next(i for i, t in enumerate(trace) if "relocalization_verified" in t[4])
    assert found < verified == first_track
    assert verified - found == loc.reloc.params.verify_scans if loc.reloc else False
    assert {r for _, s, r, _, _ in trace[found:verified]} == {"verifying"}
    assert trace[first_track][0] < 5.0
    assert max(e for _, s, _, e, _ in trace if s == "tracking") < 0.3


def test_a_wrong_fix_fails_the_ekf_check_and_the_search_resumes() -> None:
    """An offered pose the EKF gate does not confirm is rejected (not tracking)."""
    from services.localizer.relocalize import Fix, Hypothesis

    rng = np.random.default_rng(12)
    lms = rng.uniform([-60, -40], [60, 40], (150, 2))
    trial = make_trial(rng, lms, straight(3.0), 10.0, np.array([-30.0, 4.0, 0.3]), GEOM,
                       PROCESS, OBS)
    obs = detections(trial, rng, 0.4)

    class Liar(Relocalizer):
        """Offers a pose 3 m off at its second scan, then searches honestly."""

        lied = False

        def observe(self, stamp_ns, pose_odo, z, prior=None):  # type: ignore[no-untyped-def]
            if not self.lied and stamp_ns > 3e8:
                self.lied = True
                truth = trial.truth_scan[int(np.searchsorted(trial.scan_t_ns, stamp_ns))]
                bad = truth + np.array([3.0, 0.0, 0.0])
                h = Hypothesis(0.0, np.zeros(2), 9, 9, 1.0, 0.1)
                return Fix(int(stamp_ns), bad, np.diag([0.05, 0.05, 1e-3]), h, 0)
            return super().observe(stamp_ns, pose_odo, z, prior)

    cfg = synthetic_localizer(lms).config
    loc = Localizer(cfg, map_view=MapView.from_arrays(lms, version=1), relocalizer=Liar())
    trace = feed(loc, trial, obs)
    rejected = next(i for i, t in enumerate(trace) if "relocalization_rejected" in t[4])
    assert all(s != "tracking" for _, s, _, _, _ in trace[:rejected + 1])
    assert loc.stats.verify_failed == 1
    track = [e for _, s, _, e, _ in trace if s == "tracking"]
    assert track and max(track) < 0.3  # then the honest search found the true pose


def test_lost_while_tracking_searches_and_recovers_without_a_set_pose() -> None:
    """A kidnapped vehicle (odometry that says it stood still while it drove 20 m):
    the filter goes lost, the relocalizer finds the true pose, tracking again."""
    rng = np.random.default_rng(13)
    lms = rng.uniform([-80, -40], [80, 40], (200, 2))
    trial = make_trial(rng, lms, straight(3.0), 30.0, np.array([-60.0, 0.0, 0.0]), GEOM,
                       PROCESS, OBS)
    obs = detections(trial, rng, 0.4)
    kidnap = (trial.odom_t_ns > 8e9) & (trial.odom_t_ns < 15e9)
    trial = replace(trial, speed_mps=np.where(kidnap, 0.0, trial.speed_mps))
    loc = synthetic_localizer(lms)
    loc = Localizer(replace(loc.config, start_trusted=True,
                            initial_pose=tuple(trial.truth_odom[0])),  # type: ignore[arg-type]
                    map_view=MapView.from_arrays(lms, version=1), relocalizer=Relocalizer())
    trace = feed(loc, trial, obs)
    assert trace[20][1] == "tracking"
    after = [t for t in trace if t[0] > 16.0]
    assert any(s == "relocalizing" for t, s, _, _, _ in trace if 8.0 < t < 30.0)
    assert after[-1][1] == "tracking" and after[-1][3] < 0.3
    assert loc.stats.relocalized >= 1 and loc.stats.set_poses == 0


@pytest.mark.parametrize(("case_name", "p50_limit_s"), [("acfr12", 13.6), ("paper_trial", 4.4)])
def test_relocalization_bench_short_form(case_name: str, p50_limit_s: float) -> None:
    """bench/relocalize.py's measurement on a few random starts: every start
    relocalizes within the 30 s of driving a start is given, none is accepted at a wrong
    place, and the median driving time is at most 2x the bench's over 100 starts (ACFR
    map 1 -> run 2: 6.8 s; paper_trial: 2.2 s)."""
    from protocol.paths import DATA_DIR
    from services.evaluation.relocalize import (
        acfr_case,
        random_starts,
        run_start,
        sim_case,
        summarize,
    )

    case = acfr_case(DATA_DIR, 1, 2) if case_name == "acfr12" else sim_case(case_name)
    rng = np.random.default_rng(2)
    results = [run_start(case, int(t0), rng) for t0 in random_starts(case, 6, rng)]
    s = summarize(case.name, results)
    assert s.wrong == 0, results
    assert s.relocalized == s.starts == 6, results
    assert s.drive_s_p50 <= p50_limit_s, results
    assert s.worst_m < 1.0
    # every start is counted in or out of reach, from what the extractor reported
    assert all(r.landmarks_5s >= 0 for r in results)
    assert s.out_of_reach == sum(r.landmarks_5s < 3 for r in results)


@pytest.mark.parametrize("known_roughly", [True, False])
def test_a_restart_too_long_to_trust_searches_near_its_bridged_pose(known_roughly: bool) -> None:
    """Twin lots: the same constellation 100 m apart, so the whole-map search can never
    tell them apart (it must not accept). A restart whose bridged pose is too wide to
    trust (3 s without odometry at 3 m/s: std above lost_pos_std_m) is still known to
    a few metres: the search keeps to that region, where there is no twin, and
    relocalizes at the right lot; the same restart with a checkpoint that was not
    trusted (no prior) stays relocalizing."""
    from services.localizer.checkpoint import Checkpoint

    rng = np.random.default_rng(21)
    lot = rng.uniform([0.0, -15.0], [40.0, 15.0], (35, 2))
    lms = np.vstack([lot, lot + np.array([100.0, 0.0])])
    x0 = np.array([2.0, 0.5, 0.0])
    trial = make_trial(rng, lms, straight(3.0), 8.0, x0, GEOM, PROCESS, OBS)
    obs = detections(trial, rng, 0.6)
    loc = synthetic_localizer(lms)
    before = x0 - np.array([9.0, 0.0, 0.0])  # where it was 3 s before, driving at 3 m/s
    loc.resume(Checkpoint(int(trial.odom_t_ns[0]) - 3_000_000_000, before,
                          np.diag([0.05**2, 0.05**2, math.radians(1.0) ** 2]),
                          "tracking" if known_roughly else "lost", speed_mps=3.0))
    trace = feed(loc, trial, obs)
    statuses = [s for _, s, _, _, _ in trace]
    assert statuses[0] == "relocalizing"  # bridged, but too wide to trust
    if not known_roughly:
        assert "tracking" not in statuses  # twins: no margin, never accepted
        assert loc.stats.relocalized == 0
        return
    first = statuses.index("tracking")
    assert trace[first][0] < 5.0
    assert max(e for _, s, _, e, _ in trace if s == "tracking") < 0.3


def test_a_pose_too_uncertain_to_match_after_an_odometry_gap_is_found_near_itself() -> None:
    """A gateway restart while driving among dense landmarks: 2 s without odometry or
    scans leave a trusted pose with a std of about a metre, where the EKF gate holds
    several landmarks at once and matches none (ambiguous). The search near the pose
    (its covariance as the prior) finds it, the EKF verifies it, and it tracks again
    sooner than the EKF untangles it alone, at the right place."""
    rng = np.random.default_rng(23)
    lms = rng.uniform([-70.0, -30.0], [70.0, 30.0], (420, 2))
    x0 = np.array([-50.0, 0.3, 0.0])
    trial = make_trial(rng, lms, straight(3.0), 14.0, x0, GEOM, PROCESS, OBS)
    obs = detections(trial, rng, 0.5)
    gap = (5.0e9, 7.0e9)
    keep_o = (trial.odom_t_ns < gap[0]) | (trial.odom_t_ns > gap[1])
    keep_s = (trial.scan_t_ns < gap[0]) | (trial.scan_t_ns > gap[1] + 1e8)  # odometry first
    trial = replace(trial, odom_t_ns=trial.odom_t_ns[keep_o], speed_mps=trial.speed_mps[keep_o],
                    steer_rad=trial.steer_rad[keep_o], scan_t_ns=trial.scan_t_ns[keep_s],
                    obs_range_m=[r for r, k in zip(trial.obs_range_m, keep_s, strict=True) if k],
                    obs_bearing_rad=[b for b, k in zip(trial.obs_bearing_rad, keep_s, strict=True)
                                     if k],
                    truth_scan=trial.truth_scan[keep_s])
    obs = [o for o, k in zip(obs, keep_s, strict=True) if k]
    loc = synthetic_localizer(lms)
    loc = Localizer(replace(loc.config, start_trusted=True,
                            initial_pose=tuple(trial.truth_odom[0])),  # type: ignore[arg-type]
                    map_view=MapView.from_arrays(lms, version=1), relocalizer=Relocalizer())
    trace = feed(loc, trial, obs)
    before = [t for t in trace if t[0] < gap[0] / 1e9]
    after = [t for t in trace if t[0] > gap[1] / 1e9]
    assert before[-1][1] == "tracking"
    assert after[0][1] != "tracking"  # no match: every observation is ambiguous
    back = next(t for t in after if t[1] == "tracking")
    # 1.6 s; the EKF alone, without the search, needs 3.0 s to untangle it
    assert back[0] - gap[1] / 1e9 < 2.5
    assert loc.stats.relocalized >= 1 and loc.stats.verify_failed == 0
    assert max(e for t, s, _, e, _ in after if s == "tracking") < 0.3


def _bank_only() -> RelocParams:
    """The hypothesis bank on, the windowed vote's own offer made impossible (a margin
    no search reaches): every fix then comes from the bank."""
    return RelocParams(bank=True, margin_inliers=1e6)


def test_the_bank_alone_finds_the_pose_in_a_random_map() -> None:
    """Hypotheses tracked scan by scan (services/localizer/hypbank.py) and tested
    against each other: the fix is the true place, within 5 s of driving."""
    rng = np.random.default_rng(3)
    lms = rng.uniform([-60, -40], [60, 40], (150, 2))
    x0 = np.array([-30.0, 4.0, 0.3])
    trial = make_trial(rng, lms, straight(3.0), 8.0, x0, GEOM, PROCESS, OBS)
    obs = detections(trial, rng, 0.4)
    odo = dead_reckoned(trial)
    rl = Relocalizer(_bank_only())
    rl.set_map(MapView.from_arrays(lms, version=1))
    fix = None
    for k, (r, b) in enumerate(obs):
        fix = rl.observe(int(trial.scan_t_ns[k]), odo[k], np.column_stack([r, b]))
        if fix is not None:
            break
    assert fix is not None and rl.stats.bank_offered == 1, rl.stats
    truth = trial.truth_scan[k]
    assert float(np.hypot(*(fix.pose[:2] - truth[:2]))) < 0.3
    assert abs(wrap_angle(float(fix.pose[2] - truth[2]))) < math.radians(2.0)
    assert trial.scan_t_ns[k] / 1e9 < 5.0
    assert fix.hypothesis.score >= rl.params.bank_llr_bound  # the ratio it passed


def test_the_bank_refuses_identical_rows_of_cars() -> None:
    """Along identical rows a shift by the car pitch explains every scan as well as
    the truth: no fix. Two guards hold it (the test fails only without both): the
    aliases of comparable fit outnumber what the bank tracks, and between tracked ones
    the likelihood ratio stays below the bound."""
    rng = np.random.default_rng(5)
    lms = car_rows(0.0, 50)
    x0 = np.array([40.0, 0.0, 0.0])
    trial = make_trial(rng, lms, straight(4.0), 8.0, x0, GEOM, PROCESS, OBS, max_range_m=20.0)
    obs = detections(trial, rng, 0.12)
    odo = dead_reckoned(trial)
    rl = Relocalizer(_bank_only())
    rl.set_map(MapView.from_arrays(lms, version=1))
    fixes = [rl.observe(int(trial.scan_t_ns[k]), odo[k], np.column_stack([r, b]))
             for k, (r, b) in enumerate(obs)]
    assert rl.bank is not None and len(rl.bank.members) >= 2  # the aliases were tracked
    assert all(f is None for f in fixes)


def test_out_of_reach_starts_are_counted_not_dropped() -> None:
    """A start that saw fewer than 3 landmarks in its first 5 s of driving counts as out
    of reach; a start with no truth to count from (-1) is in reach."""
    from services.evaluation.relocalize import StartResult, summarize

    rs = [StartResult(0.0, 3.0, 3.0, 0.1, False, 0, 7), StartResult(0.0, 9.0, 9.0, 0.1, False, 0, 2),
          StartResult(0.0, math.nan, math.nan, math.nan, False, 0, 0),
          StartResult(0.0, 4.0, 4.0, 0.1, False, 0, -1, 0.7)]
    s = summarize("x", rs)
    assert (s.starts, s.out_of_reach, s.within_5s, s.within_5s_in_reach) == (4, 2, 2, 2)
    assert s.closest_wrong_margin == 0.7 and math.isnan(s.closest_wrong_llr)
