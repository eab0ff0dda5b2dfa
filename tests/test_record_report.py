"""Report: metrics (pure), landmark placement, and ``natnav report`` on a recording."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from protocol.messages import GroundTruth, Header, Pose, encode
from protocol.pose2d import wrap_angles as wrap_rad
from protocol.streams import key_for
from services.recorder.mcapio import RecordingWriter, read_recording
from services.recorder.report import cli, extract
from services.scoring.metrics import (
    TWO_SIGMA_SHARE,
    Observations,
    RunRecord,
    Track,
    Truth,
    align,
    innovations,
    nees_band,
    observed_world_xy,
    score,
)
from services.scoring.metrics import format_markdown as format_table
from tests.test_record_helpers import landmarks, map_reply

VID = "ute1"


def _track(t_ns: np.ndarray, pose: np.ndarray, sigma: tuple[float, float, float],
           status: str = "tracking") -> Track:
    k = len(t_ns)
    cov = np.tile(np.diag(np.square(sigma)), (k, 1, 1))
    return Track(t_ns.astype(np.int64), pose, cov, np.array([status] * k, dtype=object),
                 np.ones(k, bool), np.full(k, 4.0), np.full(k, 2, np.int64))


def _truth(t_ns: np.ndarray, xy: np.ndarray, phi: np.ndarray) -> Truth:
    return Truth(t_ns.astype(np.int64), xy, phi, np.full(len(t_ns), 0.02))


def summarize(track: Track, truth: Truth) -> dict[str, float]:
    """The report's metrics.json values of a track against a truth."""
    return score(RunRecord(track, truth)).to_json("report")


def test_constant_offset_gives_known_metrics() -> None:
    t = np.arange(100) * 100_000_000
    xy = np.stack([np.cos(t / 1e9), np.sin(t / 1e9)], axis=1) * 20.0
    phi = np.zeros(100)
    est = np.column_stack([xy + np.array([0.1, -0.3]), phi + 0.01])
    track = _track(t, est, (0.1, 0.1, 0.02))
    e = align(track, _truth(t, xy, phi))
    s = score(RunRecord(track, _truth(t, xy, phi)))
    assert len(e) == 100
    v = s.to_json("report")
    assert v["rms_pos_m"] == pytest.approx(math.hypot(0.1, 0.3))
    assert v["max_pos_m"] == pytest.approx(math.hypot(0.1, 0.3))
    assert v["within_2sigma_x"] == 1.0 and v["within_2sigma_y"] == 0.0
    assert v["within_2sigma_phi"] == 1.0
    assert v["rms_heading_deg"] == pytest.approx(math.degrees(0.01))
    assert v["mean_nees_pos"] == pytest.approx(1.0 + 9.0)
    assert v["mean_nees_pose"] == pytest.approx(1.0 + 9.0 + 0.25)
    assert v["mean_nis_per_dof"] == pytest.approx(2.0)  # mean NIS 4 per 2-dof landmark
    assert v["tracking_s"] == pytest.approx(9.9) and v["lost_s"] == 0.0
    table = format_table(s)
    assert "| rms_pos_m | 0.3162 | m |" in table and "| poses | 100 |  |" in table


def test_consistent_gaussian_errors_score_as_consistent() -> None:
    rng = np.random.default_rng(3)
    n = 6000
    t = np.arange(n) * 50_000_000
    sigma = (0.3, 0.5, 0.05)
    truth_xy = np.zeros((n, 2))
    est = np.column_stack([rng.normal(0, sigma[0], n), rng.normal(0, sigma[1], n),
                           rng.normal(0, sigma[2], n)])
    v = summarize(_track(t, est, sigma), _truth(t, truth_xy, np.zeros(n)))
    for axis in ("x", "y", "phi"):
        assert v[f"within_2sigma_{axis}"] == pytest.approx(TWO_SIGMA_SHARE, abs=0.015)
    assert v["nees_pos_band_lo"] < v["mean_nees_pos"] < v["nees_pos_band_hi"]
    assert v["mean_nees_pose"] == pytest.approx(3.0, abs=0.15)
    # An overconfident filter (sigma / 3) is caught.
    bad = summarize(_track(t, est, tuple(s / 3 for s in sigma)),  # type: ignore[arg-type]
                    _truth(t, truth_xy, np.zeros(n)))
    assert bad["within_2sigma_x"] < 0.6 and bad["mean_nees_pos"] > bad["nees_pos_band_hi"]


def test_align_interpolates_wraps_and_clips_to_the_track_span() -> None:
    t_est = np.array([0, 1_000_000_000, 2_000_000_000])
    est = np.array([[0.0, 0.0, math.pi - 0.1], [1.0, 2.0, -math.pi + 0.1], [2.0, 4.0, -math.pi + 0.3]])
    tr = _track(t_est, est, (1.0, 1.0, 1.0))
    t_gt = np.array([-500_000_000, 500_000_000, 1_500_000_000, 2_500_000_000])
    gt = _truth(t_gt, np.array([[0, 0], [0.5, 1.0], [1.5, 3.0], [9, 9]], float),
                np.array([0.0, math.pi, -math.pi + 0.2, 0.0]))
    e = align(tr, gt)
    assert list(e.stamp_ns) == [500_000_000, 1_500_000_000]  # outside the span: not scored
    assert np.allclose(e.err[:, :2], 0.0)
    assert np.allclose(e.err[:, 2], [0.0, 0.0], atol=1e-12)  # through the +-pi seam
    assert wrap_rad(np.array([3 * math.pi]))[0] == pytest.approx(-math.pi)
    lo, hi = nees_band(2, 100)
    assert lo < 2.0 < hi


def test_landmarks_to_world_uses_the_pose_at_the_scan() -> None:
    lm = landmarks(0)  # laser frame (1, .5), (2, -.5), (3, 0)
    t = lm.header.stamp_ns
    tr = _track(np.array([t - 10, t + 10]),
                np.array([[1.0, 2.0, math.pi / 2], [1.0, 2.0, math.pi / 2]]), (1, 1, 1))
    w = observed_world_xy(tr, Observations.from_landmarks([lm]))
    assert w.shape == (3, 2)
    assert w[2] == pytest.approx([1.0, 5.0])  # 3 m ahead while facing north
    assert w[0] == pytest.approx([0.5, 3.0])  # 0.5 m to the left = west


def test_innovations_from_the_prior_pose_match_the_map() -> None:
    map_xy = np.array([[10.0, 0.0], [0.0, 20.0], [-15.0, -15.0]])
    t_scan = 5_000_000_000
    prior = np.array([1.0, 2.0, 0.3])
    # The track: the prior (a prediction) just before and an updated pose AT the scan
    # stamp that must not be used; zero pose covariance so S = R.
    tr = Track(np.array([t_scan - 25_000_000, t_scan, t_scan], np.int64),
               np.array([prior, prior, prior + [5.0, 5.0, 0.5]]), np.zeros((3, 3, 3)),
               np.array(["tracking"] * 3, dtype=object), np.array([False, False, True]),
               np.full(3, np.nan), np.zeros(3, np.int64))
    d = map_xy - prior[:2]
    rng = np.hypot(d[:, 0], d[:, 1])
    brg = wrap_rad(np.arctan2(d[:, 1], d[:, 0]) - prior[2])
    obs_r = np.append(rng + np.array([0.10, -0.05, 0.0]), 7.0)  # + a point matching nothing
    obs_b = np.append(brg + np.array([0.0, 0.01, -0.02]), 0.0)
    s_m = 0.2
    cov = np.tile(np.eye(2) * s_m**2, (4, 1, 1))
    obs = Observations(np.array([t_scan]), [(obs_r, obs_b, cov)])
    inn = innovations(tr, obs, map_xy)
    assert len(inn) == 3  # the stray point is gated out
    assert inn.innov[:, 0] == pytest.approx([0.10, -0.05, 0.0], abs=1e-9)
    assert inn.innov[:, 1] == pytest.approx([0.0, 0.01, -0.02], abs=1e-9)
    # Isotropic R: range std s, bearing std s / r.
    assert inn.std[:, 0] == pytest.approx([s_m] * 3)
    assert inn.std[:, 1] == pytest.approx(s_m / obs_r[:3])
    m = score(RunRecord(tr, _truth(np.zeros(0), np.zeros((0, 2)), np.zeros(0)),
                        observations=obs, map_xy_m=map_xy))
    assert m.values["innovations"] == 3 and m.values["innov_within_2sigma_range"] == 1.0
    # No map: nothing to match.
    assert len(innovations(tr, obs, np.zeros((0, 2)))) == 0


def _recording(path: Path, n: int = 80) -> None:
    w = RecordingWriter(path)
    cov = np.diag([0.04, 0.04, 0.001])
    for i in range(n):
        t = 1_000_000_000 + i * 100_000_000
        x, y = 0.5 * i, 0.1 * i
        w.write(key_for("pose", VID), encode(Pose(
            Header(t, i, "localizer"), x + 0.05, y - 0.05, 0.2, cov, updated=i % 2 == 0,
            nis=3.0 if i % 2 == 0 else float("nan"), matched=2 if i % 2 == 0 else 0)), t)
        if i % 2 == 1:
            w.write(key_for("ground_truth", VID),
                    encode(GroundTruth(Header(t, i, "gps"), x, y, 0.2)), t)
        if i % 5 == 0:
            w.write(key_for("landmarks", VID), encode(landmarks(i)), t)
    w.write(key_for("map_update", VID), encode(map_reply()), 1)
    w.close()


def test_report_cli_writes_table_and_figures(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                             ) -> None:
    rec = tmp_path / "run.mcap"
    _recording(rec)
    out = tmp_path / "report"
    assert cli([str(rec), "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "| rms_pos_m |" in printed
    names = {p.name for p in out.iterdir()}
    assert names == {"metrics.md", "metrics.json", "path.png", "heading.png", "errors.png",
                     "innovations.png"}
    for png in ("path.png", "heading.png", "errors.png", "innovations.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert (out / png).stat().st_size > 10_000
    values = json.loads((out / "metrics.json").read_text())
    assert values["rms_pos_m"] == pytest.approx(math.hypot(0.05, 0.05))
    assert values["within_2sigma_x"] == 1.0
    assert values["truth_samples"] == 40  # odd i in 1..79, all inside the pose span
    data = extract(read_recording(rec).messages)
    # landmarks(i) is stamped i * 0.2 s: only i = 0, 5, ..., 35 fall in the 7.9 s track.
    assert len(data.map_xy_m) == 4 and len(data.observed_xy_m) == 8 * 3
    assert "finished" in (out / "metrics.md").read_text()


def test_report_cli_without_poses_fails(tmp_path: Path) -> None:
    rec = tmp_path / "empty.mcap"
    RecordingWriter(rec).close()
    assert cli([str(rec), "-o", str(tmp_path / "r")]) == 1
    assert cli([str(tmp_path / "missing.mcap"), "-o", str(tmp_path / "r")]) == 2
