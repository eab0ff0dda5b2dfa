"""Synthetic laser scans of simple worlds (line segments and circles), for tests and
benchmarks. Pure: noise comes from a caller-supplied ``numpy.random.Generator``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class World:
    """Line segments (E, 4) as [x0, y0, x1, y1] and circles (C, 3) as [cx, cy, radius], m."""

    walls: FloatArray = field(default_factory=lambda: np.zeros((0, 4)))
    circles: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))


def rectangle(cx: float, cy: float, length_m: float, width_m: float, yaw_rad: float) -> FloatArray:
    """The 4 sides (4, 4) of a rectangle centred at (cx, cy), long axis at ``yaw_rad``."""
    hl, hw = 0.5 * length_m, 0.5 * width_m
    local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    pts = local @ np.array([[c, s], [-s, c]]) + np.array([cx, cy])
    return np.hstack([pts, np.roll(pts, -1, axis=0)])


def car_park(n_cars: int = 6, seed: int = 0, back_wall: bool = False) -> World:
    """A typical scene: parked cars (4.5 x 1.8 m) either side of a lane and two poles
    (optionally a 24 m back wall at 18 m), for a laser at the origin looking along +x."""
    rng = np.random.default_rng(seed)
    walls = []
    for i in range(n_cars):
        side = 1.0 if i % 2 == 0 else -1.0
        x = 4.0 + 2.6 * (i // 2) * 1.0 + rng.uniform(-0.2, 0.2)
        y = side * (4.5 + rng.uniform(-0.3, 0.3))
        walls.append(rectangle(x, y, 1.8, 4.5, rng.uniform(-0.15, 0.15)))
    if back_wall:
        walls.append(np.array([[18.0, -12.0, 18.0, 12.0]]))
    circles = np.array([[9.5, 1.2, 0.08], [13.0, -2.2, 0.08]])
    return World(np.vstack(walls), circles)


def raycast(
    world: World,
    pose: tuple[float, float, float],
    angles_rad: FloatArray,
    *,
    max_range_m: float = 80.0,
    range_noise_m: float = 0.0,
    rng: np.random.Generator | None = None,
) -> FloatArray:
    """Ranges (N,) in m from a laser at ``pose`` = (x_m, y_m, phi_rad) in the world.

    Beams with no hit within ``max_range_m`` give NaN. Gaussian range noise of std
    ``range_noise_m`` is added when ``rng`` is given.
    """
    x0, y0, phi = pose
    th = angles_rad + phi
    dx, dy = np.cos(th), np.sin(th)
    best = np.full(angles_rad.shape, np.inf)
    if world.walls.size:
        ax, ay, bx, by = (world.walls[:, i][None, :] for i in range(4))
        ex, ey = bx - ax, by - ay
        den = dx[:, None] * ey - dy[:, None] * ex
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((ax - x0) * ey - (ay - y0) * ex) / den
            u = ((ax - x0) * dy[:, None] - (ay - y0) * dx[:, None]) / den
        hit = (np.abs(den) > 1e-12) & (t > 1e-9) & (u >= 0.0) & (u <= 1.0)
        best = np.minimum(best, np.where(hit, t, np.inf).min(axis=1))
    if world.circles.size:
        cx, cy, rad = (world.circles[:, i][None, :] for i in range(3))
        fx, fy = x0 - cx, y0 - cy
        bq = fx * dx[:, None] + fy * dy[:, None]
        cq = fx * fx + fy * fy - rad * rad
        disc = bq * bq - cq
        with np.errstate(invalid="ignore"):
            t = -bq - np.sqrt(disc)
        hit = (disc >= 0.0) & (t > 1e-9)
        best = np.minimum(best, np.where(hit, t, np.inf).min(axis=1))
    out = np.where(best <= max_range_m, best, np.nan)
    if rng is not None and range_noise_m > 0.0:
        out = out + rng.normal(0.0, range_noise_m, out.shape)
    return out


def lms_angles(resolution_deg: float = 0.5, fov_deg: float = 180.0) -> FloatArray:
    """Beam bearings (laser frame) of a SICK LMS-like scanner: -fov/2 .. +fov/2."""
    n = int(round(fov_deg / resolution_deg)) + 1
    return np.linspace(-math.radians(fov_deg) / 2, math.radians(fov_deg) / 2, n)
