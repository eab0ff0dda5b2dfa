"""The SLAM dataset format (navdata.slamcsv, docs/slam.md) and ``natnav eval slam``'s
command line: round trip, every bad-row reason counted, one-line errors."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from navdata import slamcsv
from navdata.slamcsv import Scan, SlamData
from protocol.errors import DataError
from services.evaluation.slam import scan_covariance, slam_cli, start_of
from services.localizer.model import ObservationNoise
from services.localizer.types import LocalizerConfig


def write(tmp: Path, name: str, text: str) -> None:
    (tmp / name).write_text(text, encoding="utf-8")


def minimal(tmp: Path) -> Path:
    write(tmp, "odometry.csv", "t_s,speed_mps,steer_rad\n0.0,1.0,0.0\n0.025,1.0,0.0\n")
    write(tmp, "detections.csv", "t_s,range_m,bearing_rad\n0.02,5.0,0.1\n")
    return tmp


def test_round_trip_keeps_every_field(tmp_path: Path) -> None:
    cov = np.array([[[0.01, 0.001], [0.001, 2e-4]]])
    scans = [Scan(500_000_000, np.array([5.25]), np.array([-0.5]), cov, np.array([0.31])),
             Scan(700_000_000, np.zeros(0), np.zeros(0), np.zeros((0, 2, 2)), np.zeros(0))]
    data = SlamData(np.array([0, 25_000_000], np.int64), np.array([1.0, -0.5]),
                    np.array([0.1, -0.2]), False, scans, np.array([0], np.int64),
                    np.array([[1.5, -2.0]]), np.array([2.5]),
                    np.array([500_000_000], np.int64), np.array([[1.0, 2.0, 0.3]]),
                    {"description": "a \"test\"", "vehicle_profile": "acfr_ute"})
    back = slamcsv.load(slamcsv.write(tmp_path, data))
    assert back.dropped == {}
    np.testing.assert_array_equal(back.odom_stamp_ns, data.odom_stamp_ns)
    np.testing.assert_allclose(back.speed_mps, data.speed_mps)
    assert [s.stamp_ns for s in back.scans] == [500_000_000, 700_000_000]
    assert len(back.scans[1].range_m) == 0  # a scan without detections survives
    np.testing.assert_allclose(back.scans[0].cov_rb, cov, rtol=1e-4)
    np.testing.assert_allclose(back.scans[0].diameter_m, [0.31])
    np.testing.assert_allclose(back.gps_xy_m, [[1.5, -2.0]])
    np.testing.assert_allclose(back.truth_pose, [[1.0, 2.0, 0.3]])
    assert back.meta["description"] == 'a "test"'


def test_bad_rows_are_dropped_and_counted_by_reason(tmp_path: Path) -> None:
    write(tmp_path, "odometry.csv", "# a comment\nsteer_rad,t_s,speed_mps,extra\n"
          "0.0,0.05,1.0,x\n0.0,0.0,1.0,x\n0.0,0.05,2.0,x\nnan,0.1,1.0,x\n0.0,abc,1.0,x\n")
    write(tmp_path, "detections.csv", "t_s,range_m,bearing_rad,range_std_m,bearing_std_rad\n"
          "1.0,5.0,0.1,0.1,0.01\n1.0,-1.0,0.1,,\n1.0,5.0,4.0,,\n1.0,5.0,0.1,-0.1,0.01\n"
          "1.0,x,0.1,,\n2.0,,,,\n0.5,3.0,0.0,,\n")
    write(tmp_path, "gps.csv", "t_s,x_m,y_m,std_m\n0.0,1.0,2.0,-1\n1.0,,,\n2.0,inf,1.0,3\n")
    d = slamcsv.load(tmp_path)
    assert d.dropped == {
        "odometry.csv: non-numeric or non-finite value": 2,
        "odometry.csv: repeated stamp": 1,
        "detections.csv: range <= 0": 1,
        "detections.csv: bearing outside [-pi, pi]": 1,
        "detections.csv: negative std or covariance not positive definite": 1,
        "detections.csv: non-numeric or non-finite range/bearing": 1,
        "gps.csv: std_m <= 0 (std ignored)": 1,
        "gps.csv: non-numeric or non-finite value": 1,
    }
    np.testing.assert_array_equal(d.odom_stamp_ns, [0, 50_000_000])  # sorted, first kept
    np.testing.assert_allclose(d.speed_mps, [1.0, 1.0])
    assert [s.stamp_ns / 1e9 for s in d.scans] == [0.5, 1.0, 2.0]  # sorted
    assert [len(s.range_m) for s in d.scans] == [1, 1, 0]
    np.testing.assert_allclose(d.scans[1].cov_rb[0], np.diag([0.01, 1e-4]))
    assert len(d.gps_stamp_ns) == 1 and math.isnan(d.gps_std_m[0])


def test_axle_speed_column_and_missing_column(tmp_path: Path) -> None:
    write(tmp_path, "odometry.csv", "t_s,axle_speed_mps,steer_rad\n0,1,0\n")
    write(tmp_path, "detections.csv", "t_s,range_m\n0,1\n")
    with pytest.raises(DataError, match="detections.csv has no column 'bearing_rad'"):
        slamcsv.load(tmp_path)
    write(tmp_path, "detections.csv", "t_s,range_m,bearing_rad\n")
    assert slamcsv.load(tmp_path).speed_is_axle


def test_covariance_priority_file_then_diameter_then_r() -> None:
    noise = ObservationNoise(0.1, math.radians(1.0))
    cov = np.full((3, 2, 2), np.nan)
    cov[0] = np.diag([0.04, 1e-4])
    s = Scan(0, np.array([10.0, 10.0, 10.0]), np.zeros(3), cov, np.array([0.2, 0.4, np.nan]))
    c = scan_covariance(s, noise, math.radians(0.5))
    np.testing.assert_allclose(c[0], np.diag([0.04, 1e-4]))
    np.testing.assert_allclose(c[2], noise.r())
    # a thicker trunk is less certain in range and bearing
    assert c[1, 0, 0] > c[0, 0, 0] * 0 + noise.range_std_m**2
    s2 = Scan(0, np.array([10.0]), np.zeros(1), np.full((1, 2, 2), np.nan), np.array([0.8]))
    assert scan_covariance(s2, noise, math.radians(0.5))[0, 0, 0] > c[1, 0, 0]


def test_floor_keeps_correlation_and_replaces_bad_covariances() -> None:
    noise = ObservationNoise(0.1, 0.01)
    c = np.array([[[0.0001, 0.0000005], [0.0000005, 0.0001]],   # smaller than R: floored
                  [[1.0, 0.05], [0.05, 0.01]],                   # larger: kept
                  [[np.nan, 0.0], [0.0, 1.0]]])                  # bad: R
    f = noise.floor(c)
    np.testing.assert_allclose(np.sqrt(f[0].diagonal()), [0.1, 0.01])
    assert f[0, 0, 1] / 0.1 / 0.01 == pytest.approx(0.0000005 / 0.0001)
    np.testing.assert_allclose(f[1], c[1])
    np.testing.assert_allclose(f[2], noise.r())


def test_eval_slam_one_line_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert slam_cli(["--data", str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a dataset folder" in err[0]
    write(tmp_path, "odometry.csv", "t_s,speed_mps,steer_rad\n0,1,0\n")
    assert slam_cli(["--data", str(tmp_path), "--quiet"]) == 2
    assert "missing detections.csv" in capsys.readouterr().err


def test_eval_slam_json_keys(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    minimal(tmp_path)
    assert slam_cli(["--data", str(tmp_path), "--json", "--quiet"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("rms_pos_m", "p95_pos_m", "max_pos_m", "within_2sigma_xy", "mean_nees_pos",
                "landmarks", "scan_cpu_ms_mean", "scan_cpu_ms_p99", "detections",
                "dropped_rows", "final_pos_m", "backend"):
        assert key in out
    assert out["detections"] == 1 and out["backend"] == "isam2"


def test_start_pose_and_its_std_from_the_dataset_or_the_command_line() -> None:
    """initial_pose / initial_std of dataset.toml (m, m, deg); --initial-std wins; without
    a std the localizer's; without a pose (0, 0, 0), not known; malformed: DataError."""
    pose, cov, known = start_of({})
    assert pose == (0.0, 0.0, 0.0) and not known and cov == LocalizerConfig().initial_cov
    meta: dict[str, object] = {"initial_pose": [1.0, 2.0, 90.0], "initial_std": [0.5, 0.2, 3.0]}
    pose, cov, known = start_of(meta)
    assert known and pose == pytest.approx((1.0, 2.0, math.pi / 2))
    assert cov == pytest.approx((0.25, 0.04, math.radians(3.0) ** 2))
    _, cov, _ = start_of(meta, [0.0, 0.0, 0.0])
    assert cov == (0.0, 0.0, 0.0)
    for bad in ([1.0, 2.0], [1.0, -1.0, 0.0], [1.0, float("nan"), 0.0], "0.1"):
        with pytest.raises(DataError, match="initial_std"):
            start_of({"initial_std": bad})
    with pytest.raises(DataError, match="initial_pose"):
        start_of({"initial_pose": [1.0]})


def test_a_park_says_its_start_is_exact() -> None:
    """hw_sim.park writes the truth's start with a std that only floors the solver."""
    from hw_sim.park import ParkParams, generate  # noqa: PLC0415

    meta = generate(ParkParams(seed=2, loop_length_m=300.0)).data.meta
    _, cov, known = start_of(meta)
    assert known and max(cov[:2]) <= 0.001**2 and cov[2] <= math.radians(0.01) ** 2 + 1e-15


def test_park_odometry_errors_from_the_calibrated_sensor_block() -> None:
    """The calibrated real vehicle's odometry errors drive a park: the steering readings
    carry the block's gain error and drift, the encoder its scale error."""
    import math

    from hw_sim.errors import ScenarioError
    from hw_sim.park import ParkParams, generate, odometry_errors

    err = odometry_errors("acfr_carpark_2001")
    assert err["steer_gain_error"] == pytest.approx(0.0428, abs=1e-4)
    assert err["steer_drift_std_rad"] == pytest.approx(0.0067, abs=1e-4)
    assert err["encoder_scale_error"] == pytest.approx(0.00135, abs=1e-5)
    with pytest.raises(ScenarioError):
        odometry_errors("no_such_block")
    clean = dict.fromkeys(err, 0.0) | {"slip_tau_s": 1.0, "steer_drift_tau_s": 1.0}
    short = {"loop_length_m": 300.0, "gps_gap_share": 0.0}
    a = generate(ParkParams(seed=4, **short, **clean)).data  # type: ignore[arg-type]
    b = generate(ParkParams(seed=4, **short, **(err | {"slip_std": 0.0, "speed_noise_mps": 0.0})
                            )).data  # type: ignore[arg-type]
    moving = np.abs(a.speed_mps) > 0.5
    ratio = b.speed_mps[moving] / a.speed_mps[moving]
    np.testing.assert_allclose(ratio, 1.0 + err["encoder_scale_error"], rtol=1e-12)
    dg = b.steer_rad - a.steer_rad  # gain, quadratic, cubic, bias and drift (+ white noise)
    assert float(np.std(dg)) > 0.5 * err["steer_drift_std_rad"]
    assert math.isfinite(float(np.mean(dg)))
