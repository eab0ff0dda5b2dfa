"""The live real-data path equals the offline one (issue [3/8]).

The live stack on the ACFR logs (``natnav demo --dataset``) once diverged (RMS 6 m, 236 s
of 311 s lost, NEES ~5,000) while ``natnav eval acfr`` localised the same run at 6.4 cm:
the demo's map stored the covariance of the MEAN of each landmark's sightings (2.7 cm),
and the extractor dropped a quarter of the points for persistence. These tests run the
two paths and compare them with one scorer:

- in-process, whole runs, both map/run splits: the demo's pipeline (hw_sim packing,
  gateway decoding, extractor service, demo mapping, localizer service config) against
  ``natnav eval acfr``'s (logged values, CSS points, its map, its config);
- live, shortened: ``natnav demo --dataset ... --clock scaled:4`` as processes over
  Zenoh (device time: hw_sim's adapter carries simulated time), against the offline
  localization in the demo's map over the same span.

Bounds (the issue's): RMS and peak within 15 % of offline, NEES within 2x. Measured
(docs/demo.md): in-process the two paths agree to the digit (same map, same features,
identical inputs); live at 4x, 7.2 vs 7.3 cm RMS over the whole run (scan stamps within
a few ms, the reorder window sized from the measured lateness).
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from datasets.acfr import load_run
from protocol.messages import Landmarks, Odometry
from protocol.paths import DATA_DIR
from protocol.vehicle import default_geometry
from services.demo.metrics import Score
from services.extractor.features import css_feature_fn, extract_run
from services.mapper.build import BuildParams
from services.mapper.store import Landmarks as MapLandmarks
from services.mapper.store import MapStore
from services.mapper.survey import map_from_runs
from tests import live_offline as lo

#: The issue's bounds: live within 15 % of offline on RMS and peak, NEES within 2x.
REL_TOL = 0.15
NEES_FACTOR = 2.0
#: Span of each run the live test drives, s of the logs (30 s of wall time at 4x): past
#: the first sharp turn of run 2 (about 70 s in), where the old demo map lost the track.
LIVE_SPAN_S = 120.0
#: Longest the live demo may take (startup 15-40 s per phase on a loaded machine), s.
LIVE_TIMEOUT_S = 400.0


def _close(live: Score, offline: Score) -> None:
    """The issue's bounds between a live and an offline score."""
    for name in ("rms_pos_m", "peak_pos_m"):
        a, b = getattr(live, name), getattr(offline, name)
        assert abs(a - b) <= REL_TOL * b, f"{name}: live {a:.4f} m, offline {b:.4f} m"
    assert offline.nees_mean / NEES_FACTOR <= live.nees_mean <= NEES_FACTOR * offline.nees_mean, \
        f"NEES: live {live.nees_mean:.2f}, offline {offline.nees_mean:.2f}"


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
    """``natnav eval acfr``'s map of ``run`` (CSS points at GPS reference poses)."""
    r = load_run(DATA_DIR, run)
    return map_from_runs([(r, extract_run(r, css_feature_fn()))], default_geometry(), BuildParams())


@pytest.mark.parametrize(("map_run", "run"), [(1, 2), (2, 1)])
def test_demo_pipeline_localises_like_the_eval(live_paths: dict[int, LivePath], map_run: int,
                                               run: int) -> None:
    """``natnav demo --dataset`` and ``natnav eval acfr``, each with its own map."""
    m = live_paths[map_run]
    demo_map = lo.demo_map(DATA_DIR, map_run, m.landmarks)
    eval_map = _eval_map(map_run)
    assert abs(len(demo_map) - len(eval_map)) <= 0.05 * len(eval_map), (len(demo_map), len(eval_map))
    r = live_paths[run]
    truth = lo.gps_truth(load_run(DATA_DIR, run), lo.BASE_NS)
    live = lo.score_track(lo.localize_live(DATA_DIR, run, r.odometry, r.landmarks,
                                           demo_map.to_view()), truth)
    offline = lo.score_track(lo.localize_offline(load_run(DATA_DIR, run), eval_map.to_view()),
                             truth)
    assert offline.status_s["lost"] == 0.0 and offline.rms_pos_m < 0.10, offline
    _close(live, offline)
    assert live.status_s["lost"] == 0.0, live.status_s


@pytest.fixture(scope="module")
def live_demo(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[dict[str, object], Path]]:
    """``natnav demo --dataset ... --map-run 1 --run 2 --clock scaled:4``, each run cut to
    its first LIVE_SPAN_S: the mapping run builds the map, the localization run tracks;
    every service a process over Zenoh, hw_sim 4 times faster than real time."""
    out = tmp_path_factory.mktemp("live-real")
    proc = subprocess.run(
        [sys.executable, "-m", "services.cli", "demo", "--dataset", str(DATA_DIR),
         "--map-run", "1", "--run", "2", "--clock", "scaled:4", "--duration", str(LIVE_SPAN_S),
         "--out", str(out), "--no-figures", "--json"],
        capture_output=True, text=True, timeout=LIVE_TIMEOUT_S, check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    yield json.loads(proc.stdout.strip().splitlines()[-1]), out / "map.sqlite"


def test_live_real_data_run_at_4x_equals_the_offline_one(live_demo: tuple[dict[str, object], Path]
                                                         ) -> None:
    """Within 15 % of ``natnav eval acfr`` in the same map (the demo's) on RMS and peak,
    NEES within 2x, over the same span of run 2."""
    result, map_path = live_demo
    with MapStore(map_path, readonly=True) as store:
        view = store.all().to_view()
    run = load_run(DATA_DIR, 2)
    until = int(LIVE_SPAN_S * 1e9)
    offline = lo.score_track(lo.localize_offline(run, view, until_ns=until),
                             lo.gps_truth(lo.truncate(run, until)))
    live = Score(**{k: result[k] for k in Score.__dataclass_fields__})  # type: ignore[arg-type]
    assert result["clock"] == "scaled:4"
    assert live.truth_samples >= 0.9 * offline.truth_samples, (live.truth_samples,
                                                                offline.truth_samples)
    _close(live, offline)
    assert live.status_s["lost"] == 0.0, live.status_s
