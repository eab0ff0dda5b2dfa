"""hw_sim pure cores: ray casting, kinematics, sensors, scenarios, determinism."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hw_sim.checks import min_clearance_m, visible_corners
from hw_sim.errors import ScenarioError
from hw_sim.raycast import cast_rays
from hw_sim.scenario import EncoderSpec, LaserSpec, SteeringSpec, load_scenario, scenario_from_dict
from hw_sim.sensors import laser_scan, steer_from_counts, steering_counts, words_to_ranges
from hw_sim.sim import Run, simulate
from hw_sim.vehicle import DriveProfile, integrate
from hw_sim.world import Mover, World, polygon_edges, rectangle_corners
from protocol.can import CanParser
from protocol.kinematics import wheel_speed_mps
from protocol.vehicle import load_profile

UTE = load_profile("acfr_ute").geometry


NONE = np.zeros((0, 4))
NO_CIRCLES = np.zeros((0, 3))


# --------------------------------------------------------------------------- ray casting


def test_wall_range_is_d_over_cos() -> None:
    d = 7.0
    wall = np.array([[d, -100.0, d, 100.0]])
    ang = np.radians(np.linspace(-80, 80, 161))
    r, hit = cast_rays(np.zeros(2), ang, wall, NO_CIRCLES, 1000.0)
    np.testing.assert_allclose(r, d / np.cos(ang), rtol=1e-12)
    assert (hit == 0).all()


@settings(max_examples=60, deadline=None)
@given(
    cx=st.floats(-30, 30), cy=st.floats(-30, 30), rad=st.floats(0.05, 3.0),
    dtheta=st.floats(-0.3, 0.3),
)
def test_circle_range_matches_closed_form(cx: float, cy: float, rad: float, dtheta: float) -> None:
    dist = math.hypot(cx, cy)
    if dist < rad + 0.1:
        return
    theta = math.atan2(cy, cx) + dtheta
    r, hit = cast_rays(np.zeros(2), np.array([theta]), NONE, np.array([[cx, cy, rad]]), 100.0)
    s = dist * math.sin(dtheta)
    if abs(s) < rad * (1 - 1e-9) and math.cos(dtheta) > 0:
        expected = dist * math.cos(dtheta) - math.sqrt(rad * rad - s * s)
        assert r[0] == pytest.approx(expected, abs=1e-9)
        assert hit[0] == 0
    elif abs(s) > rad * (1 + 1e-9) or math.cos(dtheta) < 0:
        assert math.isinf(r[0]) and hit[0] == -1


def test_rectangle_nearest_face_and_backface_culling_agree() -> None:
    corners = rectangle_corners(10.0, 0.0, 0.0, 4.0, 2.0)  # x in [8, 12], y in [-1, 1]
    edges = polygon_edges(corners)
    ang = np.radians(np.linspace(-20, 20, 81))
    r1, _ = cast_rays(np.zeros(2), ang, edges, NO_CIRCLES, 50.0)
    r2, _ = cast_rays(np.zeros(2), ang, edges, NO_CIRCLES, 50.0, np.ones(4, bool))
    np.testing.assert_array_equal(r1, r2)
    inside = np.abs(8.0 * np.tan(ang)) <= 1.0
    np.testing.assert_allclose(r1[inside], 8.0 / np.cos(ang[inside]), rtol=1e-12)
    assert np.isinf(r1[~inside]).all()


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), heading=st.floats(-math.pi, math.pi))
def test_windowed_scan_equals_every_ray_against_every_segment(seed: int, heading: float) -> None:
    rng = np.random.default_rng(seed)
    p1 = rng.uniform(-20, 20, (40, 2))
    p2 = p1 + rng.uniform(-8, 8, (40, 2))
    segs = np.hstack([p1, p2])
    ang = heading + np.radians(np.linspace(-90, 90, 361))  # a laser scan: windowed path
    fast, hit_fast = cast_rays(np.zeros(2), ang, segs, NO_CIRCLES, 50.0)
    slow, hit_slow = zip(*(cast_rays(np.zeros(2), np.array([a]), segs, NO_CIRCLES, 50.0)
                           for a in ang), strict=True)  # one ray at a time: dense path
    np.testing.assert_allclose(fast, np.concatenate(slow), rtol=1e-12)
    same = np.concatenate(hit_slow) == hit_fast
    assert same.mean() > 0.99  # ties at shared endpoints may pick either segment


def test_max_range_and_nearest_of_several() -> None:
    segs = np.array([[5.0, -1, 5.0, 1], [3.0, -1, 3.0, 1], [60.0, -9, 60.0, 9]])
    circles = np.array([[4.0, 0.0, 0.5]])
    r, hit = cast_rays(np.zeros(2), np.array([0.0, np.pi]), segs, circles, 50.0)
    assert r[0] == pytest.approx(3.0) and hit[0] == 1
    assert math.isinf(r[1]) and hit[1] == -1
    far, _ = cast_rays(np.zeros(2), np.array([0.0]), segs[2:], NO_CIRCLES, 50.0)
    assert math.isinf(far[0])


# --------------------------------------------------------------------------- kinematics


@pytest.mark.parametrize("steer_deg", [-12.0, 4.0, 20.0])
def test_constant_steer_is_a_circle_of_radius_l_over_tan(steer_deg: float) -> None:
    geo = UTE
    g = math.radians(steer_deg)
    drive = DriveProfile(np.array([0.0, 30.0]), np.array([3.0, 3.0]), np.array([g, g]))
    tr = integrate(drive, geo, (0.0, 0.0, 0.3), step_s=0.01)
    t = np.linspace(0, 30, 301)
    rear = tr.rear_at(t)
    radius = geo.wheelbase_m / math.tan(g)
    # centre of the circle: left of the start pose by R
    c = rear[0, :2] + radius * np.array([-math.sin(0.3), math.cos(0.3)])
    np.testing.assert_allclose(np.hypot(*(rear[:, :2] - c).T), abs(radius), atol=1e-9)
    np.testing.assert_allclose(rear[:, 2], 0.3 + 3.0 * t / radius, atol=1e-9)
    laser = tr.laser_at(t)
    laser_r = math.hypot(radius - geo.laser_left_m, geo.laser_ahead_m)
    np.testing.assert_allclose(np.hypot(*(laser[:, :2] - c).T), laser_r, atol=1e-9)


def test_laser_motion_matches_eq2_derivative() -> None:
    geo = UTE
    drive = DriveProfile(np.array([0.0, 10.0]), np.array([2.0, 4.0]), np.radians([-10.0, 5.0]))
    tr = integrate(drive, geo, (-2.2, -0.65, 1.5))
    t, h = 4.0, 1e-4
    p = tr.laser_at(np.array([t - h, t, t + h]))
    v, g = drive.inputs_at(np.array([t]))
    phi = p[1, 2]
    w = v[0] * math.tan(g[0]) / geo.wheelbase_m
    xdot = v[0] * math.cos(phi) - w * (geo.laser_ahead_m * math.sin(phi) + geo.laser_left_m * math.cos(phi))
    ydot = v[0] * math.sin(phi) + w * (geo.laser_ahead_m * math.cos(phi) - geo.laser_left_m * math.sin(phi))
    num = (p[2] - p[0]) / (2 * h)
    assert num[0] == pytest.approx(xdot, abs=1e-5)
    assert num[1] == pytest.approx(ydot, abs=1e-5)
    assert num[2] == pytest.approx(w, abs=1e-6)
    np.testing.assert_allclose(tr.laser_at(np.array([0.0]))[0], [-2.2, -0.65, 1.5], atol=1e-12)


def test_rear_left_wheel_speed() -> None:
    geo = UTE
    g = np.radians([-12.0, 0.0, 4.0])
    ws = wheel_speed_mps(np.full(3, 3.0), g, geo)
    np.testing.assert_allclose(ws, 3.0 * (1 - np.tan(g) * 0.76 / 2.83))
    right = wheel_speed_mps(np.full(3, 3.0), g, dataclasses.replace(geo, encoder_side="right"))
    np.testing.assert_allclose(right, 3.0 * (1 + np.tan(g) * 0.76 / 2.83))


# --------------------------------------------------------------------------- sensors


def test_steering_counts_invert_the_profile_calibration() -> None:
    prof = load_profile("acfr_ute")
    g = np.radians(np.linspace(-30, 30, 61))
    raw = steering_counts(g, SteeringSpec(noise_rad=0.0, bias_rad=0.0), prof, np.random.default_rng(0))
    half_count = 0.5 * prof.steer_gain * prof.steer_rad_per_count
    assert np.abs(steer_from_counts(raw, prof) - g).max() <= half_count + 1e-12
    assert [prof.steer_raw(float(x)) for x in g] == raw.tolist()


def test_laser_words_quantise_to_cm_and_flag_reflectors() -> None:
    world = World(poles=np.array([[10.0, 0.0, 0.1]]), pole_reflective=np.array([True]),
                  lines=np.array([[20.0, -50.0, 20.0, 50.0]]))
    spec = LaserSpec(range_noise_m=0.0, dropout_prob=0.0)
    words, true_r = laser_scan(world.static_geometry, np.zeros(3), spec, np.random.default_rng(1))
    ranges, inten = words_to_ranges(words)
    mid = 180  # bearing 0
    assert ranges[mid] == pytest.approx(9.90, abs=1e-6) and inten[mid] > 0
    ok = np.isfinite(ranges)
    assert np.abs(ranges[ok] - true_r[ok]).max() <= 0.005 + 1e-6
    assert inten[ok & (np.abs(ranges - 9.9) > 0.2)].max() == 0
    # beams parallel to the wall (bearing +-90 deg) see nothing within 50 m
    assert np.isnan(ranges[0]) and np.isnan(ranges[-1])


def test_movers_appear_only_while_on_their_path() -> None:
    person = Mover("person", np.array([[10.0, -5.0], [10.0, 5.0]]), speed_mps=1.0, start_s=2.0)
    car = Mover("car", np.array([[20.0, 10.0], [20.0, -10.0]]), speed_mps=5.0, loop=True)
    world = World(movers=(person, car))
    assert person.pose_at(1.0) is None and person.pose_at(12.5) is None
    assert person.pose_at(7.0) == pytest.approx((10.0, 0.0, math.pi / 2))
    assert car.pose_at(4.0 + 2.0) == pytest.approx((20.0, 0.0, -math.pi / 2))  # second lap
    spec = LaserSpec(range_noise_m=0.0, dropout_prob=0.0)
    rng = np.random.default_rng(0)
    ranges, _ = words_to_ranges(laser_scan(world.geometry_at(7.0), np.zeros(3), spec, rng)[0])
    assert ranges[180] == pytest.approx(9.7, abs=0.006)  # person's disc, radius 0.3
    ranges, _ = words_to_ranges(laser_scan(world.geometry_at(1.0), np.zeros(3), spec, rng)[0])
    assert np.isnan(ranges[180]) or ranges[180] > 18.0  # only the passing car, if in view


def test_mixed_pixels_blend_the_two_surfaces_at_an_edge() -> None:
    world = World(lines=np.array([[5.0, 0.0, 5.0, 10.0], [15.0, -20.0, 15.0, 20.0]]))
    spec = LaserSpec(range_noise_m=0.0, dropout_prob=0.0, mixed_pixel_prob=1.0)
    words, true_r = laser_scan(world.static_geometry, np.zeros(3), spec, np.random.default_rng(5))
    ranges, _ = words_to_ranges(words)
    changed = np.flatnonzero(np.abs(ranges - true_r) > 0.01)
    assert len(changed) == 1  # the far beam next to the near wall's end at bearing 0
    k = changed[0]
    lo, hi = sorted((true_r[k - 1], true_r[k + 1]))
    assert 5.0 <= ranges[k] <= 15.1 and lo - 0.01 <= ranges[k] <= hi + 0.01


def test_dropouts_follow_their_probability() -> None:
    world = World(lines=np.array([[5.0, -50.0, 5.0, 50.0]]))
    spec = LaserSpec(range_noise_m=0.0, dropout_prob=0.2, angle_min_deg=-60.0, beams=241)
    rng = np.random.default_rng(3)
    lost = [np.isnan(words_to_ranges(laser_scan(world.static_geometry, np.zeros(3), spec, rng)[0])[0]).mean()
            for _ in range(40)]
    assert 0.17 < float(np.mean(lost)) < 0.23


# --------------------------------------------------------------------------- scenarios


def test_shipped_scenarios_are_collision_free_and_rich_in_corners() -> None:
    for name in ("paper_trial", "figure_eight"):
        sc = load_scenario(name)
        assert min_clearance_m(sc, np.arange(0.0, sc.duration_s, 0.5)) > 0.8, name
        vis = visible_corners(sc, simulate(sc))
        assert vis.min() >= 8, (name, int(vis.argmin()), int(vis.min()))


def test_paper_trial_matches_the_paper() -> None:
    sc = load_scenario(None)
    assert sc.name == "paper_trial"
    run = simulate(sc)
    assert run.scan_pose[0, :2] == pytest.approx([-2.2, -0.65], abs=1e-9)
    length = np.hypot(*np.diff(run.odom_pose[:, :2], axis=0).T).sum()
    assert 150.0 < length < 170.0
    assert 45.0 <= sc.duration_s <= 55.0
    assert 1.9 <= run.true_speed_mps.min() and run.true_speed_mps.max() <= 4.6
    steer_deg = np.degrees(run.true_steer_rad)
    assert steer_deg.min() == pytest.approx(-12.0) and steer_deg.max() == pytest.approx(4.0)
    assert len(run.corners_xy) >= 200 and len(run.poles_xy) >= 5
    assert len(run.scan_t_s) == 251 and run.ranges_m.shape == (251, 361)
    assert run.angles_rad[0] == pytest.approx(-math.pi / 2) and run.angles_rad[-1] == pytest.approx(math.pi / 2)


def test_run_is_deterministic_for_a_seed_and_changes_with_it(tmp_path: Path) -> None:
    sc = load_scenario("paper_trial")
    short = dataclasses.replace(sc, duration_s=5.0)
    a, b = simulate(short), simulate(short)
    for f in dataclasses.fields(Run):
        np.testing.assert_array_equal(getattr(a, f.name), getattr(b, f.name), err_msg=f.name)
    c = simulate(dataclasses.replace(short, seed=short.seed + 1))
    assert not np.array_equal(a.range_words, c.range_words)
    np.testing.assert_array_equal(a.corners_xy, c.corners_xy)  # world built at load time
    reseeded = load_scenario("paper_trial", seed=7)
    assert reseeded.seed == 7
    assert not np.array_equal(reseeded.world.cars, sc.world.cars)  # jitter follows the seed
    np.testing.assert_array_equal(reseeded.world.cars, load_scenario("paper_trial", seed=7).world.cars)
    path = tmp_path / "run.npz"
    a.save(path)
    back = Run.load(path)
    for f in dataclasses.fields(Run):
        np.testing.assert_array_equal(getattr(a, f.name), getattr(back, f.name), err_msg=f.name)


def test_odometry_counts_decode_through_the_dbc() -> None:
    # the model's own small noise (the format's defaults), not the calibrated sensor block:
    # this checks the counts and the DBC, the noise models have their own tests
    sc = dataclasses.replace(load_scenario("paper_trial"), duration_s=10.0,
                             encoder=EncoderSpec(), steering=SteeringSpec())
    run = simulate(sc)
    prof = load_profile("acfr_ute")
    parser = CanParser()
    ticks, steer = [], []
    for t_ns, fid, data in zip(run.can_t_ns, run.can_id, run.can_data, strict=True):
        f = parser.parse(int(fid), bytes(data), stamp_ns=int(t_ns))
        if f.name == "WheelEncoder":
            ticks.append(f.values["encoder_ticks"])
            assert f.values["speed_raw_counts"] == run.speed_raw_counts[len(ticks) - 1]
        else:
            steer.append(f.values["steer_raw_counts"])
    assert ticks == (run.encoder_ticks & 0xFFFF).tolist()
    assert steer == run.steer_raw_counts.tolist()
    # encoder: ticks per metre of rear-left wheel travel, within noise and quantisation
    wheel = wheel_speed_mps(run.true_speed_mps, run.true_steer_rad, UTE)
    travel_m = float(wheel.sum() / sc.encoder.rate_hz)
    assert run.speed_raw_counts.sum() / prof.ticks_per_m == pytest.approx(travel_m, rel=0.01)
    np.testing.assert_allclose(run.odom_wheel_speed_mps, wheel, atol=0.06)


# --------------------------------------------------------------------------- bad files


def _doc() -> dict:
    return {
        "scenario": {"name": "t", "seed": 1, "duration_s": 2.0},
        "vehicle": {"start_laser_xy_m": [0.0, 0.0], "start_heading_deg": 0.0},
        "drive": {"knots": [[0.0, 1.0, 0.0], [2.0, 1.0, 0.0]]},
        "world": {"car_rows": [{"origin_xy_m": [5.0, 5.0], "heading_deg": 0.0, "count": 3, "pitch_m": 2.6}]},
    }


@pytest.mark.parametrize(
    ("path", "value", "key"),
    [
        (("scenario", "seed"), "one", "scenario.seed"),
        (("scenario", "duration_s"), -1.0, "scenario.duration_s"),
        (("vehicle", "start_laser_xy_m"), [1.0], "vehicle.start_laser_xy_m"),
        (("vehicle", "encoder_wheel"), "front", "vehicle.encoder_wheel"),
        (("drive", "knots"), [[0.0, 1.0, 0.0], [0.0, 1.0, 0.0]], "drive.knots[1]"),
        (("drive", "knots"), [[0.0, 1.0, 0.0], [1.0, "x", 0.0]], "drive.knots[1]"),
        (("laser", "rate_hz"), 10.0, "laser.rate_hz"),
        (("laser", "colour"), "red", "laser.colour"),
        (("gps", "noise_m"), -0.1, "gps.noise_m"),
    ],
)
def test_bad_scenario_names_the_key(path: tuple[str, str], value: object, key: str) -> None:
    doc = _doc()
    doc.setdefault(path[0], {})[path[1]] = value
    with pytest.raises(ScenarioError) as e:
        scenario_from_dict(doc, "bad.toml")
    assert e.value.key == key
    assert key in str(e.value) and "bad.toml" in str(e.value)


def test_bad_nested_keys_and_files(tmp_path: Path) -> None:
    doc = _doc()
    doc["world"]["car_rows"][0]["gaps"] = [7]
    with pytest.raises(ScenarioError, match=r"world\.car_rows\[0\]\.gaps\[0\]"):
        scenario_from_dict(doc)
    doc = _doc()
    del doc["world"]["car_rows"][0]["count"]
    with pytest.raises(ScenarioError, match=r"world\.car_rows\[0\]\.count: missing"):
        scenario_from_dict(doc)
    doc = _doc()
    doc["extra"] = {}
    with pytest.raises(ScenarioError, match="extra: unknown key"):
        scenario_from_dict(doc)
    bad = tmp_path / "x.toml"
    bad.write_text("[scenario\nname=", encoding="utf-8")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(bad)
    with pytest.raises(ScenarioError, match="cannot read"):
        load_scenario(tmp_path / "missing.toml")
    good = scenario_from_dict(_doc())
    assert len(good.world.cars) == 3
