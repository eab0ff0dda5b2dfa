"""The scenario suite in CI: every scenario of ``services.suite.core.SUITE``, shortened,
through the same offline cores as ``natnav bench suite``; each must meet the suite's
thresholds (within 2 sigma >= 90 %, mean NEES <= 2 x dof, peak <= 25 cm while landmarks
are in view) except the misses measured today, which stay in the table with their
numbers (issue [2/8]; [4/8] moves them into the assertions as each one passes: a miss
that starts to pass only needs deleting from KNOWN_MISSES, a new miss fails).
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from services.suite.cli import COLUMNS, rows_table
from services.suite.core import SUITE, THRESHOLDS, SuiteRow, meets, run_scenario

ROOT = Path(__file__).resolve().parents[1]
#: CI length of each run, s: 20 s, except where the scenario's point comes later (the
#: landmark gap is from 14 s to 35 s; the loop turns its first corner at 30 s) and the
#: 37.5 and 75 Hz layouts (7.5 and 15 times the scans).
CI_DURATION_S: dict[str, float] = {
    "landmark_gap": 45.0, "loop_500m": 40.0,
    "lms_180_1deg_75hz": 10.0, "lms_100_1deg_75hz": 10.0,
    "lms_180_05deg_37hz": 12.0, "lms_100_05deg_37hz": 12.0,
}
DEFAULT_CI_DURATION_S = 20.0
#: Thresholds each scenario misses today on its CI length (measured, see
#: docs/scenarios.md for the full-length table).
KNOWN_MISSES: dict[str, set[str]] = {name: set() for name in SUITE}
KNOWN_MISSES.update({
    # mean NEES 9.3 and 8.9 for 3 dof (CSS points on the islands' cars, 7 matched per
    # scan, errors correlated between scans); the compact ute within 2 sigma 85 %
    "figure_eight": {"nees"},
    "second_vehicle": {"nees", "within_2sigma"},
    # few landmarks, far apart: 0.89 m in view after long dead reckoning between cars
    "sparse_lot": {"peak_in_view"},
    # 91 cm in view after 22 s blind: the filter re-converges slower than 2 s
    "landmark_gap": {"peak_in_view"},
    # 37.5-75 Hz over 180 deg: updates far more often than the observation errors
    # decorrelate (within 2 sigma 72-82 %, mean NEES 21-34 for 3 dof)
    "lms_180_1deg_75hz": {"within_2sigma", "nees"},
    "lms_180_05deg_37hz": {"within_2sigma", "nees"},
})
#: Fewest map landmarks a mapping run of CI length must give (sparse_lot: a car every
#: 20-30 m, 4 landmarks in its first 20 s; every other scenario 19 or more).
MIN_MAP_LANDMARKS: dict[str, int] = {"sparse_lot": 3}
DEFAULT_MIN_MAP_LANDMARKS = 10


@pytest.fixture(scope="module")
def rows() -> dict[str, SuiteRow]:
    return {name: run_scenario(name, CI_DURATION_S.get(name, DEFAULT_CI_DURATION_S))
            for name in SUITE}


@pytest.mark.slow
@pytest.mark.parametrize("name", SUITE)
def test_scenario_meets_the_suite_thresholds(name: str, rows: dict[str, SuiteRow]) -> None:
    row = rows[name]
    v = row.values
    asserted = [t for t in THRESHOLDS if t not in KNOWN_MISSES[name]]
    failed = [f"{t}: {THRESHOLDS[t][0]} = {v[THRESHOLDS[t][0]]:.3f} (bound {THRESHOLDS[t][1]} "
              f"{THRESHOLDS[t][2]})" for t in asserted if not meets(v, t)]
    assert not failed, f"{name}: " + "; ".join(failed)


@pytest.mark.slow
def test_every_scenario_stays_in_the_table_with_its_numbers(rows: dict[str, SuiteRow]) -> None:
    table = rows_table(list(rows.values()))
    for name, row in rows.items():
        assert name in table
        for _, metric, _, _ in COLUMNS:
            assert math.isfinite(row.values[metric]), f"{name}: {metric} is not a number"
        assert row.values["scans"] > 0
        assert row.values["map_landmarks"] >= MIN_MAP_LANDMARKS.get(name, DEFAULT_MIN_MAP_LANDMARKS)
        # the misses are reported, never hidden
        assert set(row.misses) == {t for t in THRESHOLDS if not meets(row.values, t)}


def test_suite_has_the_scenarios_the_issue_lists() -> None:
    must = {"paper_trial", "dense_lot", "sparse_lot", "landmark_gap", "loop_500m",
            "parallel_angled", "lms_180_1deg_75hz", "second_vehicle", "start_offset"}
    assert must <= set(SUITE) and len(SUITE) >= 8


def test_bench_suite_cli_json() -> None:
    p = subprocess.run([sys.executable, "-m", "services.cli", "bench", "suite", "paper_trial",
                        "--duration", "6", "--json"], cwd=ROOT, capture_output=True, text=True,
                       timeout=600)
    assert p.returncode == 0, p.stderr
    doc = json.loads(p.stdout)
    (sc,) = doc["scenarios"]
    assert sc["name"] == "paper_trial" and sc["duration_s"] == 6.0
    for key in ("max_pos_m", "rms_pos_m", "max_heading_deg", "within_2sigma_worst", "nees_mean",
                "lost_s", "matched_per_scan", "max_pos_in_view_m"):
        assert sc[key] is not None, key
    assert set(doc["thresholds"]) == set(THRESHOLDS)
    bad = subprocess.run([sys.executable, "-m", "services.cli", "bench", "suite", "no_such"],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "no_such" in bad.stderr
