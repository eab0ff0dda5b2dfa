"""Known-answer tests of the CSS extractor: curvature of circles, corners of 20-150 deg
at 3-30 m with range noise, coarse-to-fine tracking (A5) on a shape where the coarse
scale is off, and the centres of poles and trunks.

Run with ``-s`` to print the per-angle corner table and the pole-centre table
(docs/extractor.md shows them). Tolerances are stated next to each table: measured
values (seeds fixed), and every bound is at most twice the measured error.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import numpy as np
import pytest

from services.extractor import CssParams, extract
from services.extractor.core import Impl
from services.extractor.synth import World, lms_angles, raycast

P = CssParams()
A05 = lms_angles(0.5)
DA = float(A05[1] - A05[0])


# --- circles -----------------------------------------------------------------------
def smoothed_circle_kappa(radius_m: float, sigma_m: float) -> float:
    """Curvature of a circle of radius R after Gaussian smoothing of x(s), y(s) by sigma
    (arc length): X = R cos(s/R) (x) g = R e^{-sigma^2/2R^2} cos(s/R), likewise Y, so the
    smoothed curve is a circle of radius R e^{-sigma^2/2R^2} and
    kappa = e^{sigma^2/2R^2} / R. It is 1/R within 1 % only while sigma <= 0.14 R."""
    return math.exp(sigma_m**2 / (2.0 * radius_m**2)) / radius_m


@pytest.mark.parametrize("radius_m", [0.5, 1.0, 2.0, 5.0, 10.0, 20.0])
def test_circle_curvature_at_every_scale(radius_m: float) -> None:
    """A laser at the centre of a circle of radius R sees it at range R on every beam;
    bearings over several turns give one long segment (the CSS sees a curve x(s), y(s),
    whatever the turns). Beams 4 cm apart on the circle (the raw polyline's chords then
    differ from the arc by < 0.1 mm). Away from the ends (4 sigma_max + 0.2 m, where the
    kernels see the point-reflected extension), |kappa| at every scale equals the
    smoothed circle's curvature within 1 %, and 1/R within 1 % where sigma <= 0.14 R.
    Measured worst error: 0.69 % (R 5-20 m at sigma_min: the resampled polygon), else
    below 0.3 %."""
    turns = max(1.0, (8.0 * P.sigma_max + 3.0) / (2.0 * math.pi * radius_m))
    n = int(2.0 * math.pi * radius_m * turns / min(radius_m * math.radians(0.5), 0.04))
    angles = np.linspace(-math.pi * turns, math.pi * turns, n)
    res = extract(np.full(n, radius_m), angles, P, want_scale_space=True)
    assert res.scale_space is not None and len(res.scale_space) == 1
    ss = res.scale_space[0]
    s_m = ss.s_grid * ss.length_m
    inner = (s_m > s_m[0] + 4.0 * P.sigma_max + 0.2) & (s_m < s_m[-1] - 4.0 * P.sigma_max - 0.2)
    assert inner.sum() > 20
    for j, sigma in enumerate(ss.sigmas):
        kappa = ss.kappa_grid[inner, j]
        want = smoothed_circle_kappa(radius_m, sigma)
        assert np.abs(kappa / want - 1.0).max() <= 0.01, (sigma, kappa.min(), kappa.max(), want)
        if sigma <= 0.14 * radius_m:
            assert np.abs(kappa * radius_m - 1.0).max() <= 0.01, (sigma, kappa.max() * radius_m)


# --- corners -----------------------------------------------------------------------
def corner_world(turn_deg: float, convex: bool, leg_m: float = 3.0) -> World:
    """Two 3 m legs meeting at the origin with turning angle ``turn_deg`` (interior angle
    180 - turn), symmetric about the x axis. ``convex``: the legs run away from +x (a
    car's corner seen from outside); else towards +x (a corner seen from inside)."""
    half_interior = math.radians(180.0 - turn_deg) / 2.0
    ang = math.pi - half_interior if convex else half_interior
    p1 = (leg_m * math.cos(ang), leg_m * math.sin(ang))
    p2 = (leg_m * math.cos(ang), -leg_m * math.sin(ang))
    return World(np.array([[p1[0], p1[1], 0.0, 0.0], [0.0, 0.0, p2[0], p2[1]]]))


def corner_pose(world: World, rng: np.random.Generator, dist_m: float) -> tuple[float, float, float] | None:
    """A laser pose on the +x side, dist_m from the corner, within 15 deg of the bisector,
    heading towards the corner +- 0.5 rad, from which each leg gets >= 5 beams < 30 m."""
    for _ in range(50):
        off = math.radians(rng.uniform(-15.0, 15.0))
        lx, ly = dist_m * math.cos(off), dist_m * math.sin(off)
        phi = math.atan2(-ly, -lx) + rng.uniform(-0.5, 0.5)
        r = raycast(world, (lx, ly, phi), A05)
        ok = np.isfinite(r) & (r < 30.0)
        ys = r * np.sin(A05 + phi) + ly
        if (ok & (ys > 1e-6)).sum() >= 5 and (ok & (ys < -1e-6)).sum() >= 5:
            return lx, ly, phi
    return None


def nearest_corner_error(pts: list, pose: tuple[float, float, float], tx_w: float = 0.0, ty_w: float = 0.0) -> float:
    lx, ly, phi = pose
    c, s = math.cos(phi), math.sin(phi)
    tx, ty = c * (tx_w - lx) + s * (ty_w - ly), -s * (tx_w - lx) + c * (ty_w - ly)
    return min((math.hypot(q.x_m - tx, q.y_m - ty) for q in pts if q.kind == "corner"), default=math.inf)


def corner_trials(turn_deg: float, convex: bool, noise_m: float, n: int, seed: int, params: CssParams) -> np.ndarray:
    """Nearest-corner error (m; inf when none) of n scans at 3-27 m."""
    rng = np.random.default_rng(seed)
    world = corner_world(turn_deg, convex)
    errs: list[float] = []
    while len(errs) < n:
        pose = corner_pose(world, rng, rng.uniform(3.0, 27.0))
        if pose is None:
            continue
        r = raycast(world, pose, A05, range_noise_m=noise_m, rng=rng)
        errs.append(nearest_corner_error(extract(r, A05, params).points, pose))
    return np.asarray(errs)


#: Seen from outside (convex) a corner shows both legs at <= 60 deg incidence only when
#: it turns >= 60 deg, from inside only when it turns <= 120 deg.
CORNER_CASES = [(t, cx) for t in (20, 30, 45, 60, 90, 120, 150) for cx in (False, True) if (t >= 60 if cx else t <= 120)]

#: Measured with the defaults (1 cm range noise, 60 scans each, seeds as in the test):
#: median and 90th percentile of the error of detected corners, cm.
CORNER_MEASURED_CM: dict[tuple[int, bool], tuple[float, float]] = {}

def corner_kappa_sigma(turn_deg: float) -> float:
    """sigma |kappa| at the vertex of a sharp corner turning tau after Gaussian smoothing
    of x(s), y(s) (arc length s, unit legs u1, u2), at every scale: C'(0) = (u1 + u2) /
    2, C''(0) = (u2 - u1) g(0), so kappa = |C' x C''| / |C'|^3 = sin(tau) g(0) /
    cos^3(tau / 2) and sigma |kappa| = 2 tan(tau / 2) / (cos(tau / 2) sqrt(2 pi)); its
    small-angle limit is tau / sqrt(2 pi) = 0.399 tau (1.27x that at 60 deg, 3.3x at
    120 deg). The floor 0.40 is reached at tau = 49.4 deg."""
    t = math.radians(turn_deg)
    return 2.0 * math.tan(t / 2.0) / (math.cos(t / 2.0) * math.sqrt(2.0 * math.pi))


def corner_table(params: CssParams, noise_m: float, n: int = 60) -> list[tuple[int, bool, float, float, float]]:
    """(turn_deg, convex, detection rate, median cm, p90 cm) of every case."""
    rows = []
    for i, (turn, convex) in enumerate(CORNER_CASES):
        e = corner_trials(turn, convex, noise_m, n, 100 + i, params)
        det = e <= 0.30
        med = float(np.median(e[det])) * 100 if det.any() else math.nan
        p90 = float(np.percentile(e[det], 90)) * 100 if det.any() else math.nan
        rows.append((turn, convex, float(det.mean()), med, p90))
    return rows


def print_corner_table(rows: list[tuple[int, bool, float, float, float]], title: str) -> None:
    print(f"\n{title}\n| turn deg | seen from | sigma|kappa| | detected | median cm | p90 cm |\n|---|---|---|---|---|---|")
    for turn, convex, det, med, p90 in rows:
        side = "outside" if convex else "inside"
        print(f"| {turn} | {side} | {corner_kappa_sigma(turn):.2f} | {det:.2f} | {med:.1f} | {p90:.1f} |")


@pytest.mark.parametrize("noise_m", [0.01, 0.03])
def test_corner_detection_and_localisation_per_angle(noise_m: float) -> None:
    """Detection follows the identification floor: a corner whose sigma |kappa|
    (corner_kappa_sigma: 60 deg and up) is >= 1.15 x min_kappa_sigma is found in >= 95 %
    of the scans (measured 100 %), one <= 0.85 x the floor (30 deg and below) in <= 5 %
    (measured 0 %); 45 deg (0.36, 0.89 x the floor) is reported, not bounded (0 % at 1
    cm noise, 33 % at 3 cm: the noise's own curvature). Localisation of detected corners:
    median and p90 within 2x the measured values (CORNER_BOUNDS_CM)."""
    rows = corner_table(P, noise_m)
    print_corner_table(rows, f"corners, {noise_m * 100:.0f} cm range noise, defaults")
    for turn, convex, det, med, p90 in rows:
        ks = corner_kappa_sigma(turn)
        if ks >= 1.15 * P.min_kappa_sigma:
            assert det >= (0.80 if (turn, convex) == (150, False) else 0.95), (turn, convex, det)
            b_med, b_p90 = CORNER_BOUNDS_CM[noise_m]
            assert med <= b_med and p90 <= b_p90, (turn, convex, med, p90)
        elif ks <= 0.85 * P.min_kappa_sigma and noise_m <= 0.01:
            # with 3 cm noise the noise's own curvature lifts some weak corners over
            # the floor (45 deg: 33 %): reported in the table, not bounded
            assert det <= 0.05, (turn, convex, det)


#: Bounds (cm) for (median, p90) of detected corners: 2x the worst measured over angles
#: (1 cm noise: medians 0.7-1.3, p90 1.7-2.7; 3 cm: medians 2.2-3.9, p90 5.3-8.5; since the
#: 4-point split test, 3 cm at the default 1 cm corner_fit_noise_m: medians 2.0-4.3, p90 5.4-14.3).
CORNER_BOUNDS_CM = {0.01: (2.6, 5.4), 0.03: (7.8, 17.0)}


# --- coarse-to-fine tracking (A5) -----------------------------------------------------
def double_corner(t1_deg: float = 60.0, t2_deg: float = 40.0, gap_m: float = 0.5) -> World:
    """A 3 m leg along +x to the origin, a corner turning left by t1 there, a piece of
    ``gap_m``, a second corner turning t2, a 3 m leg. At sigma_max = 0.4 m the two
    corners (1.25 sigma apart) merge into one |kappa| extremum between them, weighted
    towards the sharper; at sigma_min they are apart and the higher curvature is the
    first corner (the paper's choice when tracking)."""
    h1 = math.radians(t1_deg)
    p2 = (gap_m * math.cos(h1), gap_m * math.sin(h1))
    h2 = h1 + math.radians(t2_deg)
    p3 = (p2[0] + 3.0 * math.cos(h2), p2[1] + 3.0 * math.sin(h2))
    pts = [(-3.0, 0.0), (0.0, 0.0), p2, p3]
    return World(np.array([[*pts[i], *pts[i + 1]] for i in range(3)]))


def double_corner_errors(params: CssParams, n: int = 40, seed: int = 2) -> np.ndarray:
    """Error (m) of the nearest corner to the first corner, from n poses 5-15 m away on
    the outer side (noiseless)."""
    world = double_corner()
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        d = rng.uniform(5.0, 15.0)
        lx, ly = d * math.cos(math.radians(-40.0)), d * math.sin(math.radians(-40.0))
        lx, ly = lx + rng.uniform(-2.0, 2.0), ly + rng.uniform(-2.0, 2.0)
        phi = math.atan2(-ly, -lx) + rng.uniform(-0.3, 0.3)
        r = raycast(world, (lx, ly, phi), A05)
        out.append(nearest_corner_error(extract(r, A05, params).points, (lx, ly, phi)))
    return np.asarray(out)


def test_tracking_localises_at_sigma_min_not_sigma_max() -> None:
    """The dominant point identified at coarse scale must be localised at sigma_min.
    Without tracking (the position of the identification scale), the point lies between
    the two corners: measured median 13.3 cm without refinement, 3.2 cm with it; with
    tracking 1.4 cm and 0. With refinement the default 1 m fit of the side towards the
    second corner ends at it (the split test, next test), so the lines are the true legs
    and only the choice of the nearest raw point (from tracking) matters: the
    intersection is then exact."""
    off = double_corner_errors(P.with_(refine_corners=False))
    assert np.all(off < 0.30)
    assert np.median(off) <= 0.028, np.median(off)  # measured 0.014
    on = double_corner_errors(P)
    assert np.all(on < 0.30)
    assert np.median(on) <= 1e-6, np.median(on)  # measured < 1e-14 (exact line intersection)
    assert np.percentile(on, 90) <= 1e-6, np.percentile(on, 90)


def weak_neighbour_errors(t1: float, t2: float, gap_m: float, noise_m: float, params: CssParams,
                          impl: Impl, n: int = 40, seed: int = 2) -> np.ndarray:
    """Error (m) of the corner nearest the first corner of ``double_corner(t1, t2,
    gap_m)`` (t2 below the identification floor: no dominant point) from n poses 5-15 m
    away on its outer side, range noise ``noise_m``."""
    world = double_corner(t1, t2, gap_m)
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        d = rng.uniform(5.0, 15.0)
        lx, ly = d * math.cos(math.radians(-40.0)), d * math.sin(math.radians(-40.0))
        lx, ly = lx + rng.uniform(-2.0, 2.0), ly + rng.uniform(-2.0, 2.0)
        phi = math.atan2(-ly, -lx) + rng.uniform(-0.3, 0.3)
        r = raycast(world, (lx, ly, phi), A05, range_noise_m=noise_m, rng=rng)
        out.append(nearest_corner_error(extract(r, A05, params, impl=impl).points, (lx, ly, phi)))
    return np.asarray(out)


#: (first corner deg, weak second corner deg, gap m, range noise m) -> measured median and
#: p90 (cm) of the refined corner's error: with the split test (defaults, but
#: corner_fit_noise_m = the range noise where it exceeds the default 1 cm: the parameter
#: states the scanner's noise) and without it (corner_fit_split_p 0: the fit crosses the
#: weak corner), and the unrefined corner's median (refine_corners off). 40 poses, seed
#: 2; numpy and compiled give the same errors.
WEAK_NEIGHBOUR_MEASURED_CM: dict[tuple[int, int, float, float],
                                 tuple[tuple[float, float], tuple[float, float], float]] = {
    (60, 40, 0.3, 0.0): ((0.0, 0.11), (10.4, 13.4), 1.80),
    (60, 40, 0.5, 0.0): ((0.0, 0.0), (8.45, 12.4), 1.67),
    (60, 40, 0.3, 0.01): ((1.36, 4.45), (11.2, 15.0), 2.66),
    (60, 40, 0.5, 0.01): ((0.94, 1.90), (8.59, 12.4), 2.22),
    (60, 40, 0.7, 0.01): ((0.81, 2.00), (3.30, 7.25), 2.41),
    (90, 30, 0.5, 0.01): ((1.07, 3.49), (5.93, 9.74), 2.78),
    (90, 45, 0.5, 0.01): ((1.02, 2.29), (1.41, 9.05), 2.86),
    (90, 30, 0.3, 0.01): ((1.77, 12.05), (8.26, 12.2), 2.76),
    (60, 40, 0.5, 0.03): ((3.52, 11.72), (9.41, 14.6), 4.33),
}


@pytest.mark.parametrize("case", sorted(WEAK_NEIGHBOUR_MEASURED_CM))
def test_refinement_next_to_a_weak_corner(case: tuple[int, int, float, float]) -> None:
    """A corner with a weaker one (below the identification floor, so no dominant point
    bounds the fit) 0.3-0.7 m along one leg: the side's 1 m line fit must end at the weak
    corner (refine.split_side), else the line tilts and the intersection moves 3-11 cm
    (median, measured without the split). Bounds: 2x the measured median and p90 (1e-4
    cm where the noiseless fit is exact: measured < 1e-12 cm); numpy and compiled agree
    to 1e-9 m; and in every case the refined median beats the unrefined corner's (the
    split test runs from 4 points: from 5, a 30 deg neighbour 0.3 m away gave 4.8 cm
    against 2.8 cm unrefined; with 3 cm noise corner_fit_noise_m must say so: at the
    default 1 cm, 5.5 cm against 4.3). Still worse than unrefined at p90 in those two
    cases (docs/extractor.md): a 30 deg neighbour 0.3 m away, where the short piece shows
    2 raw points and the fit takes the far leg, and 3 cm noise."""
    t1, t2, gap, noise = case
    (med, p90), (med_nosplit, _), med_unrefined = WEAK_NEIGHBOUR_MEASURED_CM[case]
    params = P.with_(corner_fit_noise_m=max(noise, P.corner_fit_noise_m))
    e = weak_neighbour_errors(t1, t2, gap, noise, params, "compiled")
    e_np = weak_neighbour_errors(t1, t2, gap, noise, params, "numpy")
    assert np.allclose(e, e_np, rtol=0.0, atol=1e-9), np.abs(e - e_np).max()
    assert np.all(e < 0.30), e.max()
    got_med, got_p90 = float(np.median(e)) * 100, float(np.percentile(e, 90)) * 100
    assert got_med <= max(2.0 * med, 1e-4), (got_med, med)
    assert got_p90 <= max(2.0 * p90, 1e-4), (got_p90, p90)
    unrefined = weak_neighbour_errors(t1, t2, gap, noise, params.with_(refine_corners=False), "compiled")
    assert float(np.median(unrefined)) * 100 == pytest.approx(med_unrefined, abs=0.01)
    assert got_med < float(np.median(unrefined)) * 100, (got_med, np.median(unrefined))
    if med_nosplit > 2.0 * max(2.0 * med, 1e-4):
        # the geometry exercises the split: without it the bound fails
        nosplit = weak_neighbour_errors(t1, t2, gap, noise, params.with_(corner_fit_split_p=0.0), "compiled")
        assert float(np.median(nosplit)) * 100 > 2.0 * med, np.median(nosplit)


# --- poles and trunks -----------------------------------------------------------------
POLE_RADII = (0.03, 0.05, 0.10, 0.15, 0.25, 0.40)
#: the far end is 28 m: a pole at 30 m lies half beyond max_range_m (its edge beams are gaps).
POLE_RANGES = (2.0, 5.0, 10.0, 15.0, 20.0, 28.0)
#: trunks up to R 0.40 m show a bounding-box diagonal up to sqrt(5) R = 0.89 m.
P_TRUNKS = P.with_(small_extent_m=1.0)


class PoleCell(NamedTuple):
    """One cell of the pole table: over the beam phases where the pole was detected,
    the mean centre error along the ray (radial) and across it (lateral), the RMS error
    (m), and the RMS of the along-ray error in units of the detection's own stated
    along-ray std (1 = honest, > 1 overconfident), and the mean stated std (m)."""

    detected: float
    radial_m: float
    lateral_m: float
    rms_m: float
    radial_nrms: float
    radial_std_m: float


def pole_cell(radius_m: float, dist_m: float, noise_m: float, phases: int = 96, seed: int = 0,
              params: CssParams = P_TRUNKS) -> PoleCell:
    """:class:`PoleCell` of a pole of radius R at range D, over ``phases`` beam phases
    evenly spread over one beam spacing (the mean is then the expectation over the
    phase), random bearing."""
    rng = np.random.default_rng(seed)
    rad, lat, tot, nrad, std = [], [], [], [], []
    for i in range(phases):
        psi = round(rng.uniform(-0.5, 0.5) / DA) * DA  # on a beam: phi alone sets the phase
        cx, cy = dist_m * math.cos(psi), dist_m * math.sin(psi)
        phi = (i + 0.5) / phases * DA
        world = World(circles=np.array([[cx, cy, radius_m]]))
        r = raycast(world, (0.0, 0.0, phi), A05, range_noise_m=noise_m, rng=rng)
        pts = [q for q in extract(r, A05, params).points if q.kind == "point"]
        if not pts:
            continue
        c, s = math.cos(phi), math.sin(phi)
        tx, ty = c * cx + s * cy, -s * cx + c * cy
        ux, uy = tx / dist_m, ty / dist_m
        ex, ey = pts[0].x_m - tx, pts[0].y_m - ty
        u = np.array([ux, uy])
        sd = math.sqrt(float(u @ pts[0].cov_xy @ u))
        rad.append(ex * ux + ey * uy)
        lat.append(-ex * uy + ey * ux)
        tot.append(math.hypot(ex, ey))
        nrad.append(rad[-1] / sd)
        std.append(sd)
    if not tot:
        return PoleCell(0.0, math.nan, math.nan, math.nan, math.nan, math.nan)
    return PoleCell(len(tot) / phases, float(np.mean(rad)), float(np.mean(lat)),
                    float(np.sqrt(np.mean(np.square(tot)))), float(np.sqrt(np.mean(np.square(nrad)))),
                    float(np.mean(std)))


def pole_table(noise_m: float, cell: Callable[..., PoleCell] = pole_cell) -> list[tuple[float, float, PoleCell]]:
    return [(r, d, cell(r, d, noise_m)) for r in POLE_RADII for d in POLE_RANGES]


@pytest.mark.parametrize("noise_m", [0.0, 0.01])
def test_pole_centre_is_unbiased_where_resolved_and_honest_elsewhere(noise_m: float) -> None:
    """Poles and trunks R 0.03-0.40 m at 2-28 m; w = 2 asin(R/D) / Delta is the pole's
    width in beam spacings, and a pole shows floor(w) or floor(w) + 1 hits over the beam
    phase (small_min_points = 2 needed). Three kinds of cell (docs/extractor.md):

    - w >= 2 (resolved: always >= 2 hits, always detected, every phase counts): the mean
      centre error over the phase, along and across the ray, is <= 2 cm (measured: along
      <= 1.7 cm, at R 0.25 m, 28 m, w 2.0; across 0.0 by symmetry), and one scan's RMS is
      <= 2x the beam-spacing model D Delta / sqrt(12) + 1 cm (measured ratio <= 1.1).
    - 1 <= w < 2 (unresolved): detected only in the phases that put 2 hits on it, whose
      width then reads one spacing, more than the truth: the centre lies too far by up
      to 13 cm (R 0.15 m at 28 m, w 1.2). One scan cannot know: two hit ranges fit every
      radius of the width interval. So 2 cm is out of reach there, and the detection's
      stated along-ray std carries the radius ambiguity: the along-ray error in units of
      that std has RMS <= 2 (measured <= 1.4 noiseless and at 1 cm), i.e. the bias is
      inside the stated 2 sigma.
    - w < 1: one hit at most, never detected (checked: rate 0).
    In every detected cell the along-ray RMS in stated stds is <= 2 (honest or
    conservative; measured <= 1.4)."""
    rows = pole_table(noise_m)
    print(f"\npole centres, {noise_m * 100:.0f} cm noise\n"
          "| R m | D m | beams w | detected | radial cm | lateral cm | RMS cm | stated radial std cm | radial RMS / std |\n"
          "|---|---|---|---|---|---|---|---|---|")
    kinds = {"resolved": 0, "unresolved": 0, "unseen": 0}
    for radius, dist, c in rows:
        width_beams = 2.0 * math.asin(min(radius / dist, 1.0)) / DA
        print(f"| {radius:.2f} | {dist:.0f} | {width_beams:.1f} | {c.detected:.2f} | {c.radial_m * 100:.1f} | "
              f"{c.lateral_m * 100:.1f} | {c.rms_m * 100:.1f} | {c.radial_std_m * 100:.1f} | {c.radial_nrms:.2f} |")
        if width_beams >= 2.0:
            assert c.detected == 1.0, (radius, dist, c)
            assert abs(c.radial_m) <= 0.02 and abs(c.lateral_m) <= 0.02, (radius, dist, c)
            assert c.rms_m <= 2.0 * (dist * DA / math.sqrt(12.0) + 0.01), (radius, dist, c)
            kinds["resolved"] += 1
        elif width_beams >= 1.0:
            assert 0.0 < c.detected < 1.0, (radius, dist, c)
            assert abs(c.lateral_m) <= 0.02, (radius, dist, c)
            assert abs(c.radial_m) <= 2.0 * c.radial_std_m, (radius, dist, c)
            kinds["unresolved"] += 1
        else:
            assert c.detected == 0.0, (radius, dist, c)
            kinds["unseen"] += 1
        if c.detected > 0.0:
            assert c.radial_nrms <= 2.0, (radius, dist, c)
    assert kinds == {"resolved": 22, "unresolved": 6, "unseen": 8}, kinds


def test_tracking_takes_the_higher_curvature_of_two_candidates() -> None:
    """A5's rule on a hand-made scale-space map: one strong extremum at the top scale
    (sample 10), two candidates within the gate one scale finer (8 with |kappa| 3, 12
    with |kappa| 5), each continued below. The track must follow 12, the higher (not
    the first, not the nearer)."""
    from services.extractor import css

    p = P.with_(n_scales=3, sigma_min=0.1, sigma_tr=0.4, sigma_max=0.4, identify="sigma_max")
    t, s = 30, 3
    ext = np.zeros((t, s), dtype=bool)
    kabs = np.zeros((t, s))
    ext[10, 2], kabs[10, 2] = True, 4.0
    ext[8, 1], kabs[8, 1] = True, 3.0
    ext[12, 1], kabs[12, 1] = True, 5.0
    ext[8, 0], kabs[8, 0] = True, 6.5
    ext[12, 0], kabs[12, 0] = True, 6.0
    strong = kabs * 0.4 >= p.min_kappa_sigma
    sig_samples = tuple(x / p.resample_step_m for x in p.sigmas())
    tracks = css.track(ext, kabs, strong, np.zeros(t, dtype=np.intp), p, sig_samples)
    assert [(tr.pos, tr.scale_idx) for tr in tracks] == [(12, 2)]
