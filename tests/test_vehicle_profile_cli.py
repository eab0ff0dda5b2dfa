"""--vehicle-profile on the commands that need a vehicle, and the optional steering terms."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from hw_sim.cli import cli as sim_cli
from hw_sim.sim import Run
from protocol.kinematics import wheel_speed_mps
from protocol.paths import PROTOCOL_DIR
from protocol.vehicle import VehicleProfileError, load_profile, profile_from_dict
from services.demo import stack
from services.demo.run import DemoOptions, _service_extra
from services.evaluation.cli import cli as eval_cli
from services.mapper.cli import cli as map_cli

PROFILE_FILE = PROTOCOL_DIR / "vehicles" / "acfr_ute.toml"


def _right_encoder_profile(tmp_path: Path) -> Path:
    """The ute with its encoder moved to the rear-right wheel (a second vehicle)."""
    text = PROFILE_FILE.read_text().replace('encoder_side = "left"', 'encoder_side = "right"')
    path = tmp_path / "ute_right.toml"
    path.write_text(text.replace('name = "acfr_ute"', 'name = "ute_right"'))
    return path


@pytest.mark.parametrize(
    "command",
    [
        lambda a: map_cli(["build", "--runs", "1", "-o", "x.sqlite", *a]),
        lambda a: eval_cli(["acfr", "--quiet", *a]),
        lambda a: sim_cli(["--offline", "-o", "x.npz", *a]),
    ],
    ids=["map-build", "eval", "sim"],
)
def test_a_bad_vehicle_profile_is_one_usage_line(
    command, tmp_path: Path, capsys: pytest.CaptureFixture[str]  # type: ignore[no-untyped-def]
) -> None:
    # entry_point: a usage error is one line and status 2 (returned, not raised)
    assert command(["--vehicle-profile", "no_such_vehicle"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    err = lines[-1]
    assert len(lines) == 1 and err.startswith("natnav ")
    assert "--vehicle-profile" in err and "no_such_vehicle.toml" in err
    bad = tmp_path / "bad.toml"
    bad.write_text(PROFILE_FILE.read_text().replace('encoder_side = "left"', 'encoder_side = "up"'))
    assert command(["--vehicle-profile", str(bad)]) == 2
    assert "geometry.encoder_side: must be one of" in capsys.readouterr().err


def test_sim_simulates_the_vehicle_it_is_given(tmp_path: Path) -> None:
    """The right-encoder vehicle's encoder reads the right wheel (faster in a left turn)."""
    right = _right_encoder_profile(tmp_path)
    runs = {}
    for name, extra in (("left", []), ("right", ["--vehicle-profile", str(right)])):
        out = tmp_path / f"{name}.npz"
        assert sim_cli(["--offline", "-o", str(out), "--scenario", "figure_eight",
                        "--duration", "20", *extra]) == 0
        runs[name] = Run.load(out)
    want = {}
    for name, prof in (("left", load_profile("acfr_ute")), ("right", load_profile(right))):
        run = runs[name]
        want[name] = wheel_speed_mps(run.true_speed_mps, run.true_steer_rad, prof.geometry)
        # encoder noise, quantisation and the calibrated ACFR slip of figure_eight's sensor
        # block (1.2 % std, Gauss-Markov): measured 0.110 (left) and 0.123 m/s (right) on
        # this run; the wheels differ by up to 0.34 m/s, so the wrong wheel still fails
        np.testing.assert_allclose(run.odom_wheel_speed_mps, want[name], atol=0.13)
    # the two wheels differ by up to 0.34 m/s here; the runs share their noise, so the
    # difference of the readings is the difference of the wheels (measured 0.035 m/s)
    diff = runs["right"].odom_wheel_speed_mps - runs["left"].odom_wheel_speed_mps
    assert np.abs(want["right"] - want["left"]).max() > 0.3
    np.testing.assert_allclose(diff, want["right"] - want["left"], atol=0.07)


def test_demo_gives_the_run_s_vehicle_to_every_service_and_the_sim() -> None:
    extra = _service_extra(DemoOptions(service_sets={"extractor": {"persist_k": 1}}), "ute_right")
    assert {k: v["vehicle_profile"] for k, v in extra.items() if "vehicle_profile" in v} == {
        "gateway": "ute_right", "extractor": "ute_right", "localizer": "ute_right"}
    assert extra["extractor"]["persist_k"] == 1
    # a --set wins over the run's vehicle
    mine = _service_extra(DemoOptions(service_sets={"localizer": {"vehicle_profile": "x"}}), "y")
    assert mine["localizer"]["vehicle_profile"] == "x"
    argv = stack.SimOptions(scenario="s", vehicle_profile="ute_right").argv("tcp/127.0.0.1:9")
    assert argv[argv.index("--vehicle-profile") + 1] == "ute_right"
    assert "--vehicle-profile" not in stack.SimOptions(scenario="s").argv("tcp/127.0.0.1:9")


# ---------------------------------------------------------------- optional steering terms


def _doc() -> dict:
    return tomllib.loads(PROFILE_FILE.read_text())


def test_steering_polynomial_is_optional_and_inverts() -> None:
    assert load_profile("acfr_ute").steer_quadratic_per_rad == 0.0  # absent: linear
    doc = _doc()
    doc["steering"]["quadratic_per_rad"] = 0.12
    doc["steering"]["cubic_per_rad2"] = -0.3
    prof = profile_from_dict(doc)
    lin = load_profile("acfr_ute")
    raw = np.arange(400.0, 3700.0, 7.0)
    g = lin.steer_rad(raw)
    np.testing.assert_allclose(prof.steer_rad(raw), g + 0.12 * g**2 - 0.3 * g**3, rtol=1e-12)
    np.testing.assert_allclose(prof.steer_raw_from_rad(prof.steer_rad(raw)), raw, atol=1e-9)
    assert prof.steer_raw_from_rad(float(prof.steer_rad(2500.0))) == pytest.approx(2500.0)
    assert isinstance(prof.steer_rad(2500.0), float)


def test_a_folding_steering_polynomial_is_rejected() -> None:
    doc = _doc()
    # 1 + 3 q3 g^2 < 0 at the 0.63 rad limit
    doc["steering"]["cubic_per_rad2"] = -1.0 / (3 * 0.5**2)
    with pytest.raises(VehicleProfileError, match="steering.quadratic_per_rad"):
        profile_from_dict(doc)
    doc = _doc()
    doc["steering"]["quadratic_per_rad"] = "x"
    with pytest.raises(VehicleProfileError, match="steering.quadratic_per_rad: expected a"):
        profile_from_dict(doc)
    assert math.isfinite(profile_from_dict(_doc()).steer_rad(0.0))


def test_scenario_checks_its_vehicle_profile_and_steering_limit(tmp_path: Path) -> None:
    from hw_sim.errors import ScenarioError
    from hw_sim.scenario import scenario_from_dict

    doc = {
        "scenario": {"name": "t", "seed": 1, "duration_s": 2.0},
        "vehicle": {"start_laser_xy_m": [0.0, 0.0], "start_heading_deg": 0.0},
        "drive": {"knots": [[0.0, 1.0, 0.0], [2.0, 1.0, 36.0]]},
        "world": {"car_rows": [{"origin_xy_m": [5.0, 5.0], "heading_deg": 0.0, "count": 3,
                                "pitch_m": 2.6}]},
    }
    assert scenario_from_dict(doc).profile == "acfr_ute"  # 36 deg < the ute's 0.63 rad
    doc["drive"]["knots"][1][2] = 36.2
    with pytest.raises(ScenarioError, match=r"drive.knots\[1\]: steering beyond"):
        scenario_from_dict(doc)
    doc["drive"]["knots"][1][2] = 0.0
    doc["vehicle"]["profile"] = "no_such_vehicle"
    with pytest.raises(ScenarioError, match="vehicle.profile: cannot read vehicle profile"):
        scenario_from_dict(doc)


def test_gps_time_offset_is_an_optional_section() -> None:
    assert load_profile("acfr_ute").gps.time_offset_s == 0.0
    doc = _doc()
    doc["gps"] = {"time_offset_s": -0.03}
    prof = profile_from_dict(doc)
    assert prof.gps.time_offset_s == -0.03 and prof.gps.time_offset_ns == -30_000_000
    doc["gps"] = {"time_offset_s": -0.03, "lag_s": 1.0}
    with pytest.raises(VehicleProfileError, match="gps.lag_s: unknown key"):
        profile_from_dict(doc)


def test_offline_reads_put_laser_and_gps_on_the_odometry_clock_as_the_gateway() -> None:
    """One conversion (``time_offset_ns``) for the gateway and every offline reader:
    ``load_profiled_run`` shifts the laser and the GPS stamps by the profile's offsets,
    never the odometry; the nominal profile changes nothing."""
    from navdata.acfr import load_profiled_run, load_run

    data = PROTOCOL_DIR.parent / "data" / "acfr-carpark-2001"
    raw = load_run(data, 1)
    doc = _doc()
    doc["laser"]["time_offset_s"] = -0.0359
    doc["gps"] = {"time_offset_s": -0.03}
    run = load_profiled_run(data, 1, profile_from_dict(doc))
    np.testing.assert_array_equal(run.laser.stamp_ns, raw.laser.stamp_ns - 35_900_000)
    np.testing.assert_array_equal(run.gps.stamp_ns, raw.gps.stamp_ns - 30_000_000)
    np.testing.assert_array_equal(run.ute.stamp_ns, raw.ute.stamp_ns)
    same = load_profiled_run(data, 1, load_profile("acfr_ute"))
    np.testing.assert_array_equal(same.laser.stamp_ns, raw.laser.stamp_ns)
    np.testing.assert_array_equal(same.gps.stamp_ns, raw.gps.stamp_ns)


def test_the_gateway_and_the_offline_reader_shift_a_scan_alike(tmp_path: Path) -> None:
    """Live and offline apply the laser offset from one place: the gateway's scans of a
    profile with ``[laser] time_offset_s`` are its scans of the nominal profile shifted by
    exactly what ``load_profiled_run`` shifts the logged scans by."""
    from navdata.acfr import load_profiled_run, load_run
    from protocol.lms import encode_datagram
    from services.gateway.app import DEFAULTS, Gateway
    from services.runtime.config import flatten
    from services.runtime.health import HealthState

    path = tmp_path / "offset.toml"
    text = PROFILE_FILE.read_text().replace("[laser]", "[laser]\ntime_offset_s = -0.0359", 1)
    path.write_text(text)
    assert load_profile(path).laser.time_offset_s == -0.0359

    def stamps(profile: str) -> np.ndarray:
        cfg = flatten(DEFAULTS)
        cfg.update({"can.enabled": False, "laser.transport": "udp", "laser.udp_port": 9,
                    "vehicle_profile": profile})
        gw = Gateway(cfg, publish_odometry=lambda _o: None, publish_scan=lambda _s: None,
                     health=HealthState("gateway", "test", 0))
        assert gw.laser is not None
        dg = encode_datagram(np.full(361, 900, np.uint16))
        t0 = 1_700_000_000_000_000_000
        return np.array([s.header.stamp_ns for k in range(40)
                         for s in gw.laser.feed_datagram(dg, t0 + k * 213_000_000).messages])

    live = stamps(str(path)) - stamps("acfr_ute")
    data = PROTOCOL_DIR.parent / "data" / "acfr-carpark-2001"
    offline = load_profiled_run(data, 1, load_profile(path)).laser.stamp_ns - load_run(data, 1).laser.stamp_ns
    assert len(live) == 40 and set(live.tolist()) == set(offline.tolist()) == {-35_900_000}


def test_laser_time_offset_is_optional() -> None:
    assert load_profile("acfr_ute").laser.time_offset_s == 0.0
    doc = _doc()
    doc["laser"]["time_offset_s"] = -0.045
    assert profile_from_dict(doc).laser.time_offset_s == -0.045
    doc["laser"]["time_offset_s"] = float("nan")
    with pytest.raises(VehicleProfileError, match="laser.time_offset_s: expected a finite"):
        profile_from_dict(doc)


def test_relocalization_and_the_slam_export_read_the_profiles_offsets(tmp_path: Path) -> None:
    """``acfr_case`` (bench/relocalize.py) and ``natnav eval slam-export`` read the ACFR
    runs through ``load_profiled_run``: with a profile's ``[laser]`` and ``[gps]
    time_offset_s`` their scans and fixes are the nominal ones shifted by exactly those
    (before, both ignored the profile: a calibrated profile changed nothing)."""
    from navdata import slamcsv
    from services.evaluation.relocalize import acfr_case
    from services.evaluation.slam import export_cli

    path = tmp_path / "offsets.toml"
    text = PROFILE_FILE.read_text().replace("[laser]", "[laser]\ntime_offset_s = -0.0359", 1)
    path.write_text(text + "\n[gps]\ntime_offset_s = -0.030\n")
    prof = load_profile(path)
    assert (prof.laser.time_offset_ns, prof.gps.time_offset_ns) == (-35_900_000, -30_000_000)
    data = PROTOCOL_DIR.parent / "data" / "acfr-carpark-2001"

    nominal, shifted = (acfr_case(data, 2, 1, profile=p) for p in (None, prof))
    np.testing.assert_array_equal(shifted.inputs.odom_stamp_ns, nominal.inputs.odom_stamp_ns)
    assert set((shifted.inputs.scan_stamp_ns - nominal.inputs.scan_stamp_ns).tolist()) == {-35_900_000}
    assert set((shifted.truth.stamp_ns - nominal.truth.stamp_ns).tolist()) == {-30_000_000}

    for name, extra in (("nominal", []), ("shifted", ["--vehicle-profile", str(path)])):
        assert export_cli(["-o", str(tmp_path / name), "--data", str(data), "--run", "1", *extra]) == 0
    a, b = (slamcsv.load(tmp_path / n) for n in ("nominal", "shifted"))
    np.testing.assert_array_equal(b.odom_stamp_ns, a.odom_stamp_ns)
    assert {s.stamp_ns - t.stamp_ns for s, t in zip(b.scans, a.scans, strict=True)} == {-35_900_000}
    assert set((b.gps_stamp_ns - a.gps_stamp_ns).tolist()) == {-30_000_000}
