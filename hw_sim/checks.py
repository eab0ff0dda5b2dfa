"""Scenario sanity checks: no collision along the drive, enough landmarks in view.

Pure geometry on a scenario and its simulated run; used by the tests and handy when
writing a new scenario (``natnav sim --check --scenario FILE`` prints both figures).
"""

from __future__ import annotations

import math

import numpy as np

from hw_sim.raycast import cast_rays
from hw_sim.scenario import Scenario
from hw_sim.sim import Run, trajectory
from hw_sim.world import rectangle_corners

#: Body of the ute for the clearance check: length, width, rear overhang behind the rear axle, m.
BODY_LENGTH_M = 4.9
BODY_WIDTH_M = 1.9
REAR_OVERHANG_M = 0.9


def _point_poly_distance(p: np.ndarray, poly: np.ndarray) -> float:
    """Distance from point ``p`` (2,) to convex CCW polygon (K, 2); negative inside."""
    a = poly
    e = np.roll(poly, -1, axis=0) - a
    u = np.clip(np.einsum("ij,ij->i", p - a, e) / np.einsum("ij,ij->i", e, e), 0, 1)
    d = float(np.hypot(*(a + u[:, None] * e - p).T).min())
    inside = bool(np.all(e[:, 0] * (p[1] - a[:, 1]) - e[:, 1] * (p[0] - a[:, 0]) > 0))
    return -d if inside else d


def _poly_distance(p: np.ndarray, q: np.ndarray) -> float:
    """Corner-based distance between two convex polygons (negative when they overlap)."""
    return min(min(_point_poly_distance(v, q) for v in p), min(_point_poly_distance(v, p) for v in q))


def min_clearance_m(scenario: Scenario, t_s: np.ndarray) -> float:
    """Smallest distance from the vehicle body to a parked car, pole or tree at times ``t_s``, m.

    Negative means the drive goes through an object (a broken scenario).
    """
    rear = trajectory(scenario).rear_at(t_s)
    cars = scenario.active_world.car_corners()
    centres = cars.mean(axis=1) if len(cars) else np.zeros((0, 2))
    discs = np.vstack([scenario.active_world.poles, scenario.active_world.trees]).reshape(-1, 3)
    near_m = BODY_LENGTH_M + 6.0  # objects farther than this cannot be the closest
    best = math.inf
    for x, y, phi in rear:
        off = 0.5 * BODY_LENGTH_M - REAR_OVERHANG_M
        cx, cy = x + off * math.cos(phi), y + off * math.sin(phi)
        body = rectangle_corners(cx, cy, phi, BODY_LENGTH_M, BODY_WIDTH_M)
        for k in np.flatnonzero(np.hypot(centres[:, 0] - cx, centres[:, 1] - cy) < near_m):
            best = min(best, _poly_distance(body, cars[k]))
        for px, py, r in discs[np.hypot(discs[:, 0] - cx, discs[:, 1] - cy) < near_m]:
            best = min(best, _point_poly_distance(np.array([px, py]), body) - r)
    return best


def visible_corners(scenario: Scenario, run: Run, max_range_m: float = 30.0) -> np.ndarray:
    """(K,) number of parked-car corners in line of sight of each scan, within
    ``max_range_m`` and the laser's field of view (static world only)."""
    return _visible(scenario, run.scan_pose, run.corners_xy, max_range_m)


def visible_landmarks(scenario: Scenario, laser_pose: np.ndarray, max_range_m: float = 30.0
                      ) -> np.ndarray:
    """(N,) number of landmarks (car corners, pole and tree centres) in line of sight from
    each of the (N, 3) laser poses, within ``max_range_m`` and the laser's field of view
    (the scenario's active world, static objects only; a pole counts when the ray to its
    centre reaches its surface)."""
    w = scenario.active_world
    corners = _visible(scenario, laser_pose, w.corners_xy(), max_range_m)
    discs = np.vstack([w.poles, w.trees]).reshape(-1, 3)
    return corners + _visible(scenario, laser_pose, discs[:, :2], max_range_m,
                              slack_m=discs[:, 2] + 0.05)


def _visible(scenario: Scenario, laser_pose: np.ndarray, points_xy: np.ndarray,
             max_range_m: float, slack_m: np.ndarray | float = 0.05) -> np.ndarray:
    geo = scenario.active_world.static_geometry
    lo = np.radians(scenario.laser.angle_min_deg)
    hi = lo + np.radians(scenario.laser.angle_increment_deg * (scenario.laser.beams - 1))
    slack = np.broadcast_to(np.asarray(slack_m, dtype=float), (len(points_xy),))
    out = np.zeros(len(laser_pose), dtype=np.int64)
    if not len(points_xy):
        return out
    for k, (x, y, phi) in enumerate(np.asarray(laser_pose, dtype=float)):
        d = points_xy - [x, y]
        r = np.hypot(d[:, 0], d[:, 1])
        b = np.angle(np.exp(1j * (np.arctan2(d[:, 1], d[:, 0]) - phi)))
        idx = np.flatnonzero((r < max_range_m) & (b >= lo - 1e-9) & (b <= hi + 1e-9))
        if len(idx):
            rr, _ = cast_rays(np.array([x, y]), b[idx] + phi, geo.segments, geo.circles, 50.0)
            out[k] = int((rr >= r[idx] - slack[idx]).sum())
    return out
