"""Map building: clustering, and a simulated mapping run (hw_sim + CSS extractor)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from hw_sim.scenario import load_scenario
from hw_sim.sim import Run, simulate
from protocol.pose2d import polar_to_world
from services.extractor.core import extract
from services.extractor.params import CssParams
from services.mapper.build import BuildParams, PosedScan, build_map, cluster

KIND = {"corner": 0, "point": 1}
#: A map landmark this close to a true corner counts as recovering it (m).
RECOVER_RADIUS_M = 0.25


@pytest.fixture(scope="module")
def mapping_run() -> Run:
    return simulate(load_scenario())


def posed_scans(run: Run) -> list[PosedScan]:
    out = []
    for k in range(len(run.scan_t_s)):
        pts = extract(run.ranges_m[k].astype(float), run.angles_rad, CssParams()).points
        out.append(PosedScan(
            int(run.scan_t_ns[k]), run.scan_pose[k],
            np.array([p.range_m for p in pts]), np.array([p.bearing_rad for p in pts]),
            np.array([KIND.get(p.kind, 2) for p in pts], dtype=np.int64)))
    return out


def test_to_world_by_hand() -> None:
    w = polar_to_world(np.array([1.0, 2.0, np.pi / 2]), np.array([2.0, 1.0]), np.array([0.0, np.pi / 2]))
    np.testing.assert_allclose(w, [[1.0, 4.0], [0.0, 2.0]], atol=1e-12)


def test_cluster_groups_sightings_and_keeps_frequent_ones() -> None:
    rng = np.random.default_rng(0)
    centres = np.array([[0.0, 0.0], [1.0, 0.0], [5.0, 5.0]])
    pts = np.vstack([c + rng.normal(0, 0.03, (n, 2)) for c, n in zip(centres, (10, 8, 2),
                                                                      strict=True)])
    labels = cluster(pts, 0.3)
    assert len(set(labels.tolist())) == 3
    scans = [PosedScan(i, np.zeros(3), np.array([np.hypot(*p)]), np.array([np.arctan2(p[1], p[0])]),
                       np.array([0])) for i, p in enumerate(pts)]
    lms = build_map(scans, BuildParams(cluster_radius_m=0.3, min_sightings=3))
    assert len(lms) == 2  # the twice-seen one is dropped
    np.testing.assert_allclose(lms.xy_m, centres[:2], atol=0.03)
    assert sorted(lms.sightings.tolist()) == [8, 10]
    assert np.all(lms.cov_m2[:, 0, 0] >= 0.02**2)
    assert lms.last_seen_ns.max() == 17


def test_simulated_mapping_run_recovers_true_corners(mapping_run: Run) -> None:
    lms = build_map(posed_scans(mapping_run), BuildParams())
    corners = lms.kind == KIND["corner"]
    d, _ = cKDTree(lms.xy_m[corners]).query(mapping_run.corners_xy)
    recovered = d <= RECOVER_RADIUS_M
    rms = float(np.sqrt(np.mean(d[recovered] ** 2)))
    assert recovered.sum() >= 60, recovered.sum()  # 81 at the time of writing
    assert rms <= 0.05, rms
    # and the map is mostly real: landmarks near some true corner or pole
    truth = np.vstack([mapping_run.corners_xy, mapping_run.poles_xy])
    d_map, _ = cKDTree(truth).query(lms.xy_m)
    assert np.mean(d_map <= 0.3) >= 0.9


def test_map_from_noisy_poses_is_worse(mapping_run: Run) -> None:
    """The recovery check can fail: 0.3 m pose noise breaks the 5 cm bound."""
    rng = np.random.default_rng(3)
    scans = [PosedScan(s.stamp_ns, s.pose + np.r_[rng.normal(0, 0.3, 2), 0.0], s.range_m,
                       s.bearing_rad, s.kind) for s in posed_scans(mapping_run)]
    lms = build_map(scans, BuildParams())
    d, _ = cKDTree(lms.xy_m).query(mapping_run.corners_xy)
    rec = d <= RECOVER_RADIUS_M
    assert rec.sum() < 60 or float(np.sqrt(np.mean(d[rec] ** 2))) > 0.05
