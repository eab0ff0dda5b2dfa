"""Every landmark carries its own covariance: a pole's or trunk's grows with its radius
and range (services.extractor.poles.trunk_extra_std_m), in both extractor paths, and is
the same model as trunk_cov_rb (the covariance of CSV detections with a diameter)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.extractor.core import DEFAULT_PARAMS, extract
from services.extractor.poles import SHAPE_SHARE, trunk_cov_rb, trunk_extra_std_m
from services.extractor.synth import lms_angles

ANGLES = lms_angles(0.5, 180.0)  # -pi/2 .. pi/2, 0 = straight ahead
SPACING = math.radians(0.5)


def circle_scan(centre_range_m: float, radius_m: float) -> np.ndarray:
    """Exact ranges of a circle ahead (bearing 0.2 rad) on an empty scan."""
    cx, cy = centre_range_m * math.cos(0.2), centre_range_m * math.sin(0.2)
    r = np.full(ANGLES.shape, np.nan)
    u = np.column_stack([np.cos(ANGLES), np.sin(ANGLES)])
    b = u @ np.array([cx, cy])
    disc = b * b - (cx * cx + cy * cy - radius_m**2)
    hit = (disc >= 0.0) & (b > 0.0)
    r[hit] = b[hit] - np.sqrt(disc[hit])
    return r


def rb_of(q) -> np.ndarray:  # type: ignore[no-untyped-def]
    c, s = math.cos(q.bearing_rad), math.sin(q.bearing_rad)
    J = np.array([[c, s], [-s / q.range_m, c / q.range_m]])
    return J @ q.cov_xy @ J.T


@pytest.mark.parametrize("impl", ["numpy", "compiled"])
def test_pole_covariance_grows_with_radius_and_range(impl: str) -> None:
    out = {}
    for d, rad in [(8.0, 0.1), (8.0, 0.19), (20.0, 0.19)]:
        pts = [q for q in extract(circle_scan(d, rad), ANGLES, impl=impl).points
               if q.kind == "point"]
        assert len(pts) == 1
        q = pts[0]
        assert q.range_m == pytest.approx(d, abs=0.2)  # one scan, 3 beams at 20 m: 0.11 m
        rb = rb_of(q)
        # known answer: the beam noise plus the quantisation and shape terms at the
        # fitted range, for a fitted radius within half a beam spacing of the truth
        # (alpha_hat is quantised by the beam grid)
        dq = q.range_m
        half = 0.5 * dq * SPACING
        lo, hi = (((dq * SPACING) ** 2 / 12.0 + (SHAPE_SHARE * max(rr, 0.0)) ** 2)
                  for rr in (rad - half, rad + half))
        sr2 = DEFAULT_PARAMS.range_noise_m**2
        sb2 = DEFAULT_PARAMS.bearing_noise_rad**2
        # along the ray the radius ambiguity may add up to (D Delta)^2 (poles.
        # radius_ambiguity_std_m: the RMS depth change over one beam spacing of width)
        assert sr2 + lo - 1e-12 <= rb[0, 0] <= sr2 + hi + (dq * SPACING) ** 2 + 1e-12
        assert sb2 + lo / dq**2 - 1e-12 <= rb[1, 1] <= sb2 + hi / dq**2 + 1e-12
        out[(d, rad)] = rb
    assert out[(8.0, 0.19)][0, 0] > 1.2 * out[(8.0, 0.1)][0, 0]  # the radius term
    assert out[(20.0, 0.19)][0, 0] > out[(8.0, 0.19)][0, 0]  # the range term


def test_trunk_cov_rb_is_the_extractors_model_in_polar_form() -> None:
    d, rad = np.array([5.0, 25.0]), np.array([0.1, 0.4])
    cov = trunk_cov_rb(d, rad, 0.03, 0.002, SPACING)
    e = trunk_extra_std_m(d, rad, SPACING)
    np.testing.assert_allclose(cov[:, 0, 0], 0.03**2 + e**2)
    np.testing.assert_allclose(cov[:, 1, 1], 0.002**2 + (e / d) ** 2)
    assert np.all(cov[:, 0, 1] == 0.0)
