"""Sensor models: the LMS laser, the wheel encoder, the steering LVDT and the DGPS.

Pure functions of their inputs and a ``numpy.random.Generator`` (no clock, no I/O).
Their outputs are raw counts and words exactly as the devices put them on the wire.
"""

from __future__ import annotations

import numpy as np

from hw_sim.raycast import cast_rays
from hw_sim.scenario import EncoderSpec, GpsSpec, LaserSpec, SteeringSpec
from hw_sim.world import Geometry
from protocol.pose2d import wrap_angles
from protocol.vehicle import VehicleProfile

#: LMS range code for "no return" (cm mode, 13 range bits).
NO_RETURN_CODE = 8191
#: First LMS range value that is a status code, not a range, cm.
RANGE_CODE_MIN_CM = 8000
#: Width of the LMS range field, bits; the intensity / flag bits sit above it.
RANGE_BITS = 13


def reflector_level(range_m: np.ndarray) -> np.ndarray:
    """(N,) uint8 LMS intensity level (1..3) of a retro-reflector hit at ``range_m``."""
    return np.where(range_m < 10.0, 3, np.where(range_m < 20.0, 2, 1)).astype(np.uint8)


def laser_scan(
    geometry: Geometry,
    laser_pose: np.ndarray,
    spec: LaserSpec,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """One simulated scan.

    Args:
        geometry: what can be hit at the scan time.
        laser_pose: (3,) ``[x_m, y_m, phi_rad]`` of the laser, world frame.
        spec: laser model (beams, max range, noise, quantum, dropouts, mixed pixels).
        rng: noise source.

    Returns:
        ``(words, true_range_m)``: (N,) uint16 LMS words (13-bit range in cm, flag bits
        13-15 = reflector level; :data:`NO_RETURN_CODE` for no return or dropout) and
        (N,) float64 noise-free range (``inf`` for no hit).
    """
    bearings = spec.bearings_rad()
    true_r, hit = cast_rays(
        laser_pose[:2], bearings + laser_pose[2], geometry.segments, geometry.circles,
        spec.max_range_m, geometry.one_sided,
    )
    r = true_r.copy()
    n = len(r)
    if spec.mixed_pixel_prob > 0.0 and n > 1:
        # A beam straddling an occluding edge (two different surfaces, a range jump)
        # returns a blend of both; a surface seen at grazing incidence is no edge.
        a, b = r[:-1], r[1:]
        both = np.isfinite(a) & np.isfinite(b) & (hit[:-1] != hit[1:])
        with np.errstate(invalid="ignore"):
            edge = both & (np.abs(a - b) > spec.mixed_pixel_jump_m)
        pick = edge & (rng.random(n - 1) < spec.mixed_pixel_prob)
        w = rng.random(n - 1)
        far_first = a > b
        idx = np.flatnonzero(pick)
        target = np.where(far_first[idx], idx, idx + 1)  # the far beam gets the blend
        r[target] = w[idx] * a[idx] + (1.0 - w[idx]) * b[idx]
    r = r + rng.normal(0.0, spec.range_noise_m, n) if spec.range_noise_m > 0 else r
    r = np.round(r / spec.quantum_m) * spec.quantum_m
    finite = np.isfinite(r) & (r > 0.0) & (r <= spec.max_range_m)
    cm = np.where(finite, np.round(np.where(finite, r, 0.0) * 100.0), NO_RETURN_CODE)
    cm = np.minimum(cm, RANGE_CODE_MIN_CM - 1).astype(np.int64)
    cm[~finite] = NO_RETURN_CODE
    if spec.dropout_prob > 0.0:
        cm[rng.random(n) < spec.dropout_prob] = NO_RETURN_CODE
    level = np.where(
        geometry.reflective(hit) & (cm < RANGE_CODE_MIN_CM),
        reflector_level(np.nan_to_num(true_r, posinf=99.0)), 0,
    ).astype(np.int64)
    words = (cm | (level << RANGE_BITS)).astype(np.uint16)
    return words, true_r


def words_to_ranges(words: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Decode LMS words as the gateway does: ``(ranges_m float32 NaN for codes, intensity uint8)``."""
    w = np.asarray(words, dtype=np.uint16)
    cm = w & np.uint16((1 << RANGE_BITS) - 1)
    ranges = np.where(cm < RANGE_CODE_MIN_CM, cm.astype(np.float32) * np.float32(0.01), np.nan)
    return ranges.astype(np.float32), (w >> np.uint16(RANGE_BITS)).astype(np.uint8)


def gauss_markov(
    n: int, std: float, tau_s: float, dt_s: float, rng: np.random.Generator
) -> np.ndarray:
    """(n,) first-order Gauss-Markov process sampled every ``dt_s``: stationary std
    ``std``, correlation time ``tau_s`` (``exp(-lag / tau)``), started in its stationary
    distribution; ``tau_s = 0`` gives independent samples."""
    w = rng.normal(0.0, std, n)
    if tau_s <= 0.0 or n == 0:
        return w
    rho = float(np.exp(-dt_s / tau_s))
    w[1:] *= np.sqrt(1.0 - rho * rho)
    # a plain recursion (a few ms for a run): scipy.signal costs seconds to import, and
    # hw_sim runs inside the emulated HIL guest
    out = w.tolist()
    for k in range(1, n):
        out[k] += rho * out[k - 1]
    return np.asarray(out)


def encoder_ticks(
    wheel_travel_m: np.ndarray,
    spec: EncoderSpec,
    profile: VehicleProfile,
    dt_s: float,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """Encoder counts for samples k = 0..M-1 from the true wheel travel between samples.

    Args:
        wheel_travel_m: (M,) true travel of the encoder wheel from sample k to k+1, m.
        spec: errors (scale error, white speed noise, mean slip fraction, slip as a
            Gauss-Markov process of std ``slip_std`` and time ``slip_tau_s``).
        profile: ``ticks_per_m`` and the speed-count calibration.
        dt_s: sample period, s.

    Returns:
        ``(ticks, speed_raw)``: (M,) int64 cumulative ticks at each sample (unwrapped;
        the CAN packer wraps to 16 bits) and (M,) int64 raw speed counts, the ticks from
        sample k to k+1 (the ACFR logger's convention), rescaled to the profile's
        ``sample_period_s`` when the CAN rate differs from it.
    """
    m = len(wheel_travel_m)
    jitter = gauss_markov(m, spec.slip_std, spec.slip_tau_s, dt_s, rng) if spec.slip_std > 0 else 0.0
    slip = spec.slip_fraction + jitter
    noise = rng.normal(0.0, spec.speed_noise_mps, m) * dt_s if spec.speed_noise_mps > 0 else 0.0
    measured = wheel_travel_m * (1.0 + spec.scale_error) * (1.0 - slip) + noise
    cum = np.concatenate([[0.0], np.cumsum(measured)])
    ticks_all = np.floor(cum * profile.ticks_per_m).astype(np.int64)
    delta = np.diff(ticks_all)
    scale = profile.sample_period_s / dt_s
    speed_raw = delta if scale == 1.0 else np.round(delta * scale).astype(np.int64)
    return ticks_all[:-1], speed_raw


def steering_counts(
    steer_rad: np.ndarray, spec: SteeringSpec, profile: VehicleProfile, rng: np.random.Generator,
    dt_s: float = 0.025,
) -> np.ndarray:
    """(M,) int64 raw LVDT counts for true steering angles sampled every ``dt_s`` (the
    reading model of :class:`SteeringSpec`: bias, gain, quadratic and cubic errors,
    Gauss-Markov drift and white noise; then the profile's inverse calibration, rounded
    and clipped to the A/D range)."""
    noisy = spec.reading_rad(steer_rad)
    if spec.noise_rad > 0:
        noisy = noisy + rng.normal(0.0, spec.noise_rad, len(steer_rad))
    if spec.drift_std_rad > 0:
        noisy = noisy + gauss_markov(len(steer_rad), spec.drift_std_rad, spec.drift_tau_s, dt_s, rng)
    raw = np.round(profile.steer_raw_from_rad(np.asarray(noisy, dtype=np.float64)))
    return np.clip(raw, 0, profile.steer_raw_max_counts).astype(np.int64)


def steer_from_counts(raw: np.ndarray, profile: VehicleProfile) -> np.ndarray:
    """(M,) float64 steering angle, rad, from raw counts (the profile's calibration)."""
    return profile.steer_rad(np.asarray(raw, dtype=np.float64))


def gps_fixes(
    true_laser: np.ndarray, spec: GpsSpec, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """DGPS fixes of the laser point: ``(xy_m (G, 2), phi_rad (G,))`` with white noise."""
    g = len(true_laser)
    xy = true_laser[:, :2] + rng.normal(0.0, spec.noise_m, (g, 2))
    phi = true_laser[:, 2] + (rng.normal(0.0, spec.heading_noise_rad, g) if spec.heading_noise_rad > 0 else 0.0)
    return xy, wrap_angles(phi)
