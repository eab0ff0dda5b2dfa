"""Known answers for the rules of A1-A5 that the other known-answer tests do not pin,
each run on both implementations: the numpy reference and the compiled kernel.

These tests exist because mutating the compiled kernel (services/extractor/_csskernel.c)
one rule at a time left some mutants alive: every test of the numpy path, the oracle,
the real-data floors and even the kernel-against-numpy agreement test (whose scans never
exercise the rule) still passed. Each test below names the rule it pins and the mutant
it kills; docs/extractor.md ("Mutation check") lists every mutant and what kills it.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
import pytest

from services.extractor import CssParams, DominantPoint, extract
from services.extractor.poles import (
    circle_centre,
    pole_extra_std_m,
    radius_ambiguity_std_m,
    trunk_extra_std_m,
)
from services.extractor.refine import covariance_one
from services.extractor.synth import World, car_park, raycast
from tests.test_extractor_known import (
    A05,
    DA,
    P,
    corner_kappa_sigma,
    corner_world,
    double_corner,
    nearest_corner_error,
)

Impl = Literal["numpy", "compiled"]
IMPLS: tuple[Impl, Impl] = ("numpy", "compiled")


# --- A4: curvature of a smoothed corner -------------------------------------------------
#: sigma_min 0.3 m: 4 resampling steps, so the sampled kernels are the Gaussian's.
P_KAPPA = P.with_(sigma_min=0.3, sigma_tr=0.3, min_kappa_sigma=0.1, refine_corners=False)


@pytest.mark.parametrize("impl", IMPLS)
def test_kappa_of_a_corner_is_the_smoothed_corners(impl: Impl) -> None:
    """kappa_abs (at sigma_min) of noiseless corners turning 30-60 deg at 3-6 m equals
    corner_kappa_sigma / sigma_min within 5 % (measured: -2.8 %..+0.4 %; the
    polygon of the beams cuts the vertex by up to a beam spacing, and the nearest
    resampled sample is up to half a step from it). Kills: curvature doubled, x 1.1, or
    the wrong power of the speed, in either implementation."""
    worst = 0.0
    for turn in (30, 45, 60):
        world = corner_world(turn, convex=turn >= 60)
        rng = np.random.default_rng(turn)
        for dist in (3.0, 6.0):
            for _ in range(6):
                off = math.radians(rng.uniform(-10.0, 10.0))
                lx, ly = dist * math.cos(off), dist * math.sin(off)
                phi = math.atan2(-ly, -lx) + rng.uniform(-0.3, 0.3)
                pts = [q for q in extract(raycast(world, (lx, ly, phi), A05), A05, P_KAPPA, impl=impl).points
                       if q.kind == "corner"]
                assert pts, (turn, dist)
                k = max(q.kappa_abs for q in pts) * P_KAPPA.sigma_min
                worst = max(worst, abs(k / corner_kappa_sigma(turn) - 1.0))
    assert worst <= 0.05, worst


# --- A5: coarse-to-fine tracking takes the higher |kappa| -------------------------------
def first_corner_errors(impl: Impl, params: CssParams, t2_deg: float, gap_m: float, reverse: bool,
                        n: int = 20, seed: int = 2) -> np.ndarray:
    """Error (m) of the corner nearest to the sharper (60 deg) corner of
    ``double_corner(60, t2_deg, gap_m)``, from n noiseless poses 5-15 m away, the scan
    in increasing bearing or (``reverse``) decreasing: then the sharper corner is the
    later candidate."""
    world = double_corner(60.0, t2_deg, gap_m)
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        d = rng.uniform(5.0, 15.0)
        lx = d * math.cos(math.radians(-40.0)) + rng.uniform(-2.0, 2.0)
        ly = d * math.sin(math.radians(-40.0)) + rng.uniform(-2.0, 2.0)
        phi = math.atan2(-ly, -lx) + rng.uniform(-0.3, 0.3)
        r, a = raycast(world, (lx, ly, phi), A05), A05
        if reverse:
            r, a = r[::-1].copy(), a[::-1].copy()
        out.append(nearest_corner_error(extract(r, a, params, impl=impl).points, (lx, ly, phi)))
    return np.asarray(out)


@pytest.mark.parametrize("impl", IMPLS)
def test_tracking_follows_the_higher_kappa_in_either_scan_direction(impl: Impl) -> None:
    """A5: going finer, a track moves to the candidate of highest |kappa| within its
    gate, not to the first one in scan order. On double corners of 60 and 50 deg 0.4-0.6
    m apart the coarse extremum splits into two candidates within one gate: the track
    must end on the sharper corner whether it comes first or second in the scan.
    Measured (refinement off: the raw point nearest the tracked position): median 1.7
    cm, max 4.3-5.0 cm, both directions, both implementations; bounds 2x. Taking the
    first candidate puts the corner on the 50 deg one (max 0.40-0.61 m) in one direction.
    Removing the tracking (localising at the identification scale) fails it too."""
    p = P.with_(refine_corners=False)
    for gap in (0.4, 0.5, 0.6):
        for reverse in (False, True):
            e = first_corner_errors(impl, p, 50.0, gap, reverse)
            assert np.median(e) <= 0.034 and e.max() <= 0.10, (gap, reverse, np.median(e), e.max())


# --- A1: the end margin -------------------------------------------------------------------
def short_leg_detection(impl: Impl, leg_m: float, n: int = 20, seed: int = 5) -> float:
    """Detection rate of a right-angle corner whose second leg is ``leg_m`` long (the
    scan segment ends there), from n noiseless poses 4-10 m away."""
    world = World(np.array([[-3.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, -leg_m]]))
    rng = np.random.default_rng(seed)
    found = 0
    for _ in range(n):
        d, ang = rng.uniform(4.0, 10.0), math.radians(rng.uniform(20.0, 70.0))
        lx, ly = d * math.cos(ang), d * math.sin(ang)
        pose = (lx, ly, math.atan2(-ly, -lx))
        r = raycast(world, pose, A05)
        found += nearest_corner_error(extract(r, A05, P, impl=impl).points, pose) <= 0.10
    return found / n


@pytest.mark.parametrize("impl", IMPLS)
def test_a_corner_within_the_end_margin_is_not_identified(impl: Impl) -> None:
    """Extrema closer than end_margin_sigma x sigma to a segment end are end effects of
    the point-reflected extension and are dropped, so a corner is identified only when
    its peak at sigma_tr (0.33 m, margin 5 samples = 0.375 m) is clear of the end.
    Measured detection rate by leg length: 0.15-0.30 m: 0; 0.35 m: 0.23; 0.40 m: 0.83;
    >= 0.5 m: 1 (0.95 from other poses at 0.5 m: asserted from 0.6 m). Kills: the margin
    removed."""
    for leg in (0.15, 0.25):
        assert short_leg_detection(impl, leg) == 0.0, leg
    for leg in (0.6, 1.0):
        assert short_leg_detection(impl, leg) == 1.0, leg


# --- covariance -----------------------------------------------------------------------
def _one(impl: Impl, r: np.ndarray, a: np.ndarray, p: CssParams, kind: str) -> DominantPoint:
    pts = [q for q in extract(r, a, p, impl=impl).points if q.kind == kind]
    assert len(pts) == 1, pts
    return pts[0]


@pytest.mark.parametrize("impl", IMPLS)
def test_covariances_are_the_documented_sums(impl: Impl) -> None:
    """A corner's covariance is the polar range/bearing noise through the Jacobian plus
    (loc_std_per_sigma x sigma_min)^2 I; a pole's the polar noise plus, across the ray,
    trunk_extra_std_m^2 ((D Delta / sqrt(12))^2, the beam spacing's uniform error, plus
    (0.15 R)^2, the shape term) and, along it, the radius ambiguity (larger than the
    spacing term for 3 hits) plus the shape term. Exact (1e-12 m^2). Kills: the
    localisation term, the bearing term, the pole's extra term or its ambiguity dropped."""
    world = corner_world(90, convex=True)
    pose = (8.0, 0.5, math.pi)
    r = raycast(world, pose, A05)
    for p in (P, P.with_(loc_std_per_sigma=1.5, bearing_noise_rad=0.01, range_noise_m=0.05)):
        q = _one(impl, r, A05, p, "corner")
        extra = p.loc_std_per_sigma * p.sigma_min
        want = covariance_one(q.range_m, q.bearing_rad, extra, p)
        assert np.allclose(q.cov_xy, want, rtol=0.0, atol=1e-12), (q.cov_xy, want)
        # and the polar part is what the parameters say: range along the beam, bearing across
        u = np.array([math.cos(q.bearing_rad), math.sin(q.bearing_rad)])
        v = np.array([-u[1], u[0]])
        assert u @ q.cov_xy @ u == pytest.approx(p.range_noise_m**2 + extra**2, abs=1e-12)
        assert v @ q.cov_xy @ v == pytest.approx((q.range_m * p.bearing_noise_rad) ** 2 + extra**2, abs=1e-12)
    ranges = np.full(A05.size, np.nan)
    ranges[180:183] = [10.0, 9.95, 10.0]
    q = _one(impl, ranges, A05, P, "point")
    hits_r, hits_b = ranges[180:183].tolist(), A05[180:183].tolist()
    _, _, radius = circle_centre(hits_r, hits_b, DA)
    extra = float(trunk_extra_std_m(q.range_m, radius, DA))
    assert extra > q.range_m * DA / math.sqrt(12.0)  # the spacing term and the shape term
    amb = radius_ambiguity_std_m(hits_r, hits_b, DA)
    along, across = pole_extra_std_m(q.range_m, radius, DA, amb)
    assert across == pytest.approx(extra, abs=1e-15)
    # 3 hits: the radius ambiguity along the ray exceeds the beam-spacing term
    assert amb > 1.2 * q.range_m * DA / math.sqrt(12.0)
    assert along == pytest.approx(math.sqrt(amb**2 + (0.15 * radius) ** 2), abs=1e-12)
    assert np.allclose(q.cov_xy, covariance_one(q.range_m, q.bearing_rad, across, P, along),
                       rtol=0.0, atol=1e-12)
    u = np.array([math.cos(q.bearing_rad), math.sin(q.bearing_rad)])
    v = np.array([-u[1], u[0]])
    assert u @ q.cov_xy @ u == pytest.approx(P.range_noise_m**2 + along**2, abs=1e-12)
    assert v @ q.cov_xy @ v == pytest.approx((q.range_m * P.bearing_noise_rad) ** 2 + across**2, abs=1e-12)


# --- small objects (poles and trunks) ------------------------------------------------------
@pytest.mark.parametrize("impl", IMPLS)
def test_small_object_rules_on_hand_made_scans(impl: Impl) -> None:
    """A small object is a segment of >= small_min_points (2) points within
    small_extent_m whose neighbouring beams are free (no return, or a farther one): a
    nearer neighbour may hide its edge, so its centre is unknown. Kills: the point count
    or the free-neighbour test removed."""
    def poles(ranges: dict[int, float]) -> int:
        r = np.full(A05.size, np.nan)
        for i, v in ranges.items():
            r[i] = v
        return sum(q.kind == "point" for q in extract(r, A05, P, impl=impl).points)

    assert poles({180: 10.0, 181: 10.0}) == 1
    assert poles({180: 10.0}) == 0  # one point: not a small object
    assert poles({179: 20.0, 180: 10.0, 181: 10.0}) == 1  # farther neighbour: free
    assert poles({179: 6.0, 180: 10.0, 181: 10.0}) == 0  # nearer neighbour may hide an edge
    assert poles({180: 10.0, 181: 10.0, 182: 6.0}) == 0


def noisy_scenes(noise_m: float, n: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """(ranges, angles) of double corners of random turns and gaps seen from random poses,
    with range noise: many fine-scale extrema near each corner, so the tracking gate,
    the 5-point extremum rule and the highest-|kappa| choice all decide."""
    rng = np.random.default_rng(seed)
    out: list[tuple[np.ndarray, np.ndarray]] = []
    while len(out) < n:
        world = double_corner(rng.uniform(30.0, 120.0), rng.uniform(20.0, 90.0), rng.uniform(0.2, 1.2))
        d = rng.uniform(4.0, 15.0)
        lx = d * math.cos(math.radians(-40.0)) + rng.uniform(-2.0, 2.0)
        ly = d * math.sin(math.radians(-40.0)) + rng.uniform(-2.0, 2.0)
        phi = math.atan2(-ly, -lx) + rng.uniform(-0.3, 0.3)
        out.append((raycast(world, (lx, ly, phi), A05, range_noise_m=noise_m, rng=rng), A05))
    return out


@pytest.mark.parametrize(
    ("noise_m", "params"), [(0.02, P), (0.05, P), (0.03, P.with_(track_gate_sigma=3.0))], ids=["2cm", "5cm", "gate3"])
def test_kernel_tracks_as_the_reference_where_tracking_has_choices(noise_m: float, params: CssParams) -> None:
    """The compiled kernel gives the numpy reference's points (1e-9 m) on noisy double
    corners and car parks, where the tracker has several candidates per gate (the 1 cm
    car parks of tests/test_extractor.py rarely give it any). Kills, in the kernel: the
    gate doubled, the 3-point extremum rule, refinement's guards (reach, two points a
    side); with a 3-sigma gate (reaching across segment ends): tracks leaving their
    segment."""
    from tests.test_extractor import same_points

    scenes = noisy_scenes(noise_m, 30, seed=int(noise_m * 1000))
    rng = np.random.default_rng(int(noise_m * 1000))
    for seed in range(10):
        pose = (rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-0.3, 0.3))
        scenes.append((raycast(car_park(seed=seed), pose, A05, range_noise_m=noise_m, rng=rng), A05))
    n = 0
    for r, a in scenes:
        pa = extract(r, a, params, impl="numpy").points
        same_points(pa, extract(r, a, params, impl="compiled").points)
        n += len(pa)
    assert n >= 60  # measured 78-85: the scenes do give points


# --- corner refinement: the fit window ends at a bend ------------------------------------
def _polyline(legs: list[tuple[float, int]], step_m: float = 0.1) -> tuple[list[float], list[float]]:
    """Points every ``step_m`` along legs (turn deg before the leg, points on it)."""
    xs, ys, x, y, h = [], [], 0.0, 0.0, 0.0
    for turn_deg, n in legs:
        h += math.radians(turn_deg)
        for _ in range(n):
            x, y = x + step_m * math.cos(h), y + step_m * math.sin(h)
            xs.append(x)
            ys.append(y)
    return xs, ys


def test_split_side_ends_the_fit_window_at_the_nearest_bend() -> None:
    """refine.split_side on hand-made noiseless sides: 3 points on a line, a 30 deg bend,
    3 points, a 60 deg bend, 4 points. The best single break is the sharper, farther bend
    (5 points inner); the test is repeated on the inner part, so the window ends at the
    nearer bend: the 3 collinear points, counted from the corner at either end. Kills:
    no repetition (5 points), no split (10), the inner part taken at the wrong end.
    ``corner_fit_split_p`` 0 never splits; a noise floor above the bends' residuals
    (corner_fit_noise_m 0.5 m) does not split either."""
    from services.extractor.refine import split_side

    xs, ys = _polyline([(0.0, 3), (30.0, 3), (60.0, 4)])
    n = len(xs)
    assert split_side(xs, ys, 0, n, False, 0.0, 0.0, P) == (0, 3)
    assert split_side(xs[::-1], ys[::-1], 0, n, True, 0.0, 0.0, P) == (n - 3, n)
    assert split_side(xs, ys, 0, n, False, 0.0, 0.0, P.with_(corner_fit_split_p=0.0)) == (0, n)
    assert split_side(xs, ys, 0, n, False, 0.0, 0.0, P.with_(corner_fit_noise_m=0.5)) == (0, n)
    straight_x, straight_y = _polyline([(0.0, 10)])
    assert split_side(straight_x, straight_y, 0, 10, False, 0.0, 0.0, P) == (0, 10)


def test_refinement_split_is_the_same_in_both_implementations() -> None:
    """The split changes the refined corner only through the fit windows: on the weak
    neighbour geometry (a 40 deg corner 0.3 m from a 60 deg one), the compiled kernel's
    corners equal numpy's to 1e-9 m for the defaults, a stricter level and no split,
    and differ between split and no split (so the kernel reads the parameter)."""
    from tests.test_extractor_known import weak_neighbour_errors

    runs = {}
    for label, p in (("default", P), ("strict", P.with_(corner_fit_split_p=1e-6)),
                     ("none", P.with_(corner_fit_split_p=0.0))):
        e = {impl: weak_neighbour_errors(60, 40, 0.3, 0.01, p, impl, n=12) for impl in IMPLS}
        assert np.allclose(e["numpy"], e["compiled"], rtol=0.0, atol=1e-9), label
        runs[label] = e["compiled"]
    assert np.median(runs["none"]) > 3.0 * np.median(runs["default"])
