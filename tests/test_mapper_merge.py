"""Maps from several runs: alignment, covariance fusion, in-view / seen counts, existence.

A synthetic car park: poles that stay, a car corner that leaves after run 1, one that
arrives before run 2, and a corner behind a wall; each run is "GPS-located" with its own
constant bias (RTK offset), observations carry range/bearing noise.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from protocol.pose2d import to_local
from services.mapper.build import BuildParams, PosedScan
from services.mapper.existence import ExistParams, exist_over_runs, run_counts, view_and_seen
from services.mapper.merge import (
    MapState,
    align,
    fuse,
    load_state,
    map_from_posed_runs,
    merge_run,
    save_state,
    scans_from_bytes,
    scans_to_bytes,
)
from services.mapper.store import HistoryRow, Landmarks, MapStore

STAY = np.array([[x, y] for x in (-12.0, -4.0, 4.0, 12.0) for y in (-9.0, 9.0)])
LEAVES = np.array([[0.0, 4.0]])  # a car corner of run 1 only
ARRIVES = np.array([[0.0, -4.0]])  # a car corner of run 2 only
BUILD = BuildParams(cluster_radius_m=0.6, min_sightings=3, cov_of_mean=False)
RANGE_STD_M = 0.03
BEARING_STD_RAD = math.radians(0.5)


def drive(world: np.ndarray, bias_m: np.ndarray, seed: int, loops: int = 3,
          detect: float = 0.6) -> list[PosedScan]:
    """Scans of loops around a 26 m x 14 m rectangle at 5 Hz, 3 m/s; poses biased."""
    rng = np.random.default_rng(seed)
    corners = np.array([[-13.0, -7.0], [13.0, -7.0], [13.0, 7.0], [-13.0, 7.0], [-13.0, -7.0]])
    path = []
    for a, b in zip(corners[:-1], corners[1:], strict=True):
        n = int(np.hypot(*(b - a)) / 0.6)
        path += [a + (b - a) * k / n for k in range(n)]
    scans = []
    t = 0
    for _ in range(loops):
        for k, p in enumerate(path):
            nxt = path[(k + 1) % len(path)]
            phi = math.atan2(nxt[1] - p[1], nxt[0] - p[0])
            pose = np.array([p[0], p[1], phi])
            loc = to_local(pose, world)
            r = np.hypot(loc[:, 0], loc[:, 1])
            b = np.arctan2(loc[:, 1], loc[:, 0])
            vis = (r < 15.0) & (np.abs(b) < math.radians(80)) & (rng.random(len(r)) < detect)
            r = r[vis] + rng.normal(0.0, RANGE_STD_M, vis.sum())
            b = b[vis] + rng.normal(0.0, BEARING_STD_RAD, vis.sum())
            rep = pose.copy()
            rep[:2] += bias_m
            scans.append(PosedScan(t, rep, r, b, np.ones(len(r), dtype=np.int64)))
            t += 200_000_000
        t += 30_000_000_000  # a break between loops: each loop is its own pass
    return scans


@pytest.fixture(scope="module")
def two_runs() -> tuple[list[PosedScan], list[PosedScan], np.ndarray, np.ndarray]:
    b1, b2 = np.array([0.0, 0.0]), np.array([0.12, -0.08])
    run1 = drive(np.vstack([STAY, LEAVES]), b1, seed=1)
    run2 = drive(np.vstack([STAY, ARRIVES]), b2, seed=2)
    return run1, run2, b1, b2


def nearest(lms: Landmarks, xy: np.ndarray) -> int:
    return int(np.argmin(np.hypot(*(lms.xy_m - xy).T)))


def test_align_recovers_a_runs_gps_offset(two_runs: tuple) -> None:
    run1, run2, b1, b2 = two_runs
    one = map_from_posed_runs([run1], BUILD)
    other = map_from_posed_runs([run2], BUILD)
    off = align(one, other)
    assert off.aligned and off.pairs >= 6
    err = off.offset_m - (b1 - b2)
    std = np.sqrt(np.diag(off.cov_m2))
    # measured: error 2-6 mm, std 4 mm; within 3 std and 2 cm
    assert np.all(np.abs(err) <= np.maximum(3 * std, 0.004)) and np.hypot(*err) < 0.02
    # too few pairs: not aligned, offset 0 and a large covariance
    few = align(one.take(np.arange(2)), other)
    assert not few.aligned and np.allclose(few.offset_m, 0.0) and few.cov_m2[0, 0] >= 1.0


def test_two_runs_give_a_better_map_than_one(two_runs: tuple) -> None:
    run1, run2, _, b2 = two_runs
    one = map_from_posed_runs([run1], BUILD)
    pooled_offset = map_from_posed_runs([run2], BUILD)
    two = map_from_posed_runs([run1, run2], BUILD)
    e_one = [np.hypot(*(one.xy_m[nearest(one, p)] - p)) for p in STAY]
    e_two = [np.hypot(*(two.xy_m[nearest(two, p)] - p)) for p in STAY]
    e_run2 = [np.hypot(*(pooled_offset.xy_m[nearest(pooled_offset, p)] - p)) for p in STAY]
    # run 2 alone is off by its GPS bias (14 cm); aligned to run 1, fused: better than run 1
    assert np.mean(e_run2) > 0.1
    assert np.sqrt(np.mean(np.square(e_two))) < np.sqrt(np.mean(np.square(e_one)))
    # no landmark is doubled by the offset: one per staying pole
    for p in STAY:
        assert np.sum(np.hypot(*(two.xy_m - p).T) < 1.0) == 1
    k = nearest(two, STAY[0])
    assert two.runs[k] == 2 and two.sightings[k] == (one.sightings[nearest(one, STAY[0])]
                                                    + pooled_offset.sightings[
                                                        nearest(pooled_offset, STAY[0])])
    # fused covariance: the spread of the pooled sightings, not a covariance of the mean:
    # between the two runs' spreads plus their disagreement, never below the smaller one
    c1 = one.cov_m2[nearest(one, STAY[0])]
    c2r = pooled_offset.cov_m2[nearest(pooled_offset, STAY[0])]
    c2 = two.cov_m2[k]
    off = align(one, pooled_offset)
    t1, t2 = np.trace(c1), np.trace(c2r) + np.trace(off.cov_m2)  # run 2's + its frame's
    gap = one.xy_m[nearest(one, STAY[0])] - (pooled_offset.xy_m[nearest(pooled_offset, STAY[0])]
                                              + off.offset_m)
    # w1 w2 |gap|^2 <= |gap|^2 / 4: the disagreement term of the mixture
    assert min(t1, t2) <= np.trace(c2) <= max(t1, t2) + float(gap @ gap) / 4 + 1e-12


def test_existence_follows_what_stays_leaves_and_arrives(two_runs: tuple) -> None:
    run1, run2, _, _ = two_runs
    state = MapState()
    merge_run(state, run1, "run 1", "gps", BUILD)
    lms = state.landmarks
    leaves = nearest(lms, LEAVES[0])
    assert lms.exist_prob[leaves] > 0.9 and lms.passes_seen[leaves] == 3
    merge_run(state, run2, "run 2", "gps", BUILD)
    lms = state.landmarks
    stay = [nearest(lms, p) for p in STAY]
    assert np.all(lms.exist_prob[stay] > 0.95)
    assert np.all(lms.passes_in_view[stay] >= 4)
    # in view on run 2's three passes, never seen: the corner that left falls
    k = nearest(lms, LEAVES[0])
    assert np.hypot(*(lms.xy_m[k] - LEAVES[0])) < 0.2
    assert lms.exist_prob[k] < 0.2 and lms.passes_in_view[k] == 6 and lms.passes_seen[k] == 3
    # the one that arrived: judged on run 1's passes too (not there), then seen on run 2's
    k = nearest(lms, ARRIVES[0])
    assert lms.exist_prob[k] > 0.9 and lms.passes_in_view[k] == 6 and lms.passes_seen[k] == 3
    assert lms.in_view[k] > lms.seen[k] > 0


def test_a_hidden_landmark_is_not_in_view() -> None:
    pose = np.array([0.0, 0.0, 0.0])
    bearings = np.radians(np.arange(-90.0, 90.5, 0.5))
    ranges = np.full(len(bearings), np.nan)
    ranges[np.abs(bearings) < math.radians(3)] = 4.0  # something 4 m ahead
    scans = [PosedScan(k * 200_000_000, pose, np.zeros(0), np.zeros(0), np.zeros(0, np.int64),
                       ranges, bearings) for k in range(5)]
    xy = np.array([[8.0, 0.0], [8.0, 3.0], [30.0, 0.0]])  # behind it, beside it, too far
    vis = view_and_seen(scans, xy)
    assert vis.view[:, 0].sum() == 0 and vis.view[:, 1].all() and vis.view[:, 2].sum() == 0
    assert not vis.seen.any() and np.all(vis.detect[:, 1] > 0) and np.all(vis.detect[:, 0] == 0)
    # one pass of 5 scans in view without a sighting: evidence against existence
    c = run_counts(vis, np.array([s.stamp_ns for s in scans]))
    assert c.passes_in_view.tolist() == [0, 1, 0] and c.llr[1] < 0 and c.llr[0] == 0


def test_a_corner_is_in_view_only_from_the_sides_it_was_seen_from() -> None:
    corner = np.array([[0.0, 0.0]])
    south = [PosedScan(k * 200_000_000, np.array([0.0, -6.0, math.pi / 2]), np.array([6.0]),
                       np.array([0.0]), np.array([0])) for k in range(5)]
    north = [PosedScan(10**10 + k * 200_000_000, np.array([0.0, 6.0, -math.pi / 2]),
                       np.zeros(0), np.zeros(0), np.zeros(0, np.int64)) for k in range(5)]
    vis = view_and_seen(south + north, corner)
    assert vis.seen[:5, 0].all() and not vis.view[5:, 0].any()  # the far side: no evidence
    c = run_counts(vis, np.array([s.stamp_ns for s in south + north]))
    assert c.passes_in_view[0] == 1 and c.passes_seen[0] == 1 and c.llr[0] > 0
    # from the south again without a sighting: that is a miss
    again = [PosedScan(2 * 10**10 + k * 200_000_000, np.array([0.5, -6.0, math.pi / 2]),
                       np.zeros(0), np.zeros(0), np.zeros(0, np.int64)) for k in range(5)]
    vis2 = view_and_seen(again, corner, seen_dirs=vis.seen_dirs)
    assert vis2.view.all() and not vis2.seen.any()
    # nothing known of its sides (an older map): every side counts
    assert view_and_seen(north, corner).view.all()


def test_existence_over_runs() -> None:
    p = ExistParams()
    seen = math.log(p.max_detect / p.false_alarm)
    missed = math.log((1 - p.max_detect) / (1 - p.false_alarm))
    assert exist_over_runs([], p) == p.prior
    assert exist_over_runs([seen], p) > 0.9
    assert exist_over_runs([seen, missed, missed], p) < 0.5  # one missed pass per run
    assert exist_over_runs([seen, 2 * missed, 2 * missed], p) < 0.05  # two
    # evidence of one run: order within a run does not matter, across runs it does
    assert exist_over_runs([seen + missed], p) == pytest.approx(exist_over_runs([missed + seen]))
    assert exist_over_runs([missed, seen], p) > exist_over_runs([seen, missed], p)


def test_fuse_is_the_spread_of_the_pooled_sightings() -> None:
    def row(xy: list[float], std: float, run: int, sightings: int = 10) -> HistoryRow:
        return HistoryRow(1, run, 0, np.array(xy), np.eye(2) * std**2, sightings, 0, sightings,
                          1, 1, 0.0)

    # sighting-weighted mean, mixture covariance: 30 sightings at 0 (10 cm), 10 at 2 cm (2 cm)
    mean, cov = fuse([row([0.0, 0.0], 0.10, 1, 30), row([0.02, 0.0], 0.02, 2, 10)])
    assert mean[0] == pytest.approx(0.005) and mean[1] == pytest.approx(0.0)
    assert cov[0, 0] == pytest.approx(0.75 * (0.10**2 + 0.005**2) + 0.25 * (0.02**2 + 0.015**2))
    assert cov[1, 1] == pytest.approx(0.75 * 0.10**2 + 0.25 * 0.02**2)
    # the same as the spread of the pooled sightings themselves (population covariance)
    rng = np.random.default_rng(3)
    a, b = rng.normal(0, 0.05, (40, 2)), rng.normal([0.1, 0.0], 0.03, (20, 2))
    rows = [HistoryRow(1, k + 1, 0, g.mean(0), np.cov(g.T, bias=True), len(g), 0, len(g), 1, 1,
                       0.0) for k, g in enumerate((a, b))]
    mean, cov = fuse(rows)
    pooled = np.vstack([a, b])
    assert np.allclose(mean, pooled.mean(0)) and np.allclose(cov, np.cov(pooled.T, bias=True))
    # two runs that agree claim no more precision than one: not a covariance of the mean
    _, cov_same = fuse([row([0.0, 0.0], 0.05, 1), row([0.0, 0.0], 0.05, 2)])
    assert cov_same[0, 0] == pytest.approx(0.05**2)
    _, cov_far = fuse([row([0.0, 0.0], 0.05, 1), row([1.0, 0.0], 0.05, 2)])
    assert cov_far[0, 0] == pytest.approx(0.05**2 + 0.5**2)  # 1 m apart: honest
    with pytest.raises(ValueError):
        fuse([HistoryRow(1, 1, 0, np.zeros(2), np.eye(2), 0, 5, 0, 1, 0, -1.0)])


def test_merge_through_the_store_equals_in_memory(two_runs: tuple, tmp_path: Path) -> None:
    run1, run2, _, _ = two_runs
    path = tmp_path / "m.sqlite"
    with MapStore(path) as store:
        state = load_state(store)
        merge_run(state, run1, "run 1", "gps", BUILD)
        assert save_state(store, state) == 1
    with MapStore(path) as store:
        state = load_state(store)
        assert len(state.scans[1]) == len(run1)
        merge_run(state, run2, "run 2", "gps", BUILD)
        assert save_state(store, state) == 2
        got = store.all()
        runs = store.runs()
        hist = store.history()
    want = map_from_posed_runs([run1, run2], BUILD)
    assert len(got) == len(want)
    np.testing.assert_allclose(got.xy_m, want.xy_m, atol=1e-9)
    np.testing.assert_allclose(got.exist_prob, want.exist_prob, atol=1e-9)
    assert [r.run_id for r in runs] == [1, 2] and [r.added_version for r in runs] == [1, 2]
    assert runs[1].matched >= len(STAY) and np.hypot(*runs[1].offset_m) > 0.1
    assert {h.run_id for h in hist} == {1, 2}
    assert np.all(got.created_version >= 1) and got.updated_version.max() == 2


def test_scans_blob_round_trip() -> None:
    bearings = np.radians(np.arange(-90.0, 90.5, 0.5))
    scans = [PosedScan(k, np.array([k, 1.0, 0.1]), np.array([1.0, 2.0]), np.array([0.1, 0.2]),
                       np.array([0, 1]), np.full(len(bearings), 5.0), bearings)
             for k in range(3)]
    back = scans_from_bytes(scans_to_bytes(scans))
    assert len(back) == 3 and back[2].stamp_ns == 2
    np.testing.assert_allclose(back[1].pose, scans[1].pose)
    np.testing.assert_allclose(back[1].range_m, scans[1].range_m)
    assert back[0].view_range_m is not None and back[0].view_bearing_rad is not None
    np.testing.assert_allclose(back[0].view_range_m, 5.0, rtol=1e-3)
