"""CSS extractor on synthetic scans: corners, rectangles, walls, arcs, noise, the
scale-space property, the oracle and bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st

from services.extractor import NORMALISED_DEFAULTS, CssParams, ExtractorError, extract
from services.extractor.synth import World, car_park, lms_angles, raycast, rectangle
from tests.css_oracle import extract_oracle

P = CssParams()
#: the L of a parked car: corner at the origin, legs of 4.5 m (+x) and 1.8 m (+y).
L_WORLD = World(np.array([[4.5, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.8]]))


def to_laser(pose: tuple[float, float, float], x: float, y: float) -> tuple[float, float]:
    """World point -> laser frame of a laser at ``pose``."""
    lx, ly, phi = pose
    c, s = math.cos(phi), math.sin(phi)
    return c * (x - lx) + s * (y - ly), -s * (x - lx) + c * (y - ly)


def corner_poses(rng: np.random.Generator, res_deg: float, n: int) -> list[tuple[float, float, float]]:
    """Laser poses 5-27 m from the L's corner, incidence on both legs <= 60 deg at the
    corner, from which each leg gets >= 4 beams,
    all within 30 m (both legs well seen), with random heading offsets."""
    a = lms_angles(res_deg)
    out: list[tuple[float, float, float]] = []
    while len(out) < n:
        rng_m = rng.uniform(5.0, 27.0)
        ang = rng.uniform(math.radians(210), math.radians(240))
        lx, ly = rng_m * math.cos(ang), rng_m * math.sin(ang)
        phi = math.atan2(-ly, -lx) + rng.uniform(-0.6, 0.6)
        r = raycast(L_WORLD, (lx, ly, phi), a)
        ok = np.isfinite(r)
        xs, ys = r * np.cos(a + phi) + lx, r * np.sin(a + phi) + ly
        on_a = ok & (np.abs(ys) < 1e-6)
        on_b = ok & (np.abs(xs) < 1e-6)
        if on_a.sum() >= 4 and on_b.sum() >= 4 and np.nanmax(r) < 29.5:
            out.append((lx, ly, phi))
    return out


def corner_errors(res_deg: float, noise_m: float, n: int, seed: int) -> list[float]:
    rng = np.random.default_rng(seed)
    a = lms_angles(res_deg)
    errs = []
    for pose in corner_poses(rng, res_deg, n):
        r = raycast(L_WORLD, pose, a, range_noise_m=noise_m, rng=rng)
        pts = extract(r, a, P).points
        tx, ty = to_laser(pose, 0.0, 0.0)
        errs.append(min((math.hypot(q.x_m - tx, q.y_m - ty) for q in pts), default=math.inf))
    return errs


@pytest.mark.parametrize("res_deg", [0.25, 0.5, 1.0])
def test_right_angle_corner_no_noise_within_3cm(res_deg: float) -> None:
    errs = corner_errors(res_deg, 0.0, 40, seed=int(res_deg * 100))
    assert max(errs) <= 0.03, sorted(errs)[-5:]


@pytest.mark.parametrize("res_deg", [0.25, 0.5, 1.0])
def test_right_angle_corner_1cm_noise_median_5cm(res_deg: float) -> None:
    errs = corner_errors(res_deg, 0.01, 40, seed=7 + int(res_deg * 100))
    assert np.median(errs) <= 0.05
    assert np.mean(np.asarray(errs) <= 0.30) >= 0.9  # detected


def test_corner_covariance_and_fields() -> None:
    a = lms_angles(0.5)
    pose = (-8.0, -6.0, math.atan2(6.0, 8.0))
    r = raycast(L_WORLD, pose, a)
    pts = [q for q in extract(r, a, P).points if q.kind == "corner"]
    assert len(pts) == 1
    q = pts[0]
    assert q.cov_xy.shape == (2, 2)
    assert np.allclose(q.cov_xy, q.cov_xy.T)
    assert np.all(np.linalg.eigvalsh(q.cov_xy) > 0)
    assert math.isclose(q.range_m, math.hypot(q.x_m, q.y_m))
    assert math.isclose(q.bearing_rad, math.atan2(q.y_m, q.x_m))
    assert q.sigma_identified >= P.sigma_tr
    assert q.kappa_abs > 1.0  # a sharp corner at sigma_min = 0.1 m
    assert 0.0 < q.s < 1.0


def visible_corners(rect: np.ndarray, pose: tuple[float, float, float]) -> list[tuple[float, float]]:
    """Vertices of a convex polygon whose two adjacent sides both face the laser."""
    lx, ly, _ = pose
    centre = rect[:, :2].mean(axis=0)
    faces = []
    for x0, y0, x1, y1 in rect:
        nx, ny = y1 - y0, -(x1 - x0)
        mx, my = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
        if (mx - centre[0]) * nx + (my - centre[1]) * ny < 0:
            nx, ny = -nx, -ny
        faces.append((lx - mx) * nx + (ly - my) * ny > 0)
    out = []
    for i in range(4):
        if faces[i] and faces[i - 1]:
            out.append((float(rect[i, 0]), float(rect[i, 1])))
    return out


@pytest.mark.parametrize(
    "car",
    [(10.0, 3.0, -0.6), (8.0, -4.0, 0.2), (15.0, 0.0, 0.8), (6.0, 5.0, 0.3), (12.0, -6.0, -0.9), (7.0, 2.0, 2.5)],
)
def test_rectangle_gives_its_visible_corners(car: tuple[float, float, float]) -> None:
    rect = rectangle(car[0], car[1], 4.5, 1.8, car[2])
    world = World(rect)
    a = lms_angles(0.5)
    pose = (0.0, 0.0, 0.0)
    pts = [q for q in extract(raycast(world, pose, a), a, P).points if q.kind == "corner"]
    expected = visible_corners(rect, pose)
    assert expected, "test geometry must show at least one corner"
    for ex, ey in expected:
        d = min(math.hypot(q.x_m - ex, q.y_m - ey) for q in pts)
        assert d <= 0.05, (ex, ey, d)
    assert len(pts) == len(expected)


def test_straight_wall_and_circular_arcs_give_no_dominant_point() -> None:
    a = lms_angles(0.5)
    for d, phi in [(5.0, 0.0), (10.0, 0.4), (15.0, -0.3)]:
        r = raycast(World(np.array([[d, -20.0, d, 20.0]])), (0.0, 0.0, phi), a)
        assert [q for q in extract(r, a, P).points if q.sigma_identified >= P.sigma_tr] == []
    for radius in (6.0, 10.0):
        world = World(circles=np.array([[radius + 8.0, 1.0, radius]]))
        r = raycast(world, (0.0, 0.0, 0.0), a)
        assert np.isfinite(r).sum() > 50
        assert extract(r, a, P).points == []


def test_noisy_wall_rarely_gives_a_false_corner() -> None:
    rng = np.random.default_rng(3)
    a = lms_angles(0.5)
    trials, false = 200, 0
    for _ in range(trials):
        d, phi = rng.uniform(4.0, 12.0), rng.uniform(-0.6, 0.6)
        r = raycast(World(np.array([[d, -20.0, d, 20.0]])), (0.0, 0.0, phi), a, range_noise_m=0.03, rng=rng)
        pts = extract(r, a, P).points
        false += any(q.kind == "corner" and q.sigma_identified >= P.sigma_tr for q in pts)
    assert false / trials <= 0.01


def test_pole_becomes_a_point_landmark_at_its_centre() -> None:
    a = lms_angles(0.5)
    world = World(np.array([[20.0, -20.0, 20.0, 20.0]]), np.array([[8.0, 1.0, 0.1]]))
    pts = extract(raycast(world, (0.0, 0.0, 0.0), a), a, P).points
    poles = [q for q in pts if q.kind == "point"]
    assert len(poles) == 1
    assert math.hypot(poles[0].x_m - 8.0, poles[0].y_m - 1.0) <= 0.03
    assert math.isnan(poles[0].sigma_identified)
    off = extract(raycast(world, (0.0, 0.0, 0.0), a), a, P.with_(small_objects=False)).points
    assert [q for q in off if q.kind == "point"] == []


@st.composite
def polylines(draw: st.DrawFn) -> World:
    """Random open polylines in front of the laser: 3-6 vertices at x 4-15 m, each
    vertex 1-4 m further left than the previous one (so corners are >= 1 m apart and no
    wall is seen edge-on), turning by >= 10 deg at every vertex."""
    nv = draw(st.integers(3, 6))
    xs = [draw(st.floats(4.0, 15.0)) for _ in range(nv)]
    ys = [-8.0]
    for _ in range(nv - 1):
        ys.append(ys[-1] + draw(st.floats(1.0, 4.0)))
    walls = np.array([[xs[i], ys[i], xs[i + 1], ys[i + 1]] for i in range(nv - 1)])
    # every vertex turns by at least 10 deg: a nearly straight joint has sigma |kappa| at
    # the numerical floor and may cross it between scales
    heading = np.arctan2(walls[:, 3] - walls[:, 1], walls[:, 2] - walls[:, 0])
    turn = np.abs(np.angle(np.exp(1j * np.diff(heading))))
    assume(bool(np.all(turn >= math.radians(10.0))))
    return World(walls)


#: Scale-space causality is a property of the curve, not of its ends: the default
#: accepts extrema from 1 sigma of a segment end (more landmarks on the short real
#: segments), where end effects can come and go between scales; at 2 sigma they cannot.
P_CAUSAL = P.with_(end_margin_sigma=2.0)

#: hypothesis' counterexample to the old form of the test below (FLAKES.md): a corner
#: 0.26 m from the far end of a 10.1 m segment; extrema per scale [1, 0, 1, 0, 0, 0, 0, 0].
NEAR_END_CORNER = World(np.array([[4.0, -8.0, 13.75, -6.328125], [13.75, -6.328125, 14.0, -5.328125],
                                  [14.0, -5.328125, 9.75, -4.203125]]))


@example(NEAR_END_CORNER)
@settings(max_examples=150, deadline=None)
@given(polylines())
def test_no_extremum_appears_going_coarser(world: World) -> None:
    """Causality of the scale space (Section 2.1, what A5's tracking relies on): going
    one scale coarser no |kappa| extremum is created, so every extremum at scale j+1 has
    one at scale j within the tracking gate (max(2, track_gate_sigma x sigma_{j+1})
    samples).

    The old form, "the number of extrema never grows with sigma", was wrong, not the
    code: it counted extrema outside the end margin, a window that moves with sigma
    while the extrema move too. Near an end the point-reflected extension has the
    opposite curvature sign, so a corner's peak drifts away from the end as sigma grows
    (NEAR_END_CORNER: 0.26 m from the end at sigma 0.10-0.12, 0.34 m at 0.15) and the
    ceil() of the margin in samples grows in steps: the corner is in at sigma 0.10, out
    at 0.12 (3 samples from the end, margin 4), in again at 0.15 (4 samples, margin 4).
    Extrema at j+1 are taken outside its end margin (2 sigma: no end effect there);
    their partners at j anywhere but the 2 end samples the 5-point rule cannot judge."""
    a = lms_angles(0.5)
    r = raycast(world, (0.0, 0.0, 0.0), a)
    coarse = extract(r, a, P_CAUSAL, want_scale_space=True).scale_space
    finer = extract(r, a, P_CAUSAL.with_(end_margin_sigma=0.0), want_scale_space=True).scale_space
    assert coarse is not None and finer is not None
    h = P_CAUSAL.resample_step_m
    for cs, fs in zip(coarse, finer, strict=True):
        for j in range(len(cs.sigmas) - 1):
            gate = max(2.0, P_CAUSAL.track_gate_sigma * cs.sigmas[j + 1] / h)
            below = np.asarray(fs.s_at_scale[j]) * fs.length_m / h
            for pos in np.asarray(cs.s_at_scale[j + 1]) * cs.length_m / h:
                assert below.size and np.abs(below - pos).min() <= gate + 1e-6, (
                    j, pos * h, below * h, [len(x) for x in cs.s_at_scale])


#: (params, scans) compared with the oracle: it is slow (closed-form convolutions on a
#: 1 cm grid), the normalised unit most (sigma spans whole segments).
ORACLE_CASES = [(P, 12), (NORMALISED_DEFAULTS, 5), (P.with_(identify="sigma_max"), 6)]


@pytest.mark.parametrize(("params", "n_scans"), ORACLE_CASES)
def test_core_agrees_with_the_independent_oracle(params: CssParams, n_scans: int) -> None:
    """The core's numpy path (sampled kernels on a 7.5 cm resampling, sub-sample peaks) against
    tests/css_oracle.py (the paper's text: exact convolutions of the scan polyline on a
    1 cm grid), corner refinement off. Measured on these scans (car parks, 1 cm noise),
    the three cases: 0-3 points of 42-51 without a partner within 5 cm either way;
    position differences median 0.3-0.5 cm, p90 0.7-1.0 cm; |kappa| at sigma_min
    median relative difference 2-4.4 % (the resampled polyline cuts a corner by up to
    half a step); identification scales differ for <= 2 points. Bounds: 2x those."""
    params = params.with_(refine_corners=False)
    rng = np.random.default_rng(11)
    a = lms_angles(0.5)
    dpos, dkap = [], []
    n_fast = n_ref = lonely = same_sigma = 0
    for seed in range(n_scans):
        pose = (rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-0.3, 0.3))
        r = raycast(car_park(seed=seed), pose, a, range_noise_m=0.01, rng=rng)
        fast = [q for q in extract(r, a, params, impl="numpy").points if q.kind == "corner"]
        ref = extract_oracle(r, a, params)
        n_fast += len(fast)
        n_ref += len(ref)
        for f in fast:
            d, o = min(((math.hypot(f.x_m - o["x_m"], f.y_m - o["y_m"]), o) for o in ref),
                       key=lambda z: z[0], default=(math.inf, None))
            if o is None or d > 0.05:
                lonely += 1
                continue
            dpos.append(d)
            dkap.append(abs(f.kappa_abs / o["kappa"] - 1.0))
            same_sigma += f.sigma_identified == pytest.approx(o["sigma"])
        lonely += sum(min((math.hypot(f.x_m - o["x_m"], f.y_m - o["y_m"]) for f in fast), default=math.inf) > 0.05
                      for o in ref)
    assert n_fast >= 3 * n_scans and n_ref >= 3 * n_scans
    assert lonely <= max(2, round(0.12 * n_ref)), (lonely, n_fast, n_ref)
    assert np.median(dpos) <= 0.010 and np.percentile(dpos, 90) <= 0.020, (np.median(dpos), np.percentile(dpos, 90))
    assert np.median(dkap) <= 0.09, np.median(dkap)
    assert same_sigma >= len(dpos) - 4, (same_sigma, len(dpos))


# --- compiled kernel against the numpy reference ---------------------------------------
def test_compiled_kernel_is_built() -> None:
    """``pip install`` (./run) builds services/extractor/_csskernel.c: the speed targets
    of bench/extractor.py depend on it, so a missing build is a failure, not a skip."""
    from services.extractor import compiled

    assert compiled.available()


def same_points(pa: list, pb: list) -> None:
    assert len(pa) == len(pb)
    for qa, qb in zip(pa, pb, strict=True):
        assert (qa.kind, qa.segment_id) == (qb.kind, qb.segment_id)
        assert (qa.x_m, qa.y_m, qa.range_m, qa.bearing_rad, qa.s) == pytest.approx(
            (qb.x_m, qb.y_m, qb.range_m, qb.bearing_rad, qb.s), abs=1e-9)
        assert qa.kappa_abs == pytest.approx(qb.kappa_abs, rel=1e-9, abs=1e-12)
        assert qa.sigma_identified == pytest.approx(qb.sigma_identified, nan_ok=True)
        assert np.allclose(qa.cov_xy, qb.cov_xy, rtol=1e-9, atol=1e-15)


@pytest.mark.parametrize(
    "params",
    [P, NORMALISED_DEFAULTS, P.with_(identify="sigma_max"), P.with_(refine_corners=False),
     P.with_(small_extent_m=1.0, max_gap_beams=2, min_kappa_sigma=0.2), P.with_(small_objects=False)],
)
def test_compiled_kernel_matches_the_numpy_reference(params: CssParams) -> None:
    """Same points (1e-9 m; the kernel sums the convolution in another order) on noisy
    car parks at 0.25/0.5/1 deg and on scans with gaps and one-point segments."""
    rng = np.random.default_rng(21)
    n = 0
    for seed in range(10):
        a = lms_angles((0.25, 0.5, 1.0)[seed % 3])
        pose = (rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-0.3, 0.3))
        r = raycast(car_park(seed=seed, back_wall=seed % 2 == 0), pose, a, range_noise_m=0.01, rng=rng)
        r[rng.integers(0, r.size, 5)] = np.nan
        pa = extract(r, a, params, impl="numpy").points
        same_points(pa, extract(r, a, params, impl="compiled").points)
        same_points(extract(r[::-1], a[::-1], params, impl="numpy").points,
                    extract(r[::-1], a[::-1], params, impl="compiled").points)
        n += len(pa)
    assert n >= 25


@settings(max_examples=150, deadline=None)
@given(st.lists(st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(0.0, 40.0),
                          st.floats(5.0, 5.3)), max_size=400))
def test_compiled_kernel_matches_on_arbitrary_ranges(ranges: list[float]) -> None:
    r = np.array(ranges, dtype=np.float64)
    a = np.linspace(-math.pi / 2, math.pi / 2, r.size) if r.size else np.zeros(0)
    same_points(extract(r, a, P, impl="numpy").points, extract(r, a, P, impl="compiled").points)


# --- bad input -------------------------------------------------------------------
def test_empty_scan() -> None:
    res = extract(np.zeros(0), np.zeros(0), P)
    assert res.points == [] and res.n_segments == 0


@pytest.mark.parametrize("fill", [np.nan, 0.0, -1.0, 80.0, np.inf])
def test_all_invalid_scan_is_empty(fill: float) -> None:
    a = lms_angles(0.5)
    assert extract(np.full(a.size, fill), a, P).points == []


def test_nan_and_negative_ranges_are_gaps() -> None:
    a = lms_angles(0.5)
    r = raycast(L_WORLD, (-8.0, -6.0, math.atan2(6.0, 8.0)), a)
    clean = [q for q in extract(r, a, P).points if q.kind == "corner"]
    dirty = r.copy()
    hit = np.flatnonzero(np.isfinite(r))
    dirty[hit[:2]] = np.nan
    dirty[hit[-2:]] = -3.0
    got = [q for q in extract(dirty, a, P).points if q.kind == "corner"]
    assert len(got) == len(clean) == 1
    assert math.hypot(got[0].x_m - clean[0].x_m, got[0].y_m - clean[0].y_m) < 0.01


def test_one_point_segments() -> None:
    a = lms_angles(0.5)
    r = np.full(a.size, np.nan)
    r[::2] = 10.0 + 5.0 * (np.arange(r[::2].size) % 2)  # every other beam, alternating range
    res = extract(r, a, P)
    assert res.n_segments > 100
    assert [q for q in res.points if q.kind == "corner"] == []
    assert [q for q in extract(r, a, P.with_(small_min_points=1)).points if q.kind == "point"]


@pytest.mark.parametrize(
    ("ranges", "angles"),
    [
        (np.ones(10), np.ones(11)),
        (np.ones((2, 5)), np.ones((2, 5))),
        (np.ones(5), np.array([0.0, 1.0, np.nan, 2.0, 3.0])),
        (np.array(["a", "b"]), np.ones(2)),
    ],
)
def test_wrong_input_raises_typed_error(ranges: np.ndarray, angles: np.ndarray) -> None:
    with pytest.raises(ExtractorError):
        extract(ranges, angles, P)


def test_invalid_params_raise() -> None:
    with pytest.raises(ExtractorError):
        CssParams(sigma_min=0.5, sigma_max=0.1)
    with pytest.raises(ExtractorError):
        CssParams(persist_k=4, persist_n=3)


def test_refine_one_matches_the_vectorised_refinement() -> None:
    """The per-point Python path (few points) and the vectorised path agree."""
    from services.extractor import css
    from services.extractor.refine import SMALL_BATCH, refine_corners, refine_one
    from services.extractor.segment import segment_scan

    rng = np.random.default_rng(5)
    a = lms_angles(0.5)
    checked = 0
    for seed in range(6):
        r = raycast(car_park(seed=seed), (0.0, 0.0, 0.0), a, range_noise_m=0.01, rng=rng)
        segs = segment_scan(r, a, P)
        cum = css.chord_parameter(segs.step_m, segs.starts)
        long_ = np.flatnonzero(segs.ends - segs.starts >= 7)
        k = np.repeat(long_, 3)
        st, en = segs.starts[k], segs.ends[k]
        q = cum[st] + rng.uniform(0.0, 1.0, k.size) * (cum[en - 1] - cum[st])
        px, py = np.interp(q, cum, segs.x_m), np.interp(q, cum, segs.y_m)
        assert k.size > SMALL_BATCH
        vx, vy = refine_corners(segs.x_m, segs.y_m, cum, st, en, q, px, py, P)
        for i in range(k.size):
            ox, oy = refine_one(segs.x_m, segs.y_m, cum, int(st[i]), int(en[i]), float(q[i]), float(px[i]), float(py[i]), P)
            assert ox == pytest.approx(vx[i], abs=1e-9) and oy == pytest.approx(vy[i], abs=1e-9)
            checked += (ox, oy) != (px[i], py[i])
    assert checked >= 5  # some points were actually moved by the line fits


def test_per_point_and_vectorised_localisation_agree(monkeypatch: pytest.MonkeyPatch) -> None:
    import services.extractor.core as core
    import services.extractor.refine as refine

    rng = np.random.default_rng(8)
    a = lms_angles(0.5)
    scans = [raycast(car_park(seed=s), (0.0, 0.0, 0.0), a, range_noise_m=0.01, rng=rng) for s in range(6)]
    base = [extract(r, a, P, impl="numpy").points for r in scans]
    monkeypatch.setattr(core, "SMALL_BATCH", 0)
    monkeypatch.setattr(refine, "SMALL_BATCH", 0)
    vec = [extract(r, a, P, impl="numpy").points for r in scans]
    n = 0
    for pa, pb in zip(base, vec, strict=True):
        assert len(pa) == len(pb)
        for qa, qb in zip(pa, pb, strict=True):
            assert (qa.x_m, qa.y_m, qa.s, qa.kappa_abs) == pytest.approx((qb.x_m, qb.y_m, qb.s, qb.kappa_abs), abs=1e-9)
            assert np.allclose(qa.cov_xy, qb.cov_xy, atol=1e-12)
            n += qa.kind == "corner"
    assert n >= 10


@settings(max_examples=200, deadline=None)
@given(
    st.lists(
        st.one_of(
            st.floats(allow_nan=True, allow_infinity=True),
            st.floats(0.0, 40.0),
            st.floats(5.0, 5.3),  # runs of similar ranges make curve segments
        ),
        max_size=400,
    )
)
def test_arbitrary_ranges_never_crash(ranges: list[float]) -> None:
    r = np.array(ranges, dtype=np.float64)
    a = np.linspace(-math.pi / 2, math.pi / 2, r.size) if r.size else np.zeros(0)
    res = extract(r, a, P, want_scale_space=True)
    for q in res.points:
        assert math.isfinite(q.x_m) and math.isfinite(q.y_m) and math.isfinite(q.kappa_abs)
        assert P.min_range_m * 0.5 <= q.range_m < P.max_range_m + 1.0
        assert np.all(np.isfinite(q.cov_xy))
