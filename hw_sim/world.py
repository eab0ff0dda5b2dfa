"""The 2-D world: parked cars, poles, trees, walls, kerbs and moving disturbances.

Pure data and geometry (no I/O). A :class:`World` is built from a scenario
(:mod:`hw_sim.scenario`) and gives, for any simulated time, the :class:`Geometry`
the laser casts against. World frame: x east, y north, metres.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def rectangle_corners(
    x_m: float, y_m: float, heading_rad: float, length_m: float, width_m: float
) -> np.ndarray:
    """(4, 2) corners of a rectangle centred at (x, y), long axis along ``heading``, CCW."""
    c, s = np.cos(heading_rad), np.sin(heading_rad)
    hl, hw = 0.5 * length_m, 0.5 * width_m
    local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
    rot = np.array([[c, -s], [s, c]])
    return local @ rot.T + np.array([x_m, y_m])


def polygon_edges(corners: np.ndarray) -> np.ndarray:
    """(K, 4) edges ``[x1, y1, x2, y2]`` of a closed polygon given by (K, 2) corners."""
    return np.hstack([corners, np.roll(corners, -1, axis=0)])


@dataclass(frozen=True)
class Mover:
    """A moving disturbance along a polyline at constant speed.

    Attributes:
        kind: ``"person"`` (a disc) or ``"car"`` (a rectangle along its direction).
        path_xy: (W, 2) waypoints, m, W >= 2.
        speed_mps: speed along the path, m/s.
        start_s: simulated time at which it is at the first waypoint, s.
        loop: when True it restarts at the first waypoint after the last; otherwise
            it is absent before ``start_s`` and after reaching the end.
        radius_m: disc radius of a person, m.
        length_m, width_m: size of a car, m.
    """

    kind: str
    path_xy: np.ndarray
    speed_mps: float
    start_s: float = 0.0
    loop: bool = False
    radius_m: float = 0.3
    length_m: float = 4.5
    width_m: float = 1.8

    def pose_at(self, t_s: float) -> tuple[float, float, float] | None:
        """``(x_m, y_m, heading_rad)`` at ``t_s``, or None when not in the world."""
        legs = np.diff(self.path_xy, axis=0)
        leg_len = np.hypot(legs[:, 0], legs[:, 1])
        total = float(leg_len.sum())
        s = (t_s - self.start_s) * self.speed_mps
        if total <= 0.0 or s < 0.0:
            return None
        if s > total:
            if not self.loop:
                return None
            s = s % total
        cum = np.concatenate([[0.0], np.cumsum(leg_len)])
        k = min(int(np.searchsorted(cum, s, side="right")) - 1, len(legs) - 1)
        frac = (s - cum[k]) / leg_len[k] if leg_len[k] > 0 else 0.0
        p = self.path_xy[k] + frac * legs[k]
        return float(p[0]), float(p[1]), float(np.arctan2(legs[k, 1], legs[k, 0]))


@dataclass(frozen=True)
class Geometry:
    """What the laser can hit at one instant.

    Attributes:
        segments: (S, 4) ``[x1, y1, x2, y2]``, m.
        one_sided: (S,) bool, True for edges of closed CCW polygons (cars).
        segment_reflective: (S,) bool, retro-reflective (high intensity) surfaces.
        circles: (C, 3) ``[cx, cy, r]``, m.
        circle_reflective: (C,) bool.
    """

    segments: np.ndarray
    one_sided: np.ndarray
    segment_reflective: np.ndarray
    circles: np.ndarray
    circle_reflective: np.ndarray

    def reflective(self, hit: np.ndarray) -> np.ndarray:
        """(N,) bool: whether each hit index of :func:`hw_sim.raycast.cast_rays` is reflective."""
        table = np.concatenate([self.segment_reflective, self.circle_reflective, [False]])
        return table[np.where(hit < 0, len(table) - 1, hit)]


@dataclass(frozen=True)
class World:
    """Static objects plus moving disturbances.

    Attributes:
        cars: (Nc, 5) parked cars ``[x_m, y_m, heading_rad, length_m, width_m]``.
        poles: (Np, 3) ``[x_m, y_m, radius_m]``; ``pole_reflective`` (Np,) bool.
        trees: (Nt, 3) ``[x_m, y_m, radius_m]`` trunks.
        lines: (Nl, 4) walls and kerbs ``[x1, y1, x2, y2]``, two-sided.
        movers: moving people and cars.
        empty_bays: (Ne, 7) empty slots of the car rows ``[x_m, y_m, heading_rad,
            length_m, width_m, jitter_m, jitter_rad]`` (where a car may arrive).
    """

    cars: np.ndarray = field(default_factory=lambda: np.zeros((0, 5)))
    poles: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    pole_reflective: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    trees: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    lines: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    movers: tuple[Mover, ...] = ()
    empty_bays: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))

    def car_corners(self) -> np.ndarray:
        """(Nc, 4, 2) corners of every parked car, CCW, m."""
        if not len(self.cars):
            return np.zeros((0, 4, 2))
        return np.stack([rectangle_corners(*c) for c in self.cars])

    def corners_xy(self) -> np.ndarray:
        """(4 Nc, 2) true corner positions of all parked cars (the localizer's landmarks), m."""
        return self.car_corners().reshape(-1, 2)

    def point_landmarks_xy(self) -> np.ndarray:
        """(Np + Nt, 2) true centres of poles and trees, m."""
        return np.vstack([self.poles[:, :2], self.trees[:, :2]]).reshape(-1, 2)

    def _static(self) -> Geometry:
        corners = self.car_corners()
        car_edges = [polygon_edges(c) for c in corners]
        segs = np.vstack([*car_edges, self.lines]) if car_edges else self.lines.reshape(-1, 4)
        n_car = 4 * len(corners)
        one_sided = np.zeros(len(segs), dtype=bool)
        one_sided[:n_car] = True
        circles = np.vstack([self.poles, self.trees]).reshape(-1, 3)
        circ_refl = np.concatenate([self.pole_reflective, np.zeros(len(self.trees), bool)])
        return Geometry(segs, one_sided, np.zeros(len(segs), bool), circles, circ_refl)

    def geometry_at(self, t_s: float) -> Geometry:
        """The static geometry plus every mover present at ``t_s``."""
        base = self.static_geometry
        if not self.movers:
            return base
        segs = [base.segments]
        circles = [base.circles]
        n_new_seg = 0
        n_new_circ = 0
        for m in self.movers:
            pose = m.pose_at(t_s)
            if pose is None:
                continue
            if m.kind == "person":
                circles.append(np.array([[pose[0], pose[1], m.radius_m]]))
                n_new_circ += 1
            else:
                segs.append(polygon_edges(rectangle_corners(*pose, m.length_m, m.width_m)))
                n_new_seg += 4
        return Geometry(
            np.vstack(segs),
            np.concatenate([base.one_sided, np.ones(n_new_seg, bool)]),
            np.concatenate([base.segment_reflective, np.zeros(n_new_seg, bool)]),
            np.vstack(circles),
            np.concatenate([base.circle_reflective, np.zeros(n_new_circ, bool)]),
        )

    @property
    def static_geometry(self) -> Geometry:
        """Geometry of the static objects (computed once, cached)."""
        cached = self.__dict__.get("_static_cache")
        if cached is None:
            cached = self._static()
            object.__setattr__(self, "_static_cache", cached)
        return cached


def car_row(
    origin_xy: tuple[float, float],
    row_heading_rad: float,
    count: int,
    pitch_m: float,
    length_m: float,
    width_m: float,
    gaps: frozenset[int] = frozenset(),
    angle_offset_rad: float = np.pi / 2,
    jitter_m: float = 0.0,
    jitter_rad: float = 0.0,
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """(n, 5) cars parked side by side along a row (:func:`car_row_bays` without the
    empty bays)."""
    return car_row_bays(origin_xy, row_heading_rad, count, pitch_m, length_m, width_m, gaps,
                        angle_offset_rad, jitter_m, jitter_rad, rng)[0]


def car_row_bays(
    origin_xy: tuple[float, float],
    row_heading_rad: float,
    count: int,
    pitch_m: float,
    length_m: float,
    width_m: float,
    gaps: frozenset[int] = frozenset(),
    angle_offset_rad: float = np.pi / 2,
    jitter_m: float = 0.0,
    jitter_rad: float = 0.0,
    rng: np.random.Generator | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Cars parked side by side along a row (a car park bay row), and its empty bays.

    Slot ``i`` is centred at ``origin + i * pitch * u`` with ``u`` the row direction; the
    car's long axis is at ``row_heading + angle_offset`` (pi/2: nose-in, 0: parallel
    parking). Slots in ``gaps`` are empty. ``jitter_m`` / ``jitter_rad`` are the 1-sigma
    parking imperfections (position along both axes, angle), drawn from ``rng``.

    Returns:
        ``(cars (n, 5), empty (g, 7))``: ``[x, y, heading, length, width]`` per car; per
        empty bay the same of the slot plus ``[jitter_m, jitter_rad]``.
    """
    u = np.array([np.cos(row_heading_rad), np.sin(row_heading_rad)])
    out = []
    empty = []
    for i in range(count):
        p = np.asarray(origin_xy, dtype=np.float64) + i * pitch_m * u
        h = row_heading_rad + angle_offset_rad
        if i in gaps:
            empty.append([p[0], p[1], h, length_m, width_m, jitter_m, jitter_rad])
            continue
        if rng is not None and (jitter_m > 0 or jitter_rad > 0):
            p = p + rng.normal(0.0, jitter_m, 2)
            h = h + rng.normal(0.0, jitter_rad)
        out.append([p[0], p[1], h, length_m, width_m])
    return np.array(out).reshape(-1, 5), np.array(empty).reshape(-1, 7)


@dataclass(frozen=True)
class WorldChanges:
    """What differs in the localization run from the world the map was made in.

    Attributes:
        leave_share: share of the parked cars that are gone (rounded to whole cars).
        arrive_share: share of the empty bays that now hold a car (parked with the
            row's jitter).
        repark_share: share of the remaining cars that were moved a little.
        repark_m, repark_rad: 1-sigma position and heading change of a re-parked car.
        movers: extra people and passing cars of the localization run.
    """

    leave_share: float = 0.0
    arrive_share: float = 0.0
    repark_share: float = 0.0
    repark_m: float = 0.3
    repark_rad: float = float(np.radians(5.0))
    movers: tuple[Mover, ...] = ()


#: A corner moved less than this still counts as the same landmark, m.
SAME_CORNER_M = 0.05


def apply_changes(world: World, ch: WorldChanges, rng: np.random.Generator
                  ) -> tuple[World, np.ndarray]:
    """The changed world and, per corner of ``world`` (4 per car, as
    :meth:`World.corners_xy`), whether it is still there (within :data:`SAME_CORNER_M`).

    Counts are whole cars: ``round(share * n)``, chosen without replacement.
    """
    n = len(world.cars)
    order = rng.permutation(n)
    n_leave = int(round(ch.leave_share * n))
    gone = np.zeros(n, dtype=bool)
    gone[order[:n_leave]] = True
    stay = np.flatnonzero(~gone)
    n_move = int(round(ch.repark_share * len(stay)))
    moved_idx = rng.choice(stay, size=n_move, replace=False) if n_move else np.zeros(0, int)
    cars = world.cars.copy()
    for i in moved_idx:
        cars[i, :2] += rng.normal(0.0, ch.repark_m, 2)
        cars[i, 2] += rng.normal(0.0, ch.repark_rad)
    bays = world.empty_bays
    n_arrive = int(round(ch.arrive_share * len(bays)))
    pick = rng.choice(len(bays), size=n_arrive, replace=False) if n_arrive else np.zeros(0, int)
    arrivals = []
    for j in np.sort(pick):
        x, y, h, length, width, jm, jr = bays[j]
        dx = rng.normal(0.0, jm, 2) if jm > 0 else np.zeros(2)
        dh = rng.normal(0.0, jr) if jr > 0 else 0.0
        arrivals.append([x + dx[0], y + dx[1], h + dh, length, width])
    new_cars = np.vstack([cars[~gone], np.array(arrivals).reshape(-1, 5)])
    left_bays = np.delete(bays, pick, axis=0) if n_arrive else bays
    changed = World(new_cars, world.poles, world.pole_reflective, world.trees, world.lines,
                    world.movers + ch.movers, left_bays)
    before = world.car_corners().reshape(-1, 2)
    after = np.stack([rectangle_corners(*c) for c in cars]).reshape(-1, 2) if n else before
    exists = np.repeat(~gone, 4) & (np.hypot(*(after - before).T) < SAME_CORNER_M)
    return changed, exists
