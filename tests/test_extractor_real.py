"""The extractor on the real ACFR car-park run 1: repeatability of the landmarks
projected into the world with the GPS pose, and the ground-truth helpers."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from navdata.acfr import bearings, load_run, ranges_from_cm
from navdata.groundtruth import laser_slip_rad
from services.extractor import NORMALISED_DEFAULTS, CssParams, extract
from services.extractor.evaluate import (
    PosedScans,
    landmarks_in_world,
    posed_scans,
    run_repeatability,
)

#: Floors, below what the defaults reach on run 1 (measured: all landmarks 0.76,
#: corners 0.92 arc-length sigma; see docs/extractor.md).
FLOOR_ALL = 0.65
FLOOR_CORNERS = 0.80


@pytest.fixture(scope="module")
def data_dir_module() -> Path:
    from protocol.paths import DATA_DIR

    return DATA_DIR


@pytest.fixture(scope="module")
def run1_module(data_dir_module: Path) -> PosedScans:
    return posed_scans(load_run(data_dir_module, 1))


def test_acfr_decoding_masks_codes_and_vehicle_beams() -> None:
    cm = np.full((1, 361), 500, dtype=np.uint16)
    cm[0, 100] = 8191
    cm[0, 200] = 8000
    r = ranges_from_cm(cm)
    assert np.isnan(r[0, :7]).all() and np.isnan(r[0, [100, 200]]).all()
    assert r[0, 7] == 5.0 and np.isfinite(r).sum() == 361 - 9
    b = bearings()
    assert b[0] == pytest.approx(-math.pi / 2) and b[180] == pytest.approx(0.0) and b[360] == pytest.approx(math.pi / 2)


def test_laser_slip_matches_the_kinematics() -> None:
    """Integrate the README's laser-point kinematics; the track direction is phi + beta."""
    a, b, wheelbase = 3.78, 0.50, 2.83
    for steer in (-0.5, -0.1, 0.0, 0.2, 0.6):
        phi, vc = 0.3, 2.0
        t = math.tan(steer)
        xd = vc * math.cos(phi) - (vc / wheelbase) * t * (a * math.sin(phi) + b * math.cos(phi))
        yd = vc * math.sin(phi) + (vc / wheelbase) * t * (a * math.cos(phi) - b * math.sin(phi))
        assert math.atan2(yd, xd) == pytest.approx(phi + float(laser_slip_rad(steer)), abs=1e-12)


def test_poles_project_onto_the_survey(run1_module: PosedScans, data_dir_module: Path) -> None:
    """Point landmarks near a surveyed pole land close to it: checks pose and heading."""
    survey = np.genfromtxt(data_dir_module / "survey_points.csv", delimiter=",", names=True)
    sp = np.column_stack((survey["x_east_m_median"], survey["y_north_m_median"]))
    lw = landmarks_in_world(run1_module, CssParams(), kinds=("point",), persistent=False)
    pts = np.vstack(lw)
    d = np.sqrt(((pts[:, None, :] - sp[None, :, :]) ** 2).sum(axis=2)).min(axis=1)
    near = d[d < 1.0]
    assert near.size > 200
    assert np.median(near) < 0.25


def test_repeatability_floor_default(run1_module: PosedScans) -> None:
    rep = run_repeatability(run1_module, CssParams())
    assert rep.n_reobservable > 1000
    assert rep.value >= FLOOR_ALL, rep
    corners = run_repeatability(run1_module, CssParams(), kinds=("corner",))
    assert corners.n_reobservable >= 30
    assert corners.value >= FLOOR_CORNERS, corners


def test_normalised_sigma_runs_on_real_data(run1_module: PosedScans) -> None:
    rep = run_repeatability(run1_module, NORMALISED_DEFAULTS, kinds=("corner",))
    assert rep.n_reobservable >= 30
    assert 0.5 <= rep.value <= 1.0


def test_every_real_scan_extracts_without_error(run1_module: PosedScans) -> None:
    n_corners = 0
    for k in range(run1_module.t_s.size):
        res = extract(run1_module.ranges_m[k], run1_module.angles_rad, CssParams())
        for q in res.points:
            assert math.isfinite(q.x_m) and math.isfinite(q.y_m)
            assert 0.0 < q.range_m < 30.0
        n_corners += sum(q.kind == "corner" for q in res.points)
    assert n_corners > 50
