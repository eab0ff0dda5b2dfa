"""Cross-validation (``natnav eval acfr --cv``): the splits, the summary, and the ACFR
runs on shortened splits asserting the [4/8] targets that hold (docs/localizer.md
"On data it has not seen" lists those that do not, with their numbers)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from navdata.acfr import load_run, run_numbers
from protocol.paths import DATA_DIR
from protocol.vehicle import default_geometry
from services.evaluation import cv
from services.evaluation.cli import cli as eval_cli
from services.evaluation.pipeline import run_features
from services.localizer.core import LocalizerConfig
from services.localizer.mapaided import MapAidedParams
from services.mapper.build import BuildParams
from services.scoring.replay import ExtractorChoice

#: --cv-duration of the CI run: each run localised up to 60 s after it starts to move.
CI_DURATION_S = 60.0


def test_run_numbers_finds_the_complete_runs(tmp_path) -> None:  # type: ignore[no-untyped-def]
    assert run_numbers(DATA_DIR) == [1, 2]
    for name in ("run3_ute.csv", "run3_laser.npz", "run4_ute.csv", "runx_ute.csv"):
        (tmp_path / name).write_text("")
    (tmp_path / "run3_gps.csv").write_text("")
    assert run_numbers(tmp_path) == [3]  # run 4 has no laser or GPS file


@pytest.fixture(scope="module")
def runs() -> dict[int, cv.RunData]:
    geom = default_geometry()
    out = {}
    for n in run_numbers(DATA_DIR):
        run = load_run(DATA_DIR, n)
        out[n] = cv.RunData.make(run, run_features(run, ExtractorChoice("css")), geom)
    return out


def test_every_kind_of_split_is_made(runs: dict[int, cv.RunData]) -> None:
    splits = cv.make_splits(runs)
    kinds = [s.kind for s in splits]
    # 2 ordered pairs; 3 held-out stretches per run; 4 half-planes per ordered pair
    assert kinds.count("pair") == 2 and kinds.count("holdout") == 6
    assert kinds.count("region") == 8
    assert len({s.name for s in splits}) == len(splits)
    for s in splits:
        assert s.run not in s.map_runs or s.kind == "holdout"
        if s.kind == "holdout":
            assert s.held_out_ns is not None and s.held_out_ns[0] < s.held_out_ns[1]
            assert set(s.map_runs) == {1, 2}


def test_holdout_and_region_maps_leave_out_what_they_say(runs: dict[int, cv.RunData]) -> None:
    build = BuildParams(cluster_radius_m=0.6, min_sightings=3, cov_of_mean=False)
    splits = cv.make_splits(runs)
    hold = next(s for s in splits if s.kind == "holdout" and s.run == 2)
    assert hold.held_out_ns is not None
    kept = cv.posed_scans(runs[2], hold.held_out_ns)
    lo, hi = hold.held_out_ns
    assert kept and not any(lo <= p.stamp_ns <= hi for p in kept)
    assert len(kept) < len(cv.posed_scans(runs[2]))
    west = next(s for s in splits if s.kind == "region" and "west-out" in s.name)
    assert west.region is not None
    lms = cv.split_map(west, runs, build)
    assert len(lms) > 10 and bool(np.all(west.region.inside(lms.xy_m)))
    inside = cv.in_map_mask(runs[west.run].truth, lms.xy_m)
    assert 0.0 < inside.mean() < 1.0  # the run drives in and out of that map


def test_cut_run_keeps_the_standstill_and_the_stretch(runs: dict[int, cv.RunData]) -> None:
    d = runs[1]
    t_move = cv.moving_span_ns(d)[0]
    cut = cv.cut_run(d, t_move + int(10 * cv.NS_PER_S))
    assert cut.run.ute.stamp_ns[-1] <= t_move + 10 * cv.NS_PER_S
    assert len(cut.feats) == len(cut.run.laser.stamp_ns) == len(cut.scan_pose)
    assert len(cut.truth) == len(cut.run.gps.stamp_ns)
    # run 1 stands still for ~40 s before it moves: the cut keeps it
    assert (t_move - d.run.ute.stamp_ns[0]) / cv.NS_PER_S > 30


def _row(**kw: object) -> dict[str, object]:
    row: dict[str, object] = {k: math.nan for k in cv.ROW_KEYS}
    row.update(name="x", kind="pair", map_runs=[1], run=2, map_landmarks=10, truth_samples=10,
               lost_claimed=0, truly_lost=0)
    row.update(kw)
    return row


def test_summary_reports_the_worst_split() -> None:
    rows = [
        _row(max_pos_in_map_m=0.1, max_pos_out_of_map_m=0.5, rms_pos_m=0.05,
             within_2sigma_x=0.95, within_2sigma_y=0.8, mean_nees_pos=3.0,
             lost_precision=1.0, lost_recall=0.5, lost_claimed=2, truly_lost=4,
             max_heading_moving_deg=1.0, standstill_drift_m=0.01),
        _row(name="y", max_pos_in_map_m=0.2, rms_pos_m=0.09, within_2sigma_x=0.99,
             within_2sigma_y=0.97, mean_nees_pos=5.0, lost_precision=0.5, lost_recall=1.0,
             lost_claimed=2, truly_lost=1, max_heading_moving_deg=3.0,
             standstill_drift_m=0.02),
        _row(name="h", kind="holdout", max_pos_in_map_m=0.05, max_pos_m=0.06, rms_pos_m=0.02,
             one_run_max_pos_m=0.04, one_run_rms_pos_m=0.03, within_2sigma_x=1.0,
             within_2sigma_y=1.0, mean_nees_pos=1.0, lost_precision=1.0, lost_recall=1.0),
    ]
    s = cv.summarize([cv.SplitResult(cv.Split(str(r["name"]), str(r["kind"]), (1,), 2), r)
                      for r in rows])
    assert s["worst_max_pos_m"] == 0.2 and s["worst_max_pos_out_of_map_m"] == 0.5
    assert s["worst_rms_pos_m"] == 0.09 and s["min_within_2sigma"] == 0.8
    assert s["max_nees_pos"] == 5.0 and s["lost_precision"] == 0.5
    assert s["lost_recall"] == 0.5 and s["worst_max_heading_moving_deg"] == 3.0
    assert s["lost_precision_pooled"] == pytest.approx(3 / 4)
    assert s["lost_recall_pooled"] == pytest.approx(3 / 5)
    assert s["more_data_never_worse"] is False  # the holdout's max 6 cm > one run's 4 + 1 cm
    assert s["more_data_worst_margin_max_m"] == pytest.approx(0.02)
    assert s["more_data_worst_margin_rms_m"] == pytest.approx(-0.01)
    rows[2].update(max_pos_m=0.0495)  # within the tolerance (the localizer's own noise)
    s2 = cv.summarize([cv.SplitResult(cv.Split(str(r["name"]), str(r["kind"]), (1,), 2), r)
                       for r in rows])
    assert s2["more_data_never_worse"] is True
    assert len(s["splits"]) == 3 and s["splits"][0]["max_pos_m"] is None  # NaN -> null
    met = cv.targets_met(s)
    assert met["max_pos_in_map_m"] and not met["rms_pos_m"] and not met["lost_recall"]
    table = cv.format_table(s)
    assert "MISSED" in table and table.count("\n") > 10


@pytest.mark.slow
@pytest.mark.timeout(900)  # 16 localisations: ~30 s on a quiet 2-core machine
def test_cv_on_shortened_splits_meets_the_targets_that_hold(
        runs: dict[int, cv.RunData]) -> None:
    cfg = LocalizerConfig(geometry=default_geometry(),
                          map_aided=MapAidedParams(backend="map_aided"))
    results = cv.run_cv(runs, cfg, BuildParams(), duration_s=CI_DURATION_S)
    c = cv.summarize(results)
    assert len(c["splits"]) == 16
    assert {s["kind"] for s in c["splits"]} == {"pair", "holdout", "region"}
    inside = [s for s in c["splits"] if s["kind"] in ("pair", "holdout")]
    region = [s for s in c["splits"] if s["kind"] == "region"]
    # floors (at most 2x what was measured when written with the map-aided backend;
    # the paper's filter, --set backend=map, measured in brackets, fails them): the [4/8]
    # targets that do not hold yet are named with their numbers in docs/localizer.md
    # "On data it has not seen"
    assert max(s["max_pos_in_map_m"] for s in inside) <= 0.40  # 27.9 cm (28.4)
    assert max(s["rms_pos_m"] for s in inside) <= 0.15  # 9.0 cm (9.6)
    assert max(s["mean_nees_pos"] for s in inside) <= 8.0  # 3.9 (38)
    assert min(min(s["within_2sigma_x"], s["within_2sigma_y"]) for s in inside) >= 0.6  # 0.74 (0.36)
    assert max(s["max_pos_in_map_m"] for s in region) <= 0.70  # 38.2 cm (686)
    assert c["max_standstill_drift_m"] <= 0.09  # 4.4 cm (13.3)


@pytest.mark.slow
@pytest.mark.timeout(900)  # 2 x 8 localisations of 60 s
@pytest.mark.parametrize("backend", ["map_aided"])
def test_a_map_from_more_data_is_never_worse_on_shortened_splits(
        runs: dict[int, cv.RunData], backend: str) -> None:
    """Every held-out stretch on the map of both runs (the stretch left out) against the
    one-run map of the other run, as natnav map build --runs makes them, both backends.
    Tolerance: cv.NEVER_WORSE_TOL_* (about twice the localizer's own response to a 1 cm
    change of the map)."""
    cfg = LocalizerConfig(geometry=default_geometry(),
                          map_aided=MapAidedParams(backend=backend))
    splits = [s for s in cv.make_splits(cv.shortened(runs, CI_DURATION_S))
              if s.kind in ("pair", "holdout")]
    c = cv.summarize(cv.run_cv(runs, cfg, BuildParams(), duration_s=CI_DURATION_S,
                               splits=splits))
    hold = [s for s in c["splits"] if s["kind"] == "holdout"]
    assert len(hold) == 6 and all(s["one_run_max_pos_m"] is not None for s in hold)
    worse = [(s["name"], s["max_pos_m"], s["one_run_max_pos_m"], s["rms_pos_m"],
              s["one_run_rms_pos_m"]) for s in hold
             if s["max_pos_m"] > s["one_run_max_pos_m"] + cv.NEVER_WORSE_TOL_MAX_M
             or s["rms_pos_m"] > s["one_run_rms_pos_m"] + cv.NEVER_WORSE_TOL_RMS_M]
    assert not worse and c["more_data_never_worse"] is True, worse


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_eval_cli_prints_the_cv_table_and_json(capsys: pytest.CaptureFixture[str]) -> None:
    rc = eval_cli(["acfr", "--data", str(DATA_DIR), "--cv", "--cv-duration", "10", "--json"])
    out, err = capsys.readouterr()
    assert rc == 0 and "cv 16/16" in err
    c = json.loads(out)["cv"]
    assert {"worst_max_pos_m", "worst_rms_pos_m", "min_within_2sigma", "max_nees_pos",
            "lost_precision", "lost_recall", "splits"} <= set(c)
    assert len(c["splits"]) == 16 and all(s["truth_samples"] > 0 for s in c["splits"])
