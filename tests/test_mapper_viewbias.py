"""The cross-view consistency test of located runs (services/mapper/viewbias.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from protocol.errors import UsageError
from services.mapper import cli as map_cli
from services.mapper import viewbias as vb
from services.mapper.build import BuildParams, PosedScan
from services.mapper.merge import map_from_posed_runs

#: Landmarks between two lanes (y = -6 and y = +6 m), so that each lane sees them from
#: its own side and at its own ranges.
LANDMARKS = np.array([[x, y] for x in np.arange(0.0, 60.0, 7.5) for y in (-2.0, 1.5, 3.0)])


def lane_run(y_m: float, heading_rad: float, scale: float, bearing_rad: float,
             rng: np.random.Generator) -> list[PosedScan]:
    """Scans of a drive along ``y = y_m``: every landmark within 15 m ahead (180 deg),
    its range times ``1 + scale`` and its bearing plus ``bearing_rad``, with 1 cm /
    0.2 deg noise."""
    out = []
    xs = np.arange(-5.0, 65.0, 0.5)
    if math.cos(heading_rad) < 0:
        xs = xs[::-1]
    for k, x in enumerate(xs):
        pose = np.array([x, y_m, heading_rad])
        d = LANDMARKS - pose[:2]
        r = np.hypot(d[:, 0], d[:, 1])
        b = np.arctan2(d[:, 1], d[:, 0]) - heading_rad
        b = (b + np.pi) % (2 * np.pi) - np.pi
        m = (r < 15.0) & (np.abs(b) < np.pi / 2)
        n = int(m.sum())
        out.append(PosedScan(k * 200_000_000, pose,
                             r[m] * (1.0 + scale) + rng.normal(0.0, 0.01, n),
                             b[m] + bearing_rad + rng.normal(0.0, math.radians(0.2), n),
                             np.ones(n, dtype=np.int64)))
    return out


def two_lanes(scale: float, bearing_rad: float, seed: int) -> vb.Sightings:
    rng = np.random.default_rng(seed)
    runs = [lane_run(-6.0, 0.0, scale, bearing_rad, rng),
            lane_run(6.0, math.pi, scale, bearing_rad, rng)]
    lms = map_from_posed_runs(runs, BuildParams())
    return vb.sightings(runs, lms)


def test_a_range_scale_and_a_bearing_offset_are_found_across_runs() -> None:
    """Ranges 1.3 % long and bearings +0.6 deg (ACFR's size): each run alone recovers
    both, and the rule fitted on one lane predicts the other lane's sightings far
    better than the landmarks' centres do."""
    scale, bearing = 0.013, math.radians(0.6)
    errs = []
    for seed in range(3):
        s = two_lanes(scale, bearing, seed)
        centre = vb.cross_run(s, vb.MODELS["centre only"])
        both = vb.cross_run(s, vb.MODELS["scale + bearing"])
        assert centre.landmarks >= 10
        for c in both.coef:
            errs.append((c["along_per_m"] - scale, c["across_per_m"] - bearing))
        # measured: 0.015-0.016 of the centre-only error over these seeds
        assert both.mse_m2 < 0.03 * centre.mse_m2
    e = np.abs(np.array(errs))
    # measured worst |error| over 3 seeds x 2 runs, with and without a bias (1 cm / 0.2 deg
    # noise): 0.00035 (scale) and 0.00068 rad (bearing)
    assert e[:, 0].max() < 0.0007 and e[:, 1].max() < 0.0013


def test_without_a_bias_the_rule_finds_nothing_and_predicts_no_better() -> None:
    """The same drives with a true laser: the fitted terms are within their noise of 0
    and the rule does not beat the centres out of sample."""
    for seed in range(3):
        s = two_lanes(0.0, 0.0, seed)
        centre = vb.cross_run(s, vb.MODELS["centre only"])
        both = vb.cross_run(s, vb.MODELS["scale + bearing"])
        for c in both.coef:
            assert abs(c["along_per_m"]) < 0.0007 and abs(c["across_per_m"]) < 0.0013
        # measured 0.988-1.097: two free terms buy nothing out of sample
        assert both.mse_m2 > 0.976 * centre.mse_m2


def test_the_cross_run_test_refuses_what_it_cannot_test() -> None:
    s = two_lanes(0.0, 0.0, 0)
    one = vb.Sightings(s.run[s.run == 0], s.landmark[s.run == 0], s.xy_m[s.run == 0],
                       s.ray_rad[s.run == 0], s.range_m[s.run == 0])
    with pytest.raises(ValueError, match="two runs"):
        vb.cross_run(one, vb.MODELS["range scale"])
    with pytest.raises(ValueError, match="seen 100000 times"):
        vb.cross_run(s, vb.MODELS["range scale"], min_per_run=100_000)
    with pytest.raises(UsageError, match="two runs or more"):
        map_cli.run(["view-bias", "--runs", "1"])
