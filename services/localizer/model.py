"""State layout and noise parameters of the localizer.

The state is the pose of the LASER point in the world frame (x east, y north):
``x = [x_m, y_m, phi_rad]`` with ``phi`` the vehicle heading, CCW from east. The
vehicle geometry is :class:`protocol.vehicle.VehicleGeometry` (from the vehicle
profile) and its kinematics :mod:`protocol.kinematics`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from protocol import kinematics
from services.runtime.params import DEG, param

#: Named slices of the vehicle state vector (textbook layout, not magic indices).
STATE_DIM = kinematics.STATE_DIM
POS = slice(0, 2)
X_M = 0
Y_M = 1
PHI_RAD = 2
#: Dimension of one range/bearing observation.
OBS_DIM = 2


@dataclass(frozen=True)
class ProcessNoise:
    """Control noise of the prediction, ``Q = diag(speed_std**2, steer_std**2)``.

    Attributes:
        speed_std_mps: std of the axle speed error at one odometry period.
        speed_scale_std: extra std proportional to speed (fraction of |v|).
        steer_std_rad: std of the steering angle error at one odometry period.
        ref_period_s: odometry period the stds are given at; for another ``dt`` the
            variances scale by ``ref_period_s / dt`` so that the covariance growth per
            second does not depend on the odometry rate (white control noise).
    """

    speed_std_mps: float = param(0.05, "m/s", "std of the axle speed error at one odometry "
                                 "period (noise_ref_period_s)", ge=0.0)
    speed_scale_std: float = param(0.05, "fraction of speed", "extra speed std proportional "
                                   "to the speed", ge=0.0)
    steer_std_rad: float = param(math.radians(5.0), "rad", "std of the steering angle error "
                                 "at one odometry period", key="steer_std_deg", shown=DEG,
                                 ge=0.0)
    ref_period_s: float = param(0.025, "s", "odometry period the stds are given at; for "
                                "another period the variances scale so that the covariance "
                                "growth per second does not depend on the odometry rate",
                                key="noise_ref_period_s", gt=0.0)

    def q(self, speed_mps: float, dt_s: float) -> np.ndarray:
        """Return the (2, 2) control covariance for one step of ``dt_s`` seconds."""
        scale = self.ref_period_s / dt_s if dt_s > 0.0 else 1.0
        var_v = self.speed_std_mps**2 + (self.speed_scale_std * speed_mps) ** 2
        return np.diag([var_v * scale, self.steer_std_rad**2 * scale])


@dataclass(frozen=True)
class ObservationNoise:
    """Range/bearing noise ``R = diag(range_std**2, bearing_std**2)`` (m, rad).

    The defaults are what the service and ``natnav eval`` run (tuned on ACFR run 2
    against a run-1 map, docs/localizer.md).
    """

    range_std_m: float = param(0.07, "m", "range std of a landmark observation (R), used "
                               "when the scan carries no covariance", ge=0.0)
    bearing_std_rad: float = param(math.radians(0.7), "rad", "bearing std of a landmark "
                                   "observation (R)", key="bearing_std_deg", shown=DEG, ge=0.0)

    def r(self) -> np.ndarray:
        """Return the (2, 2) observation covariance."""
        return np.diag([self.range_std_m**2, self.bearing_std_rad**2])

    def floor(self, cov_rb: np.ndarray) -> np.ndarray:
        """(M, 2, 2) range/bearing covariances of a detector floored by this R: each
        std is at least ``range_std_m`` / ``bearing_std_rad``, the correlation is
        kept; a non-finite or non-positive-definite covariance is replaced by R."""
        c = np.asarray(cov_rb, dtype=float).reshape(-1, 2, 2)
        with np.errstate(invalid="ignore"):
            sr = np.sqrt(c[:, 0, 0])
            sb = np.sqrt(c[:, 1, 1])
            rho = c[:, 0, 1] / (sr * sb)
        ok = np.all(np.isfinite(c), axis=(1, 2)) & (sr > 0.0) & (sb > 0.0) & (np.abs(rho) < 1.0)
        sr = np.where(ok, np.maximum(sr, self.range_std_m), self.range_std_m)
        sb = np.where(ok, np.maximum(sb, self.bearing_std_rad), self.bearing_std_rad)
        rho = np.where(ok, rho, 0.0)
        out = np.empty_like(c)
        out[:, 0, 0] = sr * sr
        out[:, 1, 1] = sb * sb
        out[:, 0, 1] = out[:, 1, 0] = rho * sr * sb
        return out
