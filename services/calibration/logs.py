"""The inputs of the calibration: one run's logs as plain arrays on one clock.

:func:`logs_from_run` makes them from a :class:`hw_sim.sim.Run`, which is what both
hw_sim's simulator and its ACFR dataset reader produce, so the same fit runs on real
and on simulated data.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from protocol.vehicle import EncoderSide, VehicleGeometry, VehicleProfile

if TYPE_CHECKING:
    from hw_sim.sim import Run


def geometry_for(profile: VehicleProfile, encoder_wheel: str = "") -> VehicleGeometry:
    """The profile's geometry, with the encoder moved to ``encoder_wheel``
    (``"rear_left"`` / ``"rear_right"``) when given (``""``: the profile's side)."""
    if not encoder_wheel:
        return profile.geometry
    side: EncoderSide = "left" if encoder_wheel == "rear_left" else "right"
    return dataclasses.replace(profile.geometry, encoder_side=side)


@dataclass(frozen=True)
class SensorLogs:
    """One run, every stream on the logger clock (seconds from the run start).

    Odometry (M samples): odom_t_s (M,); wheel_speed_mps (M,) encoder-wheel speed and
    steer_rad (M,) steering angle, both decoded with the NOMINAL profile (the fit
    measures what that calibration gets wrong); speed_quantum_mps and steer_quantum_rad:
    one raw count of each.
    GPS (G fixes of the laser point): gps_t_s (G,), gps_xy_m (G, 2).
    Laser (K scans of N beams): scan_t_s (K,); ranges_m (K, N) float, NaN = no return
    or a masked beam; no_return (K, N) bool, a status code on a usable beam; intensity
    (K, N) uint8; bearings_rad (N,) laser frame; range_quantum_m.
    reflectors_xy (P, 2): surveyed positions of retro-reflectors (may be empty).
    """

    name: str
    odom_t_s: np.ndarray
    wheel_speed_mps: np.ndarray
    steer_rad: np.ndarray
    speed_quantum_mps: float
    steer_quantum_rad: float
    gps_t_s: np.ndarray
    gps_xy_m: np.ndarray
    scan_t_s: np.ndarray
    ranges_m: np.ndarray
    no_return: np.ndarray
    intensity: np.ndarray
    bearings_rad: np.ndarray
    range_quantum_m: float
    reflectors_xy: np.ndarray

    @property
    def duration_s(self) -> float:
        """Time from the first to the last odometry sample, s."""
        return float(self.odom_t_s[-1] - self.odom_t_s[0]) if len(self.odom_t_s) else 0.0


def logs_from_run(run: Run, profile: VehicleProfile, name: str | None = None) -> SensorLogs:
    """:class:`SensorLogs` of a simulated or logged run, decoded with ``profile``.

    Masked beams (the profile's ``laser.masked_beams``) are NaN and never count as a
    missing return; every status code (>= ``range_code_min_cm``) is a missing return.
    """
    words = np.asarray(run.range_words, dtype=np.uint16)
    cm = words & np.uint16((1 << profile.laser.range_bits) - 1)
    code = cm >= profile.laser.range_code_min_cm
    ranges = np.where(code, np.nan, cm.astype(np.float64) / 100.0)
    usable = np.ones(words.shape[1], dtype=bool)
    usable[[b for b in profile.laser.masked_beams if b < words.shape[1]]] = False
    ranges[:, ~usable] = np.nan
    no_return = code & usable[None, :]
    steer_q = profile.steer_gain * profile.steer_rad_per_count
    return SensorLogs(
        name=name or run.name,
        odom_t_s=np.asarray(run.odom_t_s, dtype=np.float64),
        wheel_speed_mps=np.asarray(run.odom_wheel_speed_mps, dtype=np.float64),
        steer_rad=np.asarray(run.odom_steer_rad, dtype=np.float64),
        speed_quantum_mps=profile.speed_mps_per_count,
        steer_quantum_rad=steer_q,
        gps_t_s=np.asarray(run.gps_t_s, dtype=np.float64),
        gps_xy_m=np.asarray(run.gps_xy_m, dtype=np.float64),
        scan_t_s=np.asarray(run.scan_t_s, dtype=np.float64),
        ranges_m=ranges,
        no_return=no_return,
        intensity=np.asarray(run.intensity, dtype=np.uint8),
        bearings_rad=np.asarray(run.angles_rad, dtype=np.float64),
        range_quantum_m=0.01,
        reflectors_xy=np.asarray(run.poles_xy, dtype=np.float64).reshape(-1, 2),
    )
