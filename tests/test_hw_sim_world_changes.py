"""hw_sim: a world that changes between the mapping and the localization run, sensor
blocks, and the new sensor error models."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from hw_sim.errors import ScenarioError
from hw_sim.scenario import load_scenario
from hw_sim.sensors import gauss_markov
from hw_sim.sim import Run, simulate
from hw_sim.world import SAME_CORNER_M


def test_paper_trial_changes_at_least_a_tenth_of_its_cars() -> None:
    sc = load_scenario("paper_trial")
    loc = sc.for_phase("localization")
    assert sc.active_world is sc.world and loc.active_world is sc.changed_world
    before, after = sc.world.cars, loc.active_world.cars
    gone = ~sc.corner_exists.reshape(-1, 4).all(axis=1)
    arrived = len(after) - (len(before) - round(sc.changes.leave_share * len(before)))
    assert gone.sum() + arrived >= 0.10 * len(before)
    # every corner flagged as still there is in the changed world, within SAME_CORNER_M
    keep = sc.world.corners_xy()[sc.corner_exists]
    now = loc.active_world.corners_xy()
    d = np.min(np.hypot(keep[:, None, 0] - now[None, :, 0], keep[:, None, 1] - now[None, :, 1]), axis=1)
    assert np.all(d < SAME_CORNER_M)
    gone_xy = sc.world.corners_xy()[~sc.corner_exists]
    d = np.min(np.hypot(gone_xy[:, None, 0] - now[None, :, 0], gone_xy[:, None, 1] - now[None, :, 1]), axis=1)
    assert np.all(d >= SAME_CORNER_M)
    # people and cars stay movers, the changed run adds some
    assert len(loc.active_world.movers) > len(sc.world.movers) >= 3


def test_changes_are_seeded_and_leave_the_mapping_world_alone() -> None:
    a = load_scenario("paper_trial", phase="localization")
    b = load_scenario("paper_trial", phase="localization")
    np.testing.assert_array_equal(a.active_world.cars, b.active_world.cars)
    c = load_scenario("paper_trial", seed=99, phase="localization")
    ca, cc = a.active_world.cars, c.active_world.cars
    assert ca.shape != cc.shape or not np.allclose(ca, cc)  # another world seed, other changes
    # a noise seed (dataclasses.replace / --seed) keeps the world and its changes
    d = a.for_phase("localization", seed=a.seed + 1)
    np.testing.assert_array_equal(d.active_world.cars, a.active_world.cars)
    m = load_scenario("paper_trial")
    np.testing.assert_array_equal(m.world.cars, a.world.cars)


def test_run_carries_which_mapped_corners_still_exist() -> None:
    sc = load_scenario("paper_trial")
    short = dataclasses.replace(sc, duration_s=2.0)
    mapping = simulate(short)
    loc = simulate(short.for_phase("localization", seed=sc.seed + 1))
    assert mapping.map_corners_exist.all()
    np.testing.assert_array_equal(loc.map_corners_xy, mapping.corners_xy)
    np.testing.assert_array_equal(loc.map_corners_exist, sc.corner_exists)
    assert len(loc.corners_xy) != len(mapping.corners_xy) or not np.allclose(loc.corners_xy, mapping.corners_xy)


def test_run_files_without_the_new_fields_still_load(tmp_path: Path) -> None:
    run = simulate(dataclasses.replace(load_scenario("figure_eight"), duration_s=1.0))
    path = tmp_path / "r.npz"
    run.save(path)
    with np.load(path) as z:
        old = {k: z[k] for k in z.files if not k.startswith("map_corners")}
    np.savez(tmp_path / "old.npz", **old)
    back = Run.load(tmp_path / "old.npz")
    assert len(back.map_corners_xy) == 0 and back.scan_rate_hz == run.scan_rate_hz


def _write(tmp: Path, body: str, block: str | None = None) -> Path:
    base = (Path(__file__).resolve().parents[1] / "hw_sim/scenarios/figure_eight.toml").read_text()
    if block is not None:
        (tmp / "blk.toml").write_text(block)
    p = tmp / "s.toml"
    p.write_text(base.replace('sensors = "acfr_carpark_2001"', body, 1))
    return p


def test_sensor_block_is_overridden_key_by_key(tmp_path: Path) -> None:
    p = _write(tmp_path, 'sensors = "blk.toml"',
               "[encoder]\nscale_error = 0.02\nspeed_noise_mps = 0.03\n[steering]\ngain_error = 0.05\n")
    text = p.read_text() + "\n[steering]\nnoise_rad = 0.004\n"
    p.write_text(text.replace("[encoder]\nrate_hz = 40.0", "[encoder]\nrate_hz = 40.0\nspeed_noise_mps = 0.01"))
    sc = load_scenario(p)
    assert sc.encoder.scale_error == 0.02 and sc.encoder.speed_noise_mps == 0.01
    assert sc.steering.gain_error == 0.05 and sc.steering.noise_rad == 0.004


def test_sensor_block_errors_name_the_file_and_key(tmp_path: Path) -> None:
    p = _write(tmp_path, 'sensors = "blk.toml"', "[encoder]\nscale_eror = 0.02\n")
    with pytest.raises(ScenarioError, match=r"encoder\.scale_eror: unknown key") as e:
        load_scenario(p)
    assert "blk.toml" in str(e.value)
    p = _write(tmp_path, 'sensors = "nope"')
    with pytest.raises(ScenarioError, match="cannot read sensor block"):
        load_scenario(p)
    with pytest.raises(ScenarioError, match="phase"):
        load_scenario("paper_trial", phase="later")


def test_gauss_markov_has_its_std_and_correlation_time() -> None:
    rng = np.random.default_rng(3)
    x = gauss_markov(400_000, 0.02, 0.5, 0.025, rng)
    assert np.std(x) == pytest.approx(0.02, rel=0.03)  # 400k samples, 20 per tau: ~1 % SE
    lag = int(0.5 / 0.025)
    r = np.corrcoef(x[:-lag], x[lag:])[0, 1]
    assert r == pytest.approx(np.exp(-1.0), abs=0.03)


def test_steering_reading_model() -> None:
    sc = load_scenario("paper_trial")
    st = dataclasses.replace(sc.steering, bias_rad=0.01, gain_error=0.1, quadratic_per_rad=0.2,
                             cubic_per_rad2=-0.3)
    g = np.array([-0.5, 0.0, 0.5])
    np.testing.assert_allclose(st.reading_rad(g), 0.01 + 1.1 * g + 0.2 * g**2 - 0.3 * g**3)
