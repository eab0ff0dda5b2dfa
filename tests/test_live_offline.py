"""The live real-data path equals the offline one (issue [3/8]).

The live stack on the ACFR logs (``natnav demo --dataset``) once diverged (RMS 6 m, 236 s
of 311 s lost, NEES ~5,000) while ``natnav eval acfr`` localised the same run at 6.4 cm:
the demo's map stored the covariance of the MEAN of each landmark's sightings (2.7 cm),
and the offline one extracted without persistence. These tests run the two paths,
persistence on in both (the extractor service), and compare them with one scorer:

- in-process, whole runs, both map/run splits: the demo's pipeline (hw_sim packing,
  gateway decoding, extractor service, demo mapping, localizer service config) against
  ``natnav eval acfr --persistence``'s (logged values, the same extractor, its map, its
  config);
- live, shortened: ``natnav demo --dataset ... --clock scaled:4`` as processes over
  Zenoh (device time: hw_sim's adapter carries simulated time), against the offline
  localization in the demo's map over the same span.

Bounds (the issue's): RMS and peak within 15 % of offline, NEES within 2x. Measured
(docs/demo.md): in-process the two paths agree to the digit (same map, same features,
identical inputs); live at 4x the stamps are within a few ms of the logs.
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from navdata.acfr import load_run
from protocol.messages import Landmarks, Odometry
from protocol.paths import DATA_DIR
from protocol.vehicle import default_geometry
from services.evaluation.pipeline import for_mapping, run_features
from services.mapper.build import BuildParams
from services.mapper.store import Landmarks as MapLandmarks
from services.mapper.store import MapStore
from services.mapper.survey import map_from_runs
from services.scoring.replay import ExtractorChoice
from tests import live_offline as lo

#: The issue's bounds: live within 15 % of offline on RMS and peak, NEES within 2x.
REL_TOL = 0.15
NEES_FACTOR = 2.0
#: Span of each run the live test drives, s of the logs (30 s of wall time at 4x): past
#: the first sharp turn of run 2 (about 70 s in), where the old demo map lost the track.
LIVE_SPAN_S = 120.0
#: Longest the live demo may take (startup 15-40 s per phase on a loaded machine), s.
LIVE_TIMEOUT_S = 400.0


def _close(live: dict[str, Any], offline: dict[str, Any]) -> None:
    """The issue's bounds between a live and an offline score (metric name -> value)."""
    for name in ("rms_pos_m", "max_pos_m"):
        a, b = live[name], offline[name]
        assert abs(a - b) <= REL_TOL * b, f"{name}: live {a:.4f} m, offline {b:.4f} m"
    a, b = live["nees_mean"], offline["nees_mean"]
    assert b / NEES_FACTOR <= a <= NEES_FACTOR * b, f"NEES: live {a:.2f}, offline {b:.2f}"


@dataclass(frozen=True)
class LivePath:
    """The in-process live path of one run: gateway messages and extractor landmarks."""

    odometry: list[Odometry]
    landmarks: list[Landmarks]


@pytest.fixture(scope="module")
def live_paths() -> dict[int, LivePath]:
    out = {}
    for run in (1, 2):
        odometry, scans = lo.gateway_messages(DATA_DIR, run)
        out[run] = LivePath(odometry, lo.extractor_landmarks(odometry, scans))
    return out


def _eval_map(run: int) -> MapLandmarks:
    """``natnav eval acfr --persistence``'s map of ``run`` (at GPS reference poses)."""
    r = load_run(DATA_DIR, run)
    feats = for_mapping(run_features(r, ExtractorChoice("css", persistence=True)))
    return map_from_runs([(r, feats)], default_geometry(), BuildParams())


@pytest.mark.parametrize(("map_run", "run"), [(1, 2), (2, 1)])
def test_demo_pipeline_localises_like_the_eval(live_paths: dict[int, LivePath], map_run: int,
                                               run: int) -> None:
    """``natnav demo --dataset`` and ``natnav eval acfr --persistence``, each with its map."""
    m = live_paths[map_run]
    demo_map = lo.demo_map(DATA_DIR, map_run, m.landmarks)
    eval_map = _eval_map(map_run)
    assert abs(len(demo_map) - len(eval_map)) <= 0.05 * len(eval_map), (len(demo_map), len(eval_map))
    r = live_paths[run]
    live = lo.scored(lo.localize_live(DATA_DIR, run, r.odometry, r.landmarks,
                                      demo_map.to_view())).values
    offline = lo.scored(lo.localize_offline(load_run(DATA_DIR, run), eval_map.to_view())).values
    assert offline["lost_s"] == 0.0 and offline["rms_pos_m"] < 0.15, offline
    _close(live, offline)
    assert live["lost_s"] == 0.0, live["lost_s"]


@pytest.fixture(scope="module")
def live_demo(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[dict[str, Any], Path]]:
    """``natnav demo --dataset ... --map-run 1 --run 2 --clock scaled:4``, each run cut to
    its first LIVE_SPAN_S: the mapping run builds the map, the localization run tracks;
    every service a process over Zenoh, hw_sim 4 times faster than real time."""
    out = tmp_path_factory.mktemp("live-real")
    proc = subprocess.run(
        [sys.executable, "-m", "services.cli", "demo", "--dataset", str(DATA_DIR),
         "--map-run", "1", "--run", "2", "--clock", "scaled:4", "--duration", str(LIVE_SPAN_S),
         "--out", str(out), "--no-figures", "--json", "--no-fail"],  # equality, not the paper
        capture_output=True, text=True, timeout=LIVE_TIMEOUT_S, check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    yield json.loads(proc.stdout.strip().splitlines()[-1]), out / "map.sqlite"


def test_live_real_data_run_at_4x_equals_the_offline_one(live_demo: tuple[dict[str, Any], Path]
                                                         ) -> None:
    """Within 15 % of ``natnav eval acfr --persistence`` in the same map (the demo's) on
    RMS and peak, NEES within 2x, over the same span of run 2."""
    result, map_path = live_demo
    with MapStore(map_path, readonly=True) as store:
        view = store.all().to_view()
    offline = lo.scored(lo.localize_offline(load_run(DATA_DIR, 2), view,
                                            until_ns=int(LIVE_SPAN_S * 1e9))).values
    assert result["clock"] == "scaled:4"
    assert result["truth_samples"] >= 0.9 * offline["truth_samples"]
    _close({"rms_pos_m": result["rms_pos_m"], "max_pos_m": result["peak_pos_m"],
            "nees_mean": result["nees_mean"]}, offline)
    assert result["status_s"]["lost"] == 0.0, result["status_s"]
