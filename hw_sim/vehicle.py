"""The simulated vehicle's true trajectory from a drive profile (pure).

The kinematics (Eq. 1 at the rear axle, the laser at (a, b): Eq. 2) are
:mod:`protocol.kinematics`, the geometry the vehicle profile's. The drive profile and
the start pose go in, a dense trajectory comes out. Integration is exact for inputs
constant over a step (arcs, not Euler), on a fine grid, and any query time is reached
by one more exact arc from the grid point below.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from protocol.kinematics import arc_increments, laser_from_rear, rear_arc_step, rear_from_laser
from protocol.vehicle import VehicleGeometry

#: Default integration step, s (1 kHz: inputs are piecewise linear, error ~1e-7 m).
DEFAULT_STEP_S = 1e-3


@dataclass(frozen=True)
class DriveProfile:
    """Speed and steering as piecewise-linear time series.

    Attributes:
        t_s: (K,) strictly increasing knot times, s, starting at 0.
        speed_mps: (K,) rear-axle centre speed, m/s.
        steer_rad: (K,) steering angle gamma, rad, positive = left.
    """

    t_s: np.ndarray
    speed_mps: np.ndarray
    steer_rad: np.ndarray

    @property
    def duration_s(self) -> float:
        """Time of the last knot, s."""
        return float(self.t_s[-1])

    def inputs_at(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(speed_mps, steer_rad)`` at times ``t_s`` (held constant outside the knots)."""
        t = np.asarray(t_s, dtype=np.float64)
        return np.interp(t, self.t_s, self.speed_mps), np.interp(t, self.t_s, self.steer_rad)


@dataclass(frozen=True)
class Trajectory:
    """A dense rear-axle trajectory on a uniform grid.

    Attributes:
        step_s: grid step, s.
        rear: (G, 3) rear-axle pose at ``t = k * step_s``.
        drive: the profile that produced it.
        geometry: the vehicle geometry.
    """

    step_s: float
    rear: np.ndarray
    drive: DriveProfile
    geometry: VehicleGeometry

    def rear_at(self, t_s: np.ndarray) -> np.ndarray:
        """(N, 3) rear-axle pose at arbitrary times in ``[0, duration]``."""
        t = np.clip(np.atleast_1d(np.asarray(t_s, dtype=np.float64)), 0.0, None)
        k = np.minimum(np.floor(t / self.step_s).astype(np.int64), len(self.rear) - 1)
        t0 = k * self.step_s
        v, g = self.drive.inputs_at(t0 + 0.5 * self.step_s)
        return rear_arc_step(self.rear[k], v, g, t - t0, self.geometry)

    def laser_at(self, t_s: np.ndarray) -> np.ndarray:
        """(N, 3) laser pose ``[x_m, y_m, phi_rad]`` at times ``t_s``."""
        return laser_from_rear(self.rear_at(t_s), self.geometry)


def integrate(
    drive: DriveProfile,
    geometry: VehicleGeometry,
    start_laser_pose: tuple[float, float, float],
    duration_s: float | None = None,
    step_s: float = DEFAULT_STEP_S,
) -> Trajectory:
    """Integrate Eq. 1 from a start pose of the LASER point.

    Inputs are sampled at the middle of each step (exact for constant inputs, second
    order for the linear ramps of a profile).
    """
    t_end = drive.duration_s if duration_s is None else duration_s
    n = int(np.ceil(t_end / step_s)) + 1
    t_mid = (np.arange(n - 1) + 0.5) * step_s
    v, g = drive.inputs_at(t_mid)
    chord, dphi = arc_increments(v, g, step_s, geometry)
    start = rear_from_laser(np.array([start_laser_pose], dtype=np.float64), geometry)[0]
    phi = start[2] + np.concatenate([[0.0], np.cumsum(dphi)])
    mid = phi[:-1] + 0.5 * dphi
    x = start[0] + np.concatenate([[0.0], np.cumsum(chord * np.cos(mid))])
    y = start[1] + np.concatenate([[0.0], np.cumsum(chord * np.sin(mid))])
    return Trajectory(step_s, np.column_stack([x, y, phi]), drive, geometry)
