"""natnav calibrate: the fit recovers the sensor errors hw_sim was given, and the command
works on the real ACFR logs.

The simulated drive (hw_sim/scenarios/calibration_drive.toml) uses the calibrated
sensor block of the ACFR ute; with its scan stamps shifted by a known offset, every
fitted value must match the value hw_sim was given within 2.5 of its own bootstrap
standard errors (99 % two-sided for a normal estimate). The run is seeded, so the test is
deterministic; the largest deviation measured when it was written was 1.7 SE.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import brentq

from hw_sim.scenario import load_scenario
from hw_sim.sim import simulate
from protocol.vehicle import load_profile
from services.calibration import odometry
from services.calibration.core import TURN_RATE_AT_DEG, Calibration, Settings, calibrate
from services.calibration.logs import geometry_for, logs_from_run

ROOT = Path(__file__).resolve().parents[1]
#: Scan stamps are shifted by this to check the laser time offset, s.
SCAN_SHIFT_S = 0.04
#: Allowed deviation in standard errors (see the module docstring).
K_SE = 2.5


@pytest.fixture(scope="module")
def sim_cal() -> tuple[Calibration, object]:
    sc = load_scenario("calibration_drive")
    run = simulate(sc)
    run.scan_t_s = run.scan_t_s + SCAN_SHIFT_S
    profile = load_profile(sc.profile)
    logs = logs_from_run(run, profile, "sim")
    cal = calibrate([logs], geometry_for(profile, sc.encoder_wheel),
                    Settings(n_boot=30, seed=1))
    return cal, sc


def _expected(sc: object) -> dict[str, float]:
    enc, st, la, gps = sc.encoder, sc.steering, sc.laser, sc.gps  # type: ignore[attr-defined]
    out = {
        "speed_scale": 1.0 / ((1.0 + enc.scale_error) * (1.0 - enc.slip_fraction)),
        "speed_noise_mps": enc.speed_noise_mps,
        "slip_std": enc.slip_std,
        "slip_tau_s": enc.slip_tau_s,
        "steer_noise_rad": st.noise_rad,
        "steer_drift_std_rad": st.drift_std_rad,
        "steer_drift_tau_s": st.drift_tau_s,
        "range_noise_m": la.range_noise_m,
        "dropout_prob": la.dropout_prob,
        "mixed_pixel_prob": la.mixed_pixel_prob,
        "gps_noise_m": gps.noise_m,
        "odom_time_offset_s": 0.0,
        "laser_gps_time_offset_s": -SCAN_SHIFT_S,
        "laser_time_offset_s": -SCAN_SHIFT_S,
    }
    for a in TURN_RATE_AT_DEG:  # the true turn rate over the nominal model's at reading a
        r0 = math.radians(a)
        g = brentq(lambda g, r0=r0: float(st.reading_rad(np.array(g))) - r0, -1.0, 1.0)
        out[f"turn_rate_ratio_{'L' if a > 0 else 'R'}{abs(a):.0f}deg"] = math.tan(g) / math.tan(r0)
    return out


def test_calibration_recovers_what_hw_sim_was_given(sim_cal: tuple[Calibration, object]) -> None:
    cal, sc = sim_cal
    values = cal.joint.values
    bad = []
    for name, want in _expected(sc).items():
        e = values[name]
        assert math.isfinite(e.value) and math.isfinite(e.se) and e.se > 0, name
        if abs(e.value - want) > K_SE * e.se:
            bad.append(f"{name}: fitted {e.value:.6g} +- {e.se:.2g}, given {want:.6g}")
    assert not bad, "\n".join(bad)


def test_calibration_fit_is_better_than_the_nominal_model(sim_cal: tuple[Calibration, object]) -> None:
    cal, _ = sim_cal
    v = cal.joint.values
    assert v["odom_fit_rms_m"].value < 0.6 * v["odom_nominal_rms_m"].value


def test_reading_polynomial_inverts_the_fit() -> None:
    theta = np.array([1.0, 0.003, 0.95, 0.05, 0.2, 0.0])
    poly = odometry.reading_polynomial(theta, 0.63)
    g = np.linspace(-0.6, 0.6, 13)
    r = poly[0] + poly[1] * g + poly[2] * g**2 + poly[3] * g**3
    # a cubic cannot invert a cubic exactly: 1.4 mrad measured at +-0.6 rad, allowed 2x
    assert np.max(np.abs(odometry.true_steer(theta, r) - g)) < 2.8e-3


def test_gauss_markov_fit_round_trip() -> None:
    std, tau = 0.01, 2.0
    g = odometry._g
    v5, v10 = std**2 * g(5.0 / tau), std**2 * g(10.0 / tau)
    s, t = odometry.gauss_markov_fit(v5, v10, 5.0, 10.0)
    assert s == pytest.approx(std, rel=1e-6) and t == pytest.approx(tau, rel=1e-6)


def _natnav(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "services.cli", "calibrate", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=600)


def test_calibrate_cli_on_the_acfr_logs(tmp_path: Path) -> None:
    out = tmp_path / "cal"
    p = _natnav("--data", "data/acfr-carpark-2001", "--runs", "1", "--bootstrap", "0",
                "--out", str(out), "--json")
    assert p.returncode == 0, p.stderr
    doc = json.loads(p.stdout)
    v = doc["joint"]["values"]
    assert v["odom_fit_rms_m"]["value"] < v["odom_nominal_rms_m"]["value"]
    assert {x.name for x in out.iterdir()} == {
        "acfr_ute_calibrated.toml", "localizer_noise.toml", "sensors.toml", "calibration.json"}
    prof = load_profile(out / "acfr_ute_calibrated.toml")  # the written profile loads
    # both time offsets onto the odometry's clock, or the map pairs scans with late fixes
    assert prof.laser.time_offset_s == pytest.approx(v["laser_time_offset_s"]["value"], abs=1e-6)
    assert prof.gps.time_offset_s == pytest.approx(-v["odom_time_offset_s"]["value"], abs=1e-6)
    assert prof.gps.time_offset_s < -0.01  # the ute's fixes are ~30 ms behind its odometry
    nominal = load_profile("acfr_ute")
    k = v["speed_scale"]["value"]
    assert prof.speed_mps_per_count == pytest.approx(k * nominal.speed_mps_per_count, rel=1e-5)
    sc_text = (out / "sensors.toml").read_text()
    scen = tmp_path / "s.toml"
    base = (ROOT / "hw_sim/scenarios/paper_trial.toml").read_text()
    scen.write_text(base.replace('sensors = "acfr_carpark_2001"', f'sensors = "{out / "sensors.toml"}"', 1))
    sc = load_scenario(scen)  # the written sensor block is a valid one
    assert "scale_error" in sc_text and sc.encoder.scale_error == pytest.approx(1.0 / k - 1.0, rel=1e-4)
    # the written process noise is a config file the localizer service takes
    from services.localizer.node import localizer_config
    from services.localizer.params import LocalizerParams
    from services.runtime.config import load_config

    cfg = localizer_config(load_config("localizer", LocalizerParams,
                                       ["--config", str(out / "localizer_noise.toml")]))
    q = cfg.process_noise
    assert q.steer_std_rad == pytest.approx(v["filter_steer_std_rad"]["value"], rel=1e-4)
    assert q.speed_scale_std == pytest.approx(v["filter_speed_scale_std"]["value"], rel=1e-4)


def test_calibrate_cli_errors_are_one_line(tmp_path: Path) -> None:
    p = _natnav("--data", str(tmp_path))
    assert p.returncode == 2
    assert p.stderr.strip().count("\n") == 0 and "no runN_ute.csv" in p.stderr
    p = _natnav()
    assert p.returncode == 2 and "--data" in p.stderr
