"""Vehicle kinematics: the paper's Eq. 1 at the rear axle, the laser at (a, b) (Eq. 2).

Pure: the drive profile and the start pose go in, a dense trajectory comes out.
Integration is exact for inputs constant over a step (arcs, not Euler), on a fine
grid, and any query time is reached by one more exact arc from the grid point below.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Default integration step, s (1 kHz: inputs are piecewise linear, error ~1e-7 m).
DEFAULT_STEP_S = 1e-3


@dataclass(frozen=True)
class VehicleGeometry:
    """Geometry of the simulated vehicle (body frame at the rear-axle centre, x forward, y left).

    Attributes:
        wheelbase_m: L, rear to front axle, m.
        laser_a_m: laser ahead of the rear axle, m.
        laser_b_m: laser left of the centreline, m.
        encoder_x_m: encoder wheel ahead of the rear axle, m (0 for a rear wheel).
        encoder_y_m: encoder wheel left of the centreline, m (+H rear left, -H rear right).
    """

    wheelbase_m: float = 2.83
    laser_a_m: float = 3.78
    laser_b_m: float = 0.50
    encoder_x_m: float = 0.0
    encoder_y_m: float = 0.76

    def wheel_speed_mps(self, vc_mps: np.ndarray, steer_rad: np.ndarray) -> np.ndarray:
        """Speed of the encoder wheel from the rear-axle centre speed, m/s, shape of inputs.

        For the rear-left wheel this is ``vc * (1 - tan(gamma) H / L)``.
        """
        vc = np.asarray(vc_mps, dtype=np.float64)
        omega = vc * np.tan(steer_rad) / self.wheelbase_m
        vx = vc - omega * self.encoder_y_m
        vy = omega * self.encoder_x_m
        return np.sign(vx) * np.hypot(vx, vy) if self.encoder_x_m else vx

    def laser_from_rear(self, rear: np.ndarray) -> np.ndarray:
        """(N, 3) laser pose ``[x, y, phi]`` from (N, 3) rear-axle pose."""
        r = np.atleast_2d(rear)
        c, s = np.cos(r[:, 2]), np.sin(r[:, 2])
        x = r[:, 0] + self.laser_a_m * c - self.laser_b_m * s
        y = r[:, 1] + self.laser_a_m * s + self.laser_b_m * c
        return np.column_stack([x, y, r[:, 2]])

    def rear_from_laser(self, laser: np.ndarray) -> np.ndarray:
        """(N, 3) rear-axle pose from (N, 3) laser pose (inverse of :meth:`laser_from_rear`)."""
        p = np.atleast_2d(laser)
        c, s = np.cos(p[:, 2]), np.sin(p[:, 2])
        x = p[:, 0] - self.laser_a_m * c + self.laser_b_m * s
        y = p[:, 1] - self.laser_a_m * s - self.laser_b_m * c
        return np.column_stack([x, y, p[:, 2]])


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


def arc_step(
    pose: np.ndarray, v_mps: np.ndarray, steer_rad: np.ndarray, dt_s: np.ndarray, wheelbase_m: float
) -> np.ndarray:
    """Exact rear-axle motion over ``dt`` at constant speed and steering (Eq. 1 integrated).

    Args:
        pose: (N, 3) rear-axle ``[x, y, phi]``.
        v_mps, steer_rad, dt_s: (N,) inputs and step lengths.

    Returns:
        (N, 3) pose after the step.
    """
    dphi = v_mps * np.tan(steer_rad) / wheelbase_m * dt_s
    chord = v_mps * dt_s * np.sinc(dphi / (2.0 * np.pi))  # np.sinc(x) = sin(pi x)/(pi x)
    mid = pose[:, 2] + 0.5 * dphi
    return np.column_stack(
        [pose[:, 0] + chord * np.cos(mid), pose[:, 1] + chord * np.sin(mid), pose[:, 2] + dphi]
    )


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
        return arc_step(self.rear[k], v, g, t - t0, self.geometry.wheelbase_m)

    def laser_at(self, t_s: np.ndarray) -> np.ndarray:
        """(N, 3) laser pose ``[x_m, y_m, phi_rad]`` at times ``t_s``."""
        return self.geometry.laser_from_rear(self.rear_at(t_s))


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
    dphi = v * np.tan(g) / geometry.wheelbase_m * step_s
    start = geometry.rear_from_laser(np.array([start_laser_pose], dtype=np.float64))[0]
    phi = start[2] + np.concatenate([[0.0], np.cumsum(dphi)])
    chord = v * step_s * np.sinc(dphi / (2.0 * np.pi))
    mid = phi[:-1] + 0.5 * dphi
    x = start[0] + np.concatenate([[0.0], np.cumsum(chord * np.cos(mid))])
    y = start[1] + np.concatenate([[0.0], np.cumsum(chord * np.sin(mid))])
    return Trajectory(step_s, np.column_stack([x, y, phi]), drive, geometry)
