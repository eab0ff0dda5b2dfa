"""``natnav map build / merge / info`` on the ACFR runs (the command a user runs)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from navdata.acfr import load_run
from protocol.paths import DATA_DIR
from protocol.vehicle import default_geometry
from services.evaluation.mapcmd import cli as natnav_map
from services.evaluation.pipeline import for_mapping, run_features
from services.mapper.cli import cli as map_cli
from services.mapper.store import MapStore
from services.mapper.survey import map_from_runs
from services.scoring.replay import DEFAULT_PERSISTENCE, ExtractorChoice


@pytest.fixture(scope="module")
def run1_map(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("maps") / "run1.sqlite"
    assert map_cli(["build", "--data", str(DATA_DIR), "--runs", "1", "-o", str(path)]) == 0
    return path


def test_merge_a_gps_run_then_info(run1_map: Path, tmp_path: Path,
                                   capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "m.sqlite"
    shutil.copy(run1_map, path)
    with MapStore(path, readonly=True) as store:
        n1 = store.count()
    capsys.readouterr()
    assert map_cli(["merge", str(path), "--data", str(DATA_DIR), "--run", "2", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    (run,) = out["runs"]
    assert run["run_id"] == 2 and run["source"] == "gps" and run["aligned"]
    # measured: offset (-1.0, +0.7) cm, std 0.8-0.9 cm, 100 pairs; RTK runs of one day agree
    assert run["align_pairs"] >= 50 and all(abs(v) < 0.05 for v in run["offset_m"])
    assert run["matched"] >= 50 and out["version"] == 2
    assert out["landmarks"] == n1 + run["added"] and run["added"] > 0
    assert map_cli(["info", str(path)]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["schema"] == 2 and info["version"] == 2 and info["provisional"] == 0
    assert sum(info["by_kind"].values()) == info["landmarks"] == out["landmarks"]
    assert sum(info["by_exist"].values()) == info["landmarks"]
    assert set(info["by_exist"]) == {">=0.9", "0.5-0.9", "<0.5"}
    # most landmarks are seen on both runs; some of one run's were not seen on the other's
    assert info["by_exist"][">=0.9"] > info["landmarks"] / 2 and info["by_exist"]["<0.5"] > 0
    assert [r["run_id"] for r in info["runs"]] == [1, 2]
    assert {"landmarks", "version", "bounds_m", "meta"} <= set(info)  # the original keys
    assert map_cli(["info", str(path), "--table"]) == 0
    table = capsys.readouterr().out
    assert "kind" in table and ">=0.9" in table and "runs:" in table
    # another map's runs merge in too (their kept scans), re-aligned
    other = tmp_path / "other.sqlite"
    assert map_cli(["merge", str(other), "--from", str(path), "--json"]) == 0
    both = json.loads(capsys.readouterr().out)
    assert [r["run_id"] for r in both["runs"]] == [1, 2]
    assert both["landmarks"] == out["landmarks"]


def test_the_built_map_is_the_map_eval_scores(tmp_path: Path) -> None:
    """``natnav map build --runs 1 2`` = the map of ``natnav eval acfr --map-runs 1 2`` and
    of the cv (the live extractor's features, run by run, aligned, fused, counted)."""
    path = tmp_path / "m12.sqlite"
    assert natnav_map(["build", "--data", str(DATA_DIR), "--runs", "1", "2", "-o",
                       str(path)]) == 0
    with MapStore(path, readonly=True) as store:
        built = store.all()
    ext = ExtractorChoice("css", persistence=DEFAULT_PERSISTENCE)
    runs = [(r, for_mapping(run_features(r, ext))) for r in (load_run(DATA_DIR, 1),
                                                             load_run(DATA_DIR, 2))]
    scored = map_from_runs(runs, default_geometry())
    a, b = np.argsort(built.ids), np.argsort(scored.ids)
    assert len(built) == len(scored) > 50
    assert np.allclose(built.xy_m[a], scored.xy_m[b], atol=1e-9)
    assert np.allclose(built.cov_m2[a], scored.cov_m2[b], atol=1e-12)
    assert np.allclose(built.exist_prob[a], scored.exist_prob[b], atol=1e-6)


@pytest.mark.slow
def test_merge_a_localized_run(run1_map: Path, tmp_path: Path,
                               capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "m.sqlite"
    shutil.copy(run1_map, path)
    capsys.readouterr()
    assert natnav_map(["merge", str(path), "--data", str(DATA_DIR), "--run", "2",
                       "--poses", "localized", "--json"]) == 0
    (run,) = json.loads(capsys.readouterr().out)["runs"]
    # the localizer's poses are in the map's frame already: a small offset, many pairs
    assert run["source"] == "localized" and run["aligned"] and run["align_pairs"] >= 50
    assert all(abs(v) < 0.05 for v in run["offset_m"])
    with MapStore(path, readonly=True) as store:
        assert [r.source for r in store.runs()] == ["gps", "localized"]
    # the mapper's own command cannot localize (it is below the replay loop): one line
    assert map_cli(["merge", str(path), "--data", str(DATA_DIR), "--run", "2",
                    "--poses", "localized"]) == 2
    assert "--poses localized needs the localizer" in capsys.readouterr().err


def test_bad_maps_and_arguments_are_one_line(tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.sqlite"
    bad.write_text("not sqlite\n" * 50)
    for argv in (["info", str(bad)], ["query", str(bad), "--x", "0", "--y", "0", "--radius", "1"],
                 ["merge", str(bad), "--run", "1"], ["info", str(tmp_path / "missing.sqlite")],
                 ["merge", str(tmp_path / "m.sqlite"), "--from", str(bad)],
                 ["merge", str(tmp_path / "m.sqlite"), "--run", "1", "--cluster-radius", "0"]):
        capsys.readouterr()
        assert map_cli(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert err.startswith("natnav map: ") and "\n" not in err, (argv, err)
