"""Real data: ``natnav eval acfr`` on the ACFR runs (map from run 1, localise run 2)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from protocol.paths import DATA_DIR
from services.evaluation.cli import cli as eval_cli
from services.mapper.cli import cli as map_cli

KEYS = ("rms_pos_m", "p95_pos_m", "max_pos_m", "rms_heading_deg", "max_heading_deg", "lost_s",
        "matched_per_scan")


def run_eval(capsys: pytest.CaptureFixture[str], *extra: str) -> dict[str, object]:
    rc = eval_cli(["acfr", "--data", str(DATA_DIR), "--map-runs", "1", "--run", "2", "--json",
                   *extra])
    out, err = capsys.readouterr()
    assert rc == 0
    assert "localised" in err  # progress goes to stderr
    result: dict[str, object] = json.loads(out)
    return result


@pytest.mark.slow
def test_run2_on_run1_map_meets_the_floor(capsys: pytest.CaptureFixture[str]) -> None:
    r = run_eval(capsys)
    for k in KEYS:
        assert k in r
    # reached when written: RMS 0.064 m, p95 0.11 m, max 0.17 m, heading RMS 1.6 deg, never lost
    assert float(r["rms_pos_m"]) <= 0.15  # type: ignore[arg-type]
    assert float(r["max_pos_m"]) <= 0.40  # type: ignore[arg-type]
    assert float(r["rms_heading_deg"]) <= 3.0  # type: ignore[arg-type]
    assert float(r["lost_s"]) == 0.0  # type: ignore[arg-type]
    assert float(r["matched_per_scan"]) >= 1.5  # type: ignore[arg-type]
    assert r["gps_fixes_scored"] == 1555


@pytest.mark.slow
def test_slam_without_a_map_stays_bounded(capsys: pytest.CaptureFixture[str]) -> None:
    r = run_eval(capsys, "--slam", "--map-runs", "0")
    # reached when written: RMS 0.17 m, max 0.58 m, never lost (open-loop odometry: ~8 m)
    assert r["map_landmarks"] == 0 and int(r["slam_landmarks"]) > 10  # type: ignore[call-overload]
    assert float(r["rms_pos_m"]) <= 0.6  # type: ignore[arg-type]
    assert float(r["lost_s"]) <= 5.0  # type: ignore[arg-type]


def test_eval_rejects_run_in_its_own_map(capsys: pytest.CaptureFixture[str]) -> None:
    assert eval_cli(["acfr", "--map-runs", "2", "--run", "2", "--quiet"]) == 2
    # the extractor service's persistence runs the CSS extractor only
    assert eval_cli(["acfr", "--features", "simple", "--persistence", "--quiet"]) == 2
    assert "--persistence needs the css features" in capsys.readouterr().err


def test_map_cli_build_info_query(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out_map = tmp_path / "m.sqlite"
    assert map_cli(["build", "--data", str(DATA_DIR), "--runs", "1", "-o", str(out_map)]) == 0
    capsys.readouterr()
    assert map_cli(["info", str(out_map)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["landmarks"] > 50 and info["version"] == 1
    assert map_cli(["query", str(out_map), "--x", "0", "--y", "0", "--radius", "5", "--json"]) == 0
    q = json.loads(capsys.readouterr().out)
    assert q["version"] == 1 and len(q["ids"]) > 0
    assert map_cli(["info", str(tmp_path / "missing.sqlite")]) == 2
    # the evaluation can localise on the stored map instead of building its own
    figs = tmp_path / "figs"
    assert eval_cli(["acfr", "--data", str(DATA_DIR), "--map", str(out_map), "--run", "2",
                     "--json", "--quiet", "--figures", str(figs)]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["map_landmarks"] == info["landmarks"] and float(r["rms_pos_m"]) <= 0.15
    # the one figure set, and the one scorer's keys next to the eval's own
    for name in ("fig08_09_path.png", "fig09b_heading.png", "fig10a_errors.png",
                 "fig10b_innovations.png"):
        assert (figs / name).stat().st_size > 10_000, name
    assert r["truth_samples"] == r["gps_fixes_scored"] and r["max_pos_m"] >= r["p95_pos_m"]
    assert r["status_s"] == r["status_reason_s"]
    assert eval_cli(["acfr", "--map", str(tmp_path / "missing.sqlite"), "--quiet"]) == 2


@pytest.mark.slow
def test_a_diverging_filter_is_reported_lost(capsys: pytest.CaptureFixture[str]) -> None:
    """Mis-tuned (steering std 1 deg: overconfident at full lock) the filter diverges on
    run 2; the evidence (match ratio) must say so rather than claim tracking."""
    r = run_eval(capsys, "--steer-std-deg", "1")
    assert float(r["rms_pos_m"]) > 1.0  # type: ignore[arg-type]
    assert float(r["lost_s"]) > 100.0  # type: ignore[arg-type]
