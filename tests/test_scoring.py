"""The one scorer (services/scoring/metrics.py): every metric on hand-built runs with
known answers, the legacy ``--json`` keys, the docs table, and the one replay loop."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from services.scoring.metrics import (
    ALIASES,
    LOST_ERROR_M,
    METRIC_NAMES,
    METRICS,
    RunRecord,
    Track,
    Truth,
    metrics_markdown,
    moving_mask,
    rigid_fit,
    score,
)

NS = 1_000_000_000
DOCS = Path(__file__).resolve().parent.parent / "docs" / "scoring.md"


def line_truth(n: int = 101, speed_mps: float = 2.0, rate_hz: float = 10.0) -> Truth:
    """A straight drive east at ``speed_mps``, heading 0, ``rate_hz`` samples."""
    t = (np.arange(n) * (NS / rate_hz)).astype(np.int64)
    x = speed_mps * t / NS
    return Truth(t, np.stack([x, np.zeros(n)], axis=1), np.zeros(n), np.full(n, 0.01))


def track_at(truth: Truth, err: np.ndarray, sigma: tuple[float, float, float],
             status: str = "tracking") -> Track:
    """A track on the truth stamps = truth + err (N, 3), constant diagonal covariance."""
    n = len(truth)
    pose = np.column_stack([truth.xy_m, truth.phi_rad]) + err
    cov = np.tile(np.diag(np.square(sigma)), (n, 1, 1))
    return Track(truth.stamp_ns.copy(), pose, cov, np.full(n, status, "<U16"),
                 np.zeros(n, bool), np.full(n, np.nan), np.zeros(n, np.int64))


def test_constant_error_position_heading_and_consistency() -> None:
    truth = line_truth()
    err = np.tile([0.03, -0.04, math.radians(0.5)], (len(truth), 1))
    v = score(RunRecord(track_at(truth, err, (0.05, 0.05, math.radians(1.0))), truth)).values
    assert v["truth_samples"] == len(truth) == v["headings_scored"]
    for k in ("rms_pos_m", "p95_pos_m", "max_pos_m"):
        assert v[k] == pytest.approx(0.05)
    assert v["rms_heading_deg"] == pytest.approx(0.5)
    assert v["max_heading_deg"] == pytest.approx(0.5)
    assert v["max_heading_moving_deg"] == pytest.approx(0.5)  # 2 m/s: always moving
    for k in ("within_2sigma_x", "within_2sigma_y", "within_2sigma_phi", "within_2sigma_xy",
              "within_2sigma_worst"):
        assert v[k] == 1.0
    assert v["mean_nees_pos"] == pytest.approx(0.6**2 + 0.8**2)
    assert v["mean_nees_pose"] == pytest.approx(0.6**2 + 0.8**2 + 0.5**2)
    assert (v["nees_mean"], v["nees_dof"]) == (pytest.approx(1.25), 3.0)
    assert v["nees_pos_band_lo"] < 2.0 < v["nees_pos_band_hi"]
    assert v["mean_pos_std_m"] == pytest.approx(0.05)
    assert v["rigid_rotation_deg"] == 0.0 and v["rigid_translation_m"] == 0.0


def test_two_sigma_shares_per_axis_jointly_and_worst() -> None:
    truth = line_truth(n=100)
    err = np.zeros((100, 3))
    err[:30, 0] = 0.25  # x outside 2 sigma (0.2) on 30 samples
    err[20:60, 1] = -0.25  # y outside on 40 samples, 10 of them with x
    v = score(RunRecord(track_at(truth, err, (0.1, 0.1, 0.1)), truth)).values
    assert v["within_2sigma_x"] == pytest.approx(0.70)
    assert v["within_2sigma_y"] == pytest.approx(0.60)
    assert v["within_2sigma_phi"] == 1.0
    assert v["within_2sigma_xy"] == pytest.approx(0.40)  # 100 - 30 - 40 + 10
    assert v["within_2sigma_worst"] == pytest.approx(0.60)


def test_p95_rms_and_max_of_a_known_spread() -> None:
    truth = line_truth(n=101)
    err = np.zeros((101, 3))
    err[:, 1] = np.linspace(0.0, 1.0, 101)  # 0, 1 cm, ..., 1 m
    v = score(RunRecord(track_at(truth, err, (1.0, 1.0, 1.0)), truth)).values
    assert v["max_pos_m"] == pytest.approx(1.0)
    assert v["p95_pos_m"] == pytest.approx(0.95)
    assert v["rms_pos_m"] == pytest.approx(math.sqrt(np.mean(np.linspace(0, 1, 101) ** 2)))


def test_heading_while_moving_and_unknown_truth_heading() -> None:
    # 5 s standing, then 5 s at 2 m/s; a 3 deg heading error only while standing.
    t = (np.arange(101) * NS / 10).astype(np.int64)
    x = np.where(t < 5 * NS, 0.0, 2.0 * (t - 5 * NS) / NS)
    truth = Truth(t, np.stack([x, np.zeros(101)], axis=1), np.zeros(101), np.zeros(101))
    moving = moving_mask(truth)
    assert not moving[:49].any() and moving[52:].all()
    err = np.zeros((101, 3))
    err[t < 5 * NS, 2] = math.radians(3.0)
    err[t >= 5 * NS, 2] = math.radians(1.0)
    s = score(RunRecord(track_at(truth, err, (1.0, 1.0, 1.0)), truth))
    assert s["max_heading_deg"] == pytest.approx(3.0)
    assert s["max_heading_moving_deg"] == pytest.approx(1.0)
    assert s["rms_heading_moving_deg"] == pytest.approx(1.0)
    assert s["rms_heading_deg"] > 2.0
    # Without a truth heading (RTK GPS): no heading metric, position NEES is nees_mean.
    blind = Truth(truth.stamp_ns, truth.xy_m, np.full(101, np.nan), truth.sigma_m)
    b = score(RunRecord(track_at(blind, np.nan_to_num(err), (1.0, 1.0, 1.0)), blind)).values
    assert b["headings_scored"] == 0 and math.isnan(b["max_heading_deg"])
    assert math.isnan(b["within_2sigma_phi"]) and b["nees_dof"] == 2.0


def test_mask_scores_in_map_and_out_of_map_stretches_apart() -> None:
    truth = line_truth(n=100)
    err = np.zeros((100, 3))
    err[:60, 0] = 0.1
    err[60:, 0] = 0.8
    rec = RunRecord(track_at(truth, err, (0.2, 0.2, 0.1)), truth)
    in_map = np.arange(100) < 60
    a, b = score(rec, mask=in_map).values, score(rec, mask=~in_map).values
    assert (a["truth_samples"], a["max_pos_m"], a["within_2sigma_x"]) == (60, pytest.approx(0.1), 1.0)
    assert (b["truth_samples"], b["max_pos_m"], b["within_2sigma_x"]) == (40, pytest.approx(0.8), 0.0)
    with pytest.raises(ValueError, match="one entry per truth sample"):
        score(rec, mask=np.ones(3, bool))


def test_nis_per_dof_weighted_by_landmarks_and_by_scan() -> None:
    truth = line_truth(n=5)
    tr = track_at(truth, np.zeros((5, 3)), (0.1, 0.1, 0.1))
    updated = np.array([True, True, True, False, False])
    nis = np.array([2.0, 6.0, np.nan, np.nan, np.nan])  # mean per landmark of each update
    matched = np.array([1, 3, 0, 0, 0])
    tr = Track(tr.stamp_ns, tr.pose, tr.cov, tr.status, updated, nis, matched)
    v = score(RunRecord(tr, truth, scans=4)).values
    assert v["mean_nis"] == pytest.approx((2.0 * 1 + 6.0 * 3) / 4)
    assert v["nis_per_dof"] == pytest.approx(5.0 / 2)
    assert v["nis_per_dof_scan_weighted"] == pytest.approx((2.0 + 6.0) / 2 / 2)
    assert (v["update_poses"], v["corrected_updates"], v["landmark_updates"]) == (3, 2, 4)
    assert v["scans"] == 4 and v["matched_per_scan"] == pytest.approx(1.0)
    assert v["matched_per_update"] == pytest.approx(2.0)
    assert score(RunRecord(tr, truth)).values["scans"] == 3  # unknown: the update poses


def test_status_times_and_reasons() -> None:
    t = np.array([0, 1, 3, 6, 10], dtype=np.int64) * NS
    st = np.array(["dead_reckoning", "tracking", "tracking", "lost", "tracking"])
    reason = np.array(["start", "matching", "matching", "no_match", "matching"])
    n = len(t)
    tr = Track(t, np.zeros((n, 3)), np.tile(np.eye(3), (n, 1, 1)), st, np.zeros(n, bool),
               np.full(n, np.nan), np.zeros(n, np.int64), reason=reason)
    s = score(RunRecord(tr, Truth.empty()))
    assert s.status_s == {"tracking": 5.0, "dead_reckoning": 1.0, "lost": 4.0, "relocalizing": 0.0}
    assert s.status_reason_s == {"dead_reckoning:start": 1.0, "tracking:matching": 5.0,
                                 "lost:no_match": 4.0}
    assert (s["tracking_s"], s["lost_s"], s["dead_reckoning_s"], s["duration_s"]) == (5, 4, 1, 10)
    assert s["poses"] == 5 and s["truth_samples"] == 0 and math.isnan(s["rms_pos_m"])
    assert s.to_json("eval")["status_s"] == s.to_json()["status_reason_s"]


def test_lost_precision_and_recall_against_truth() -> None:
    truth = line_truth(n=100)
    err = np.zeros((100, 3))
    err[40:60, 0] = 1.0  # truly lost by error (> 0.5 m) on 40..59
    err[70:75, 1] = 0.35  # truly lost by sigma (> 3 x 0.1 m), below 0.5 m
    tr = track_at(truth, err, (0.1, 0.1, 0.1))
    status = np.full(100, "tracking", "<U16")
    status[45:65] = "lost"  # 15 right (45..59), 5 false alarms (60..64)
    tr = Track(tr.stamp_ns, tr.pose, tr.cov, status, tr.updated, tr.nis, tr.matched)
    v = score(RunRecord(tr, truth)).values
    assert LOST_ERROR_M == 0.5
    assert (v["truly_lost"], v["lost_claimed"]) == (25, 20)
    assert v["lost_precision"] == pytest.approx(15 / 20)
    assert v["lost_recall"] == pytest.approx(15 / 25)
    ok = score(RunRecord(track_at(truth, np.zeros((100, 3)), (0.1, 0.1, 0.1)), truth)).values
    assert (ok["lost_precision"], ok["lost_recall"]) == (1.0, 1.0)  # nothing to claim or miss


def test_rigid_alignment_removes_a_rotation_and_a_translation() -> None:
    # A curved path; the estimate is the truth rotated by 3 deg and shifted (2, -1) m.
    t = (np.arange(200) * NS / 10).astype(np.int64)
    a = np.linspace(0.0, math.pi, 200)
    xy = np.stack([30 * np.cos(a), 30 * np.sin(a)], axis=1)
    phi = a + math.pi / 2
    truth = Truth(t, xy, np.arctan2(np.sin(phi), np.cos(phi)), np.zeros(200))
    th = math.radians(3.0)
    R = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    est_xy = xy @ R.T + np.array([2.0, -1.0])
    err = np.column_stack([est_xy - xy, np.full(200, th)])
    rec = RunRecord(track_at(truth, err, (0.05, 0.05, 0.01)), truth)
    raw, fit = score(rec).values, score(rec, rigid=True).values
    assert raw["max_pos_m"] > 2.0
    assert fit["max_pos_m"] == pytest.approx(0.0, abs=1e-9)
    assert fit["max_heading_deg"] == pytest.approx(0.0, abs=1e-9)
    assert fit["rigid_rotation_deg"] == pytest.approx(-3.0)
    assert fit["within_2sigma_xy"] == 1.0
    f = rigid_fit(est_xy, xy)
    assert math.degrees(f.theta_rad) == pytest.approx(-3.0)


def test_every_metric_is_computed_and_legacy_keys_alias_one_value() -> None:
    truth = line_truth()
    err = np.tile([0.1, 0.0, 0.01], (len(truth), 1))
    s = score(RunRecord(track_at(truth, err, (0.1, 0.1, 0.1)), truth))
    assert tuple(s.values) == METRIC_NAMES
    assert len(set(METRIC_NAMES)) == len(METRICS)
    for command, table in ALIASES.items():
        j = s.to_json(command)
        for legacy, name in table.items():
            assert name in METRIC_NAMES, (command, name)
            assert j[legacy] == j[name]
        view = s.view(command)
        for legacy, name in table.items():
            assert np.array_equal([getattr(view, legacy)], [s.values[name]], equal_nan=True)
    assert s.view("demo").peak_pos_m == s["max_pos_m"] == pytest.approx(0.1)
    assert s.to_json("demo")["within_2sigma_axes"] == {"x": 1.0, "y": 1.0, "phi": 1.0}


def test_docs_scoring_md_holds_the_generated_table() -> None:
    text = DOCS.read_text()
    begin, end = "<!-- metrics: begin -->\n", "<!-- metrics: end -->"
    assert begin in text and end in text, "docs/scoring.md lost its generated section"
    got = text.split(begin, 1)[1].split(end, 1)[0]
    assert got == metrics_markdown(), (
        "docs/scoring.md drifted from services/scoring/metrics.py: regenerate with "
        "python -m services.scoring.metrics > the section between the markers")


@pytest.fixture(scope="module")
def short_trial() -> object:
    from dataclasses import replace

    from hw_sim.scenario import load_scenario
    from hw_sim.sim import simulate

    return simulate(replace(load_scenario(), duration_s=6.0))


def test_replay_persistence_switch_is_the_extractor_service(short_trial: object) -> None:
    """persistence=True runs the live extractor's core; with k = n = 1 it keeps every
    point, so it gives exactly the per-scan CSS features; with the defaults (k of n) a
    subset of them."""
    from dataclasses import replace

    from services.extractor.params import CssParams
    from services.scoring.replay import ExtractorChoice, RunInputs, extract_features

    inputs = RunInputs.from_sim(short_trial)  # type: ignore[arg-type]
    per_scan = extract_features(inputs, ExtractorChoice(persistence=False).make())
    one_of_one = extract_features(inputs, ExtractorChoice(
        persistence=True, params=replace(CssParams(), persist_k=1, persist_n=1)).make())
    k_of_n = extract_features(inputs, ExtractorChoice(persistence=True).make())
    assert len(per_scan) == len(one_of_one) == inputs.scans > 20
    for a, b, c in zip(per_scan, one_of_one, k_of_n, strict=True):
        assert a is not None and b is not None and c is not None
        assert np.allclose(a.range_m, b.range_m, atol=1e-5)  # float32 on the wire
        assert np.allclose(a.bearing_rad, b.bearing_rad, atol=1e-6)
        assert np.array_equal(a.kind, b.kind)
        assert len(c.range_m) <= len(a.range_m)
    assert sum(len(c.range_m) for c in k_of_n) < sum(len(a.range_m) for a in per_scan)
    with pytest.raises(ValueError, match="features=css"):
        ExtractorChoice("simple", persistence=True).make()


def test_replay_gives_a_scored_run_record(short_trial: object) -> None:
    """The replay loop over a simulated run: one update per scan, every odometry pose,
    and the record scores against the simulator's truth."""
    from services.localizer.core import Localizer, LocalizerConfig
    from services.localizer.mapview import MapView
    from services.scoring.replay import RunInputs, replay

    run = short_trial
    x0 = run.odom_pose[0]  # type: ignore[attr-defined]
    cfg = LocalizerConfig(initial_pose=(float(x0[0]), float(x0[1]), float(x0[2])),
                          reorder_window_s=0.0)
    inputs = RunInputs.from_sim(run)  # type: ignore[arg-type]
    truth = Truth.from_poses(run.gps_t_ns, run.gps_true)  # type: ignore[attr-defined]
    rec = replay(inputs, Localizer(cfg, map_view=MapView.empty()), truth=truth)
    v = score(rec).values
    assert rec.scans == inputs.scans == v["update_poses"]
    assert v["poses"] == inputs.scans + len(inputs.odom_stamp_ns)
    assert v["truth_samples"] >= 0.9 * len(truth)
    # no map: dead reckoning from the true start, no landmark matched, error small but > 0
    assert v["landmark_updates"] == 0 and 0.0 < v["max_pos_m"] < 1.0


def test_observation_covariance_round_trips_to_range_bearing() -> None:
    """The replay's observations carry J R J^T in the laser frame; the innovations turn it
    back into the range/bearing R (isotropic case: range std, bearing std)."""
    from services.scoring.replay import cov_xy_of

    r, b = np.array([5.0, 12.0]), np.array([0.3, -1.1])
    R = np.diag([0.07**2, math.radians(0.7) ** 2])
    cov = cov_xy_of(r, b, R)
    for k in range(2):
        c, s = math.cos(b[k]), math.sin(b[k])
        Jinv = np.linalg.inv(np.array([[c, -r[k] * s], [s, r[k] * c]]))
        assert np.allclose(Jinv @ cov[k] @ Jinv.T, R)
