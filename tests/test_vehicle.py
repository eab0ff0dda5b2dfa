"""Vehicle profile: loading, calibration against the ACFR logs, and bad-TOML errors."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from protocol.kinematics import axle_speed_mps, wheel_speed_mps
from protocol.paths import DATA_DIR, PROTOCOL_DIR
from protocol.vehicle import (
    VehicleProfile,
    VehicleProfileError,
    load_profile,
    profile_from_dict,
)

PROFILE_FILE = PROTOCOL_DIR / "vehicles" / "acfr_ute.toml"


@pytest.fixture(scope="module")
def ute() -> VehicleProfile:
    return load_profile("acfr_ute")


def _ute_csv(run: int) -> np.ndarray:
    return np.genfromtxt(DATA_DIR / f"run{run}_ute.csv", delimiter=",", names=True)


def test_geometry_constants(ute: VehicleProfile) -> None:
    g = ute.geometry
    assert (g.wheelbase_m, g.encoder_offset_m, g.laser_ahead_m, g.laser_left_m) == (
        2.83, 0.76, 3.78, 0.50)
    assert ute.name == "acfr_ute"
    assert ute.speed_mps_per_count == pytest.approx(0.024970 * (1 - 0.21), rel=1e-12)


def test_load_by_path_equals_load_by_name(ute: VehicleProfile) -> None:
    assert load_profile(PROFILE_FILE) == ute
    assert load_profile(str(PROFILE_FILE)) == ute


@pytest.mark.parametrize("run", [1, 2])
def test_calibration_reproduces_the_logged_physical_values(ute: VehicleProfile, run: int) -> None:
    d = _ute_csv(run)
    speed = np.array([ute.wheel_speed_mps(v) for v in d["speed_raw"]])
    steer = np.array([ute.steer_rad(v) for v in d["steer_raw"]])
    # The CSV holds ACFR's values printed with 6 decimals.
    assert np.max(np.abs(speed - d["speed_mps"])) < 1e-6
    assert np.max(np.abs(steer - d["steer_rad"])) < 1e-6


@pytest.mark.parametrize("run", [1, 2])
def test_ticks_per_metre_matches_the_logs(ute: VehicleProfile, run: int) -> None:
    d = _ute_csv(run)
    ticks = d["counts_raw"].astype(np.int64)
    dticks = (np.diff(ticks) + 32768) % 65536 - 32768
    # the raw speed count is the tick increment of the next 25 ms sample
    assert np.array_equal(dticks, d["speed_raw"][:-1].astype(np.int64))
    dist_m = np.sum(d["speed_mps"][:-1] * np.diff(d["time_ms"]) / 1000.0)
    assert dticks.sum() / dist_m == pytest.approx(ute.ticks_per_m, rel=1e-4)
    derived = 1.0 / (ute.speed_mps_per_count * ute.sample_period_s)
    assert derived == pytest.approx(ute.ticks_per_m, rel=1e-4)
    assert ute.ticks_to_m(ute.ticks_per_m) == pytest.approx(1.0)


def test_steer_inverse(ute: VehicleProfile) -> None:
    for raw in range(0, 4096, 7):
        rad = ute.steer_rad(raw)
        assert ute.steer_raw_from_rad(rad) == pytest.approx(raw, abs=1e-9)
        assert ute.steer_raw(rad) == raw
    assert ute.steer_raw(10.0) == 4095
    assert ute.steer_raw(-10.0) == 0
    assert ute.steer_raw(0.0) == 2012  # straight ahead: 2022 - 0.0042 / (1.0127 * 0.0004)
    assert ute.steer_rad(2022) == pytest.approx(0.0042)


def test_speed_inverse(ute: VehicleProfile) -> None:
    for raw in (-49, -1, 0, 1, 100, 232):
        assert ute.speed_raw(ute.wheel_speed_mps(raw)) == raw


def test_axle_speed(ute: VehicleProfile) -> None:
    g = ute.geometry
    assert axle_speed_mps(2.0, 0.0, g) == 2.0
    steer = 0.3
    expected = 2.0 / (1 - math.tan(steer) * 0.76 / 2.83)
    assert axle_speed_mps(2.0, steer, g) == pytest.approx(expected)
    # turning left, the rear-left (inner) wheel is slower than the axle centre
    assert axle_speed_mps(2.0, steer, g) > 2.0
    assert axle_speed_mps(2.0, -steer, g) < 2.0
    assert wheel_speed_mps(axle_speed_mps(2.0, steer, g), steer, g) == (
        pytest.approx(2.0))


def test_laser_config(ute: VehicleProfile) -> None:
    laser = ute.laser
    assert laser.beams == 361
    assert laser.angle_min_rad == pytest.approx(-math.pi / 2)
    assert laser.angle_increment_rad == pytest.approx(math.pi / 360)
    assert laser.angle_max_rad == pytest.approx(math.pi / 2)
    assert laser.masked_beams == tuple(range(7))
    assert laser.range_code_min_cm == 8000
    assert laser.range_max_m == 80.0
    assert laser.range_bits == 13


# ---------------------------------------------------------------- bad input


def _doc() -> dict:
    return tomllib.loads(PROFILE_FILE.read_text())


@pytest.mark.parametrize(
    ("section", "key", "value", "match"),
    [
        ("geometry", "wheelbase_m", None, "geometry.wheelbase_m: missing"),
        ("geometry", "wheelbase_m", "2.83", "geometry.wheelbase_m: expected a finite number"),
        ("geometry", "wheelbase_m", -1.0, "geometry.wheelbase_m: must be > 0"),
        ("geometry", "wheelbase_m", float("nan"), "geometry.wheelbase_m"),
        ("geometry", "wheelbase_m", True, "geometry.wheelbase_m"),
        ("geometry", "encoder_offset_m", 5.0, "geometry.encoder_offset_m"),
        ("geometry", "wheel_base", 2.0, "geometry.wheel_base: unknown key"),
        ("laser", "beams", 361.5, "laser.beams: expected an integer"),
        ("laser", "masked_beams", [0, "x"], r"laser.masked_beams\[1\]"),
        ("laser", "masked_beams", [400], "laser.masked_beams"),
        ("laser", "masked_beams", 3, "laser.masked_beams"),
        ("laser", "range_code_min_cm", 9000, "laser.range_code_min_cm"),
        ("wheel_encoder", "speed_correction", 1.5, "wheel_encoder.speed_correction"),
        ("steering", "gain", 0, "steering.gain: must be > 0"),
        ("vehicle", "name", 3, "vehicle.name: expected a string"),
    ],
)
def test_bad_keys_are_named(section: str, key: str, value: object, match: str) -> None:
    doc = _doc()
    if value is None:
        del doc[section][key]
    else:
        doc[section][key] = value
    with pytest.raises(VehicleProfileError, match=match):
        profile_from_dict(doc)


def test_missing_and_unknown_sections() -> None:
    doc = _doc()
    del doc["laser"]
    with pytest.raises(VehicleProfileError, match=r"\[laser\]"):
        profile_from_dict(doc)
    doc = _doc()
    doc["extras"] = {}
    with pytest.raises(VehicleProfileError, match="extras"):
        profile_from_dict(doc)


def test_bad_files(tmp_path: Path) -> None:
    with pytest.raises(VehicleProfileError, match="cannot read"):
        load_profile("no_such_vehicle")
    bad = tmp_path / "bad.toml"
    bad.write_text("[geometry\nwheelbase_m = 2.83\n")
    with pytest.raises(VehicleProfileError, match="not valid TOML"):
        load_profile(bad)
    missing = tmp_path / "missing.toml"
    missing.write_text(PROFILE_FILE.read_text().replace("laser_ahead_m = 3.78\n", ""))
    with pytest.raises(VehicleProfileError, match=r"missing.toml: geometry.laser_ahead_m: missing"):
        load_profile(missing)


def test_profile_file_comments_every_key() -> None:
    """Each key line in the shipped TOML is preceded by a comment line."""
    lines = PROFILE_FILE.read_text().splitlines()
    for i, line in enumerate(lines):
        if "=" in line and not line.lstrip().startswith("#"):
            assert lines[i - 1].lstrip().startswith("#"), f"uncommented key: {line}"


def test_ranges_from_words_masks_codes_and_vehicle(ute: VehicleProfile) -> None:
    with np.load(DATA_DIR / "run1_laser.npz") as z:
        raw, range_cm, intensity = z["raw"][50], z["range_cm"][50], z["intensity"][50]
    ranges_m, inten = ute.laser.ranges_from_words(raw)
    assert ranges_m.dtype == np.float32 and inten.dtype == np.uint8
    assert np.array_equal(inten, intensity)
    expect_nan = (range_cm >= 8000) | (range_cm < 10)
    expect_nan[:7] = True
    assert np.array_equal(np.isnan(ranges_m), expect_nan)
    ok = ~expect_nan
    assert np.allclose(ranges_m[ok], range_cm[ok] / 100.0)
