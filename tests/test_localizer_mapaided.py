"""The map-aided backend (services/localizer/mapaided.py): the paper's update on a first
sighting, honest covariance when the map's landmarks are off and the vehicle stands
still, decorrelation with travel, existence, and provisional landmarks past the edge."""

from __future__ import annotations

import math

import numpy as np
import pytest

from protocol.vehicle import default_geometry
from services.localizer.ekf import gate_threshold, observe_many
from services.localizer.filters import MapFilter, MatchParams
from services.localizer.mapaided import MapAidedFilter, MapAidedParams
from services.localizer.mapview import MapIndex, MapView
from services.localizer.model import ProcessNoise

GEOM = default_geometry()
MATCH = MatchParams(gate=gate_threshold(0.99))
R1 = np.diag([0.03**2, math.radians(0.5) ** 2])
P0 = np.diag([0.01**2, 0.01**2, math.radians(0.5) ** 2])
#: Landmarks around the origin (true positions), 4-15 m away.
TRUE_XY = np.array([[6.0, 3.0], [8.0, -4.0], [12.0, 1.0], [5.0, 9.0], [-4.0, 7.0],
                    [10.0, 10.0], [14.0, -6.0], [-6.0, -5.0]])
MAP_STD_M = 0.08


def scan(x: np.ndarray, xy: np.ndarray, rng: np.random.Generator | None = None,
         ) -> tuple[np.ndarray, np.ndarray]:
    """Observations ``z (M, 2)`` and ``R (M, 2, 2)`` of landmarks ``xy`` from pose x."""
    z, _ = observe_many(x, xy)
    if rng is not None:
        z = z + rng.normal(size=z.shape) * np.sqrt(np.diag(R1))
    return z, np.broadcast_to(R1, (len(z), 2, 2)).copy()


def view(xy: np.ndarray, std_m: float = MAP_STD_M, **kw: np.ndarray) -> MapView:
    return MapView.from_arrays(xy, np.broadcast_to(np.eye(2) * std_m**2, (len(xy), 2, 2)),
                               **kw)  # type: ignore[arg-type]


def test_first_sighting_is_the_papers_update() -> None:
    idx = MapIndex(view(TRUE_XY + 0.05))
    x0 = np.array([0.02, -0.01, 0.01])
    z, R = scan(np.zeros(3), TRUE_XY)
    a, b = MapFilter(x0, P0), MapAidedFilter(x0, P0)
    ca, cb = a.correct(0, z, R, idx, MATCH), b.correct(0, z, R, idx, MATCH)
    assert ca.matched == cb.matched == len(TRUE_XY) and cb.matched_ids == ca.matched_ids
    # the paper's filter updates landmark by landmark, this one jointly: the same
    # estimate up to the linearisation points (measured 1e-5 m, 1e-8 m^2)
    np.testing.assert_allclose(b.pose, a.pose, atol=5e-5)
    np.testing.assert_allclose(b.cov, a.cov, atol=1e-7)
    assert b.n_map_active == len(TRUE_XY)


def standstill_nees(backend: type, trials: int, scans: int) -> float:
    """Mean position NEES after ``scans`` scans standing still, each trial with map
    landmarks off by N(0, MAP_STD_M^2) per axis."""
    rng = np.random.default_rng(7)
    out = []
    for _ in range(trials):
        x0 = rng.normal(size=3) * np.sqrt(np.diag(P0))
        idx = MapIndex(view(TRUE_XY + rng.normal(size=TRUE_XY.shape) * MAP_STD_M))
        f = backend(x0, P0)
        for k in range(scans):
            f.predict(0.0, 0.0, 0.2, GEOM, ProcessNoise().q(0.0, 0.2))
            z, R = scan(np.zeros(3), TRUE_XY, rng)
            f.correct(k, z, R, idx, MATCH)
        e = f.pose[:2]
        out.append(float(e @ np.linalg.solve(f.cov[:2, :2], e)))
    return float(np.mean(out))


def test_standing_still_repeated_sightings_are_not_new_evidence() -> None:
    aided = standstill_nees(MapAidedFilter, trials=40, scans=50)
    paper = standstill_nees(MapFilter, trials=40, scans=50)
    # 2 dof: an honest filter's mean NEES is 2 (40 trials: 95 % band ~1.4-2.7);
    # measured when written: map-aided 1.9, the paper's filter 38
    assert 1.0 <= aided <= 3.5, aided
    assert paper > 10.0, paper


def test_map_landmarks_decorrelate_with_travel_and_leave_the_state() -> None:
    f = MapAidedFilter(np.zeros(3), P0, MapAidedParams(map_decorrelation_m=5.0))
    idx = MapIndex(view(TRUE_XY))
    z, R = scan(np.zeros(3), TRUE_XY)
    f.correct(0, z, R, idx, MATCH)
    assert f.n_map_active == len(TRUE_XY)
    P_after = f.P.copy()
    # standing: no relaxation at all
    f.predict(0.0, 0.0, 10.0, GEOM, np.zeros((2, 2)))
    f._relax()
    np.testing.assert_array_equal(f.P[3:, 3:], P_after[3:, 3:])
    # 5 m: correlation e^-1 with the last sighting, the prior's share 1 - e^-2 back
    f.predict(1.0, 0.0, 5.0, GEOM, np.zeros((2, 2)))
    f._relax()
    assert f.n_map_active == len(TRUE_XY)
    rho = math.exp(-1.0)
    np.testing.assert_allclose(f.P[3:5, 3:5], rho**2 * P_after[3:5, 3:5]
                               + (1 - rho**2) * np.eye(2) * MAP_STD_M**2, atol=1e-12)
    # 5 m * ln(1 / 0.05) = 15 m in all: they are the map again
    f.predict(1.0, 0.0, 11.0, GEOM, np.zeros((2, 2)))
    f._relax()
    assert f.n_map_active == 0 and f.x.shape == (3,)


def test_unlikely_landmarks_are_not_used() -> None:
    prob = np.ones(len(TRUE_XY))
    prob[:3] = 0.1
    idx = MapIndex(view(TRUE_XY, exist_prob=prob))
    z, R = scan(np.zeros(3), TRUE_XY)
    f = MapAidedFilter(np.zeros(3), P0, MapAidedParams(min_exist_prob=0.3, extend_map=False))
    c = f.correct(0, z, R, idx, MATCH)
    assert c.matched == len(TRUE_XY) - 3 and not set(c.matched_ids) & {0, 1, 2}


def test_corners_get_the_scaled_prior() -> None:
    kind = np.array([0, 1] * 4)  # corner, point
    idx = MapIndex(view(TRUE_XY, kind=kind))
    z, R = scan(np.zeros(3), TRUE_XY)
    f = MapAidedFilter(np.zeros(3), P0, MapAidedParams(corner_cov_scale=4.0))
    f.correct(0, z, R, idx, MATCH)
    priors = {r.kind: r.C for r in f._refs}
    assert len(f._refs) == len(TRUE_XY) and set(priors) == {0, 1}
    np.testing.assert_allclose(priors[0], 4.0 * priors[1])
    np.testing.assert_allclose(priors[1], np.eye(2) * MAP_STD_M**2)


def test_past_the_maps_edge_it_makes_provisional_landmarks() -> None:
    mapped, beyond = TRUE_XY[:4], np.array([[3.0, -8.0], [9.0, -9.0], [-3.0, -9.0]])
    idx = MapIndex(view(mapped))
    f = MapAidedFilter(np.zeros(3), P0)
    rng = np.random.default_rng(3)
    for k in range(6):
        z, R = scan(np.zeros(3), np.concatenate([mapped, beyond]), rng)
        c = f.correct(k * 200_000_000, z, R, idx, MATCH)
    assert f.n_provisional == len(beyond) and f.n_map_active == len(mapped)
    assert c.matched == len(mapped) + len(beyond)
    pv, sightings, passes = f.provisional()
    assert len(pv) == 3 and np.all(sightings >= 2) and np.all(passes == 1)
    err = np.min(np.hypot(*(pv.xy_m[:, None, :] - beyond[None]).transpose(2, 0, 1)), axis=1)
    assert err.max() < 0.1
    # a new pass: away more than 10 m and back
    f.predict(1.0, 0.0, 12.0, GEOM, np.zeros((2, 2)))
    f.reset(np.zeros(3), P0)
    z, R = scan(np.zeros(3), beyond, rng)
    f.correct(10 * 200_000_000, z, R, idx, MATCH)
    assert np.all(f.provisional()[2] == 2)
    # no provisional landmark next to a map landmark (it is that one, seen badly)
    g = MapAidedFilter(np.zeros(3), P0)
    off = mapped + np.array([0.6, 0.0])  # outside every gate, inside 1 m of the map
    for k in range(6):
        z, R = scan(np.zeros(3), off, rng)
        g.correct(k * 200_000_000, z, R, MapIndex(view(mapped, std_m=0.01)), MATCH)
    assert g.n_provisional == 0


def test_extend_map_off_adds_nothing() -> None:
    f = MapAidedFilter(np.zeros(3), P0, MapAidedParams(extend_map=False))
    for k in range(6):
        z, R = scan(np.zeros(3), TRUE_XY)
        f.correct(k * 200_000_000, z, R, MapIndex(MapView.empty()), MATCH)
    assert f.n_landmarks == 0


@pytest.mark.parametrize("backend", ["map", "map_aided"])
def test_the_config_picks_the_backend(backend: str) -> None:
    from services.localizer.core import Localizer, LocalizerConfig

    loc = Localizer(LocalizerConfig(map_aided=MapAidedParams(backend=backend)))
    assert isinstance(loc.filter, MapFilter if backend == "map" else MapAidedFilter)


def test_matching_its_own_landmarks_is_no_evidence_either_way() -> None:
    """Standing, one map landmark and three things the map does not have: the map-aided
    filter makes provisional landmarks of the three and matches them; the status judges
    only what met the map (1 of 1 here: tracking). The paper's filter, with the same
    scans, counts the three as misses (1 of 4: lost by match ratio)."""
    from services.localizer.core import LandmarksInput, Localizer, LocalizerConfig, OdometryInput

    mapped = TRUE_XY[:1]
    junk = np.array([[5.0, -9.0], [-8.0, 12.0], [7.0, 9.0]])
    ms = 1_000_000
    for backend in ("map_aided", "map"):
        loc = Localizer(LocalizerConfig(reorder_window_s=0.0, lost_after_s=100.0,
                                        map_aided=MapAidedParams(backend=backend)),
                        map_view=view(mapped))
        loc.handle(0, "odometry", OdometryInput(0, 0.0, 0.0))
        for k in range(1, 80):
            loc.handle(0, "odometry", OdometryInput(200 * k * ms - 10 * ms, 0.0, 0.0))
            z, _ = scan(np.zeros(3), np.concatenate([mapped, junk]))
            e = loc.handle(0, "landmarks", LandmarksInput(200 * k * ms, z[:, 0], z[:, 1]))[-1]
        if backend == "map_aided":
            assert isinstance(loc.filter, MapAidedFilter) and loc.filter.n_provisional == 3
            assert e.matched == 4 and e.status == "tracking"
        else:
            assert e.matched == 1 and (e.status, e.status_reason) == ("lost", "match_ratio")
