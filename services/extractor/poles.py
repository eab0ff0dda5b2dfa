"""Centre of a pole or trunk (a circle of unknown radius) from the beams that hit it.

The bias model (docs/extractor.md, "Poles and trunks"). A circle of radius R whose
centre lies at range D, bearing psi from the laser subtends the half-angle alpha with
sin(alpha) = R / D. A beam at bearing theta, phi = theta - psi, |phi| <= alpha, hits it
at range

    r(phi) = D cos(phi) - sqrt(R^2 - D^2 sin^2(phi)).

The hit points are the FRONT of the circle, so their centroid lies in front of the
centre: for n -> inf evenly spaced beams by pi R / 4, but a far pole shows 2-3 beams,
and then the centroid is only sqrt(R^2 - y^2) in front (y the beams' lateral offset),
and the bounding box of the points says little about R. Pushing the centroid back by a
share of the bounding box (the old rule) put poles 4-9 cm short of their centre at
10-30 m. Instead, with beams theta_1 < ... < theta_n on the circle and spacing Delta to
the first missing beam on either side:

- psi_hat = (theta_1 + theta_n) / 2. The circle's edges lie uniformly at random between
  grid beams, so by symmetry the midpoint of the first and last hit is unbiased.
- alpha_hat = (theta_n - theta_1 + Delta) / 2 = n Delta / 2 for even spacing: the number
  of beams an interval of width 2 alpha catches has mean 2 alpha / Delta over the beam
  phase, so alpha_hat is unbiased (to first order; each instance is within Delta / 2).
- every hit i gives the centre range D from r_i and phi_i = theta_i - psi_hat by
  eliminating R = D sin(alpha) from the circle equation:
  D^2 cos^2(alpha) - 2 D r_i cos(phi_i) + r_i^2 = 0, so
  D_i = r_i (cos(phi_i) + sqrt(cos^2(phi_i) - cos^2(alpha))) / cos^2(alpha)
  (the far root; the square root is clipped at 0 when |phi_i| > alpha_hat).
  D_hat is the mean of the D_i, R_hat = D_hat sin(alpha_hat).

The estimate is unbiased over the beam phase to within a few millimetres for R 0.03-0.40
m at 2-30 m (tests/test_extractor_known.py prints the table); a single scan is off by up
to about D Delta / 2 laterally (the beam spacing), which no estimator from those beams
can remove. Pure Python: a scan has a few poles.
"""

from __future__ import annotations

import math

import numpy as np


def _centre_range(ranges_m: list[float], bearings_rad: list[float], psi: float, alpha: float) -> float:
    """Mean over the hits of the far root D_i of the circle equation for half-angle alpha."""
    ca = math.cos(alpha)
    ca2 = ca * ca
    total = 0.0
    for r, th in zip(ranges_m, bearings_rad, strict=True):
        cp = math.cos(th - psi)
        total += r * (cp + math.sqrt(max(cp * cp - ca2, 0.0))) / ca2
    return total / len(ranges_m)


def circle_centre(
    ranges_m: list[float], bearings_rad: list[float], spacing_rad: float
) -> tuple[float, float, float]:
    """(range_m, bearing_rad, radius_m) of the centre of a circle hit by consecutive
    beams at ``bearings_rad`` (increasing) with ``ranges_m`` (same length >= 1);
    ``spacing_rad`` is the beam spacing at the circle's edges (> 0)."""
    psi = 0.5 * (bearings_rad[0] + bearings_rad[-1])
    alpha = 0.5 * (bearings_rad[-1] - bearings_rad[0] + spacing_rad)
    d = _centre_range(ranges_m, bearings_rad, psi, alpha)
    return d, psi, d * math.sin(alpha)


#: Nodes of the quadrature over the half-angle's law (midpoints of equal bins).
AMBIGUITY_NODES = 8


def radius_ambiguity_std_m(
    ranges_m: list[float], bearings_rad: list[float], spacing_rad: float
) -> float:
    """Std (m) along the ray of :func:`circle_centre`'s range from the radius ambiguity.

    n hits say only that the circle's angular width 2 alpha lies in [n - 1, n + 1) beam
    spacings Delta, so alpha lies within alpha_hat +- Delta/2 (alpha_hat = n Delta / 2),
    and nothing in one scan says where: the two hit ranges of a 2-beam pole fit every
    radius of that interval (three unknowns, centre range, bearing and radius, against
    two ranges). Within the interval the law is not known either: over the beam phase
    it is triangular for a flat prior on the width, but poles narrower than two spacings
    are seen only at n = 2, so the prior weighs. Taken: alpha uniform on the interval
    (its worst spread). The centre range D(alpha) of :func:`circle_centre` moves with
    alpha by about D dalpha where many beams hit (the std is then D Delta / sqrt(12),
    the quantisation term across the ray), but more for 2-3 hits near the circle's
    edge, where the hits' depth behind the front, sqrt(R^2 - y^2), is steep in R.
    Returned: the RMS of D(alpha) - D(alpha_hat) over that law (midpoint quadrature,
    :data:`AMBIGUITY_NODES` nodes)."""
    psi = 0.5 * (bearings_rad[0] + bearings_rad[-1])
    alpha = 0.5 * (bearings_rad[-1] - bearings_rad[0] + spacing_rad)
    d0 = _centre_range(ranges_m, bearings_rad, psi, alpha)
    acc = 0.0
    for k in range(AMBIGUITY_NODES):
        t = (k + 0.5) / AMBIGUITY_NODES - 0.5
        dk = _centre_range(ranges_m, bearings_rad, psi, alpha + spacing_rad * t) - d0
        acc += dk * dk
    return math.sqrt(acc / AMBIGUITY_NODES)


#: Default beam spacing of a trunk detector when the source does not say (SICK LMS, 0.5 deg).
DEFAULT_BEAM_SPACING_RAD = math.radians(0.5)
#: A trunk's centre, as a detector finds it, moves with the view by about this share of
#: its radius (trunks are not circles: bark, forks, lean).
SHAPE_SHARE = 0.15


def trunk_extra_std_m(range_m: np.ndarray | float, radius_m: np.ndarray | float,
                      spacing_rad: float, shape_share: float = SHAPE_SHARE) -> np.ndarray:
    """Isotropic std (m) of a trunk or pole centre beyond the beam's range/bearing noise,
    the model of :func:`circle_centre`'s errors: the beam-grid quantisation (the edges
    lie uniformly within a beam spacing ``Delta``: ``D Delta / sqrt(12)`` at range D,
    along and across the beam) and the shape term ``shape_share * R`` (a trunk's centre,
    as a detector finds it, moves with the view by a share of its radius R)."""
    d = np.asarray(range_m, dtype=float)
    rad = np.maximum(np.asarray(radius_m, dtype=float), 0.0)
    return np.asarray(np.hypot(d * spacing_rad / math.sqrt(12.0), shape_share * rad))


def pole_extra_std_m(range_m: float, radius_m: float, spacing_rad: float, ambiguity_m: float,
                     shape_share: float = SHAPE_SHARE) -> tuple[float, float]:
    """(along, across) the ray: the std (m) of an extracted pole or trunk centre beyond
    the beam's range/bearing noise. Across, :func:`trunk_extra_std_m` (the bearing's
    quantisation D Delta / sqrt(12) and the shape term); along, the larger of that
    quantisation and :func:`radius_ambiguity_std_m`'s ``ambiguity_m`` (what one scan's
    hits leave open of the radius), with the same shape term."""
    across = float(trunk_extra_std_m(range_m, radius_m, spacing_rad, shape_share))
    quant = range_m * spacing_rad / math.sqrt(12.0)
    along = math.sqrt(across * across + max(ambiguity_m * ambiguity_m - quant * quant, 0.0))
    return along, across


def trunk_cov_rb(range_m: np.ndarray, radius_m: np.ndarray, range_noise_m: float,
                 bearing_noise_rad: float, spacing_rad: float = DEFAULT_BEAM_SPACING_RAD,
                 shape_share: float = SHAPE_SHARE) -> np.ndarray:
    """(M, 2, 2) range/bearing covariance of trunk or pole centres at ``range_m`` (M,)
    with radius ``radius_m`` (M,): the beam's range and bearing noise plus
    :func:`trunk_extra_std_m` along the beam (range) and across it (bearing, over the
    range). The same model as the extractor's ``cov_xy`` of its poles (in polar form)."""
    r = np.maximum(np.asarray(range_m, dtype=float), 1e-3)
    e2 = np.square(trunk_extra_std_m(r, radius_m, spacing_rad, shape_share))
    out = np.zeros((r.shape[0], 2, 2))
    out[:, 0, 0] = range_noise_m**2 + e2
    out[:, 1, 1] = bearing_noise_rad**2 + e2 / (r * r)
    return out
