"""White-noise levels of the odometry signals and of the GPS.

The odometry noise comes from second differences (``x[k+1] - 2 x[k] + x[k-1]``), which
remove the smooth motion; the quantisation of the raw counts is subtracted so that
what is reported is the noise a simulator adds before it quantises:

- a wheel speed is a difference of two floored tick counts, so its second difference
  carries ``20 q^2 / 12`` of quantisation variance on top of ``6 sigma^2``;
- a steering reading is rounded once: ``6 q^2 / 12`` on top of ``6 sigma^2``.

The GPS noise is the residual of a Savitzky-Golay fit (cubic over 11 fixes, 2 s at
5 Hz) with the filter's own share removed (``var(x - Sx) = (1 - h0) sigma^2``), from
the median residual.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.signal import savgol_coeffs, savgol_filter

from services.calibration.stats import NAN, Estimate, ratio_with_se

#: Second differences further than this many robust sigmas from the median are motion
#: (a steering manoeuvre, a bump), not noise, and are left out.
OUTLIER_SIGMAS = 6.0
#: Odometry samples per bootstrap block (5 s at 40 Hz).
ODOM_BLOCK = 200
#: Savitzky-Golay window (fixes) and order of the GPS noise fit.
GPS_SG_WINDOW = 11
GPS_SG_ORDER = 3
#: GPS fixes per bootstrap block (5 s at 5 Hz).
GPS_BLOCK = 25
#: Odometry that counts as steady over a GPS noise window: speed and steering ranges,
#: largest steering (m/s, rad).
STEADY_SPEED_MPS = 0.1
STEADY_STEER_RAD = 0.01
STEADY_MAX_STEER_RAD = 0.25


def _trimmed_d2(x: np.ndarray, use: np.ndarray) -> np.ndarray:
    d2 = x[2:] - 2.0 * x[1:-1] + x[:-2]
    ok = use[2:] & use[1:-1] & use[:-2]
    d2 = np.where(ok, d2, np.nan)
    good = d2[np.isfinite(d2)]
    if len(good) < 10:
        return np.full_like(d2, np.nan)
    med = float(np.median(good))
    mad = float(np.median(np.abs(good - med))) * 1.4826
    scale = max(mad, float(np.std(good)) * 0.1, 1e-12)
    d2[np.abs(d2 - med) > OUTLIER_SIGMAS * scale + 1e-12] = np.nan
    return d2


def white_noise(
    x: np.ndarray, use: np.ndarray, quantum: float, quant_factor: float,
    n_boot: int, rng: np.random.Generator,
) -> Estimate:
    """Std of the white noise on a uniformly sampled signal ``x`` (M,).

    Args:
        use: (M,) samples that may enter (e.g. moving).
        quantum: one raw count in the unit of ``x``.
        quant_factor: quantisation variance of the second difference in ``q^2`` (20/12
            for a difference of floored counters, 6/12 for a rounded reading).
    """
    d2 = _trimmed_d2(np.asarray(x, dtype=np.float64), np.asarray(use, dtype=bool))
    ok = np.isfinite(d2)
    if ok.sum() < 10:
        return NAN
    q2 = quant_factor * quantum * quantum

    def to_sigma(r: np.ndarray) -> np.ndarray:
        return np.sqrt(np.maximum(r - q2, 0.0) / 6.0)

    return ratio_with_se(np.where(ok, d2 * d2, 0.0), ok.astype(float), ODOM_BLOCK, n_boot, rng,
                         to_sigma)


def remove_slow_share(white: Estimate, density: Estimate, tau_s: Estimate, dt_s: float,
                      scale2: float = 1.0) -> Estimate:
    """The white noise left when a Gauss-Markov process of spectral density ``density``
    (unit^2 s, times ``scale2`` to put it in the signal's unit) and time ``tau_s`` is
    also on the signal: its share of the second-difference variance (``4 dt / tau`` of
    its variance ``density / (2 tau)``) is taken out, in the same sigma^2 units; the SE
    carries the uncertainty of that share too."""
    if not math.isfinite(white.value):
        return white
    slow = scale2 * density.value * dt_s / (3.0 * tau_s.value * tau_s.value)
    rel = math.hypot(density.se / density.value if density.value > 0 else 0.0,
                     2.0 * tau_s.se / tau_s.value if tau_s.value > 0 else 0.0)
    slow_se = slow * (min(rel, 1.0) if math.isfinite(rel) else 1.0)
    v = max(white.value**2 - slow, 0.0)
    var_se = math.hypot(2.0 * white.value * white.se if math.isfinite(white.se) else 0.0, slow_se)
    se = 0.5 * var_se / math.sqrt(v) if v > 0 else math.sqrt(var_se)
    return Estimate(math.sqrt(v), se, white.n)


def speed_noise(wheel_speed_mps: np.ndarray, quantum_mps: float, n_boot: int,
                rng: np.random.Generator, min_speed_mps: float = 0.5) -> Estimate:
    """White noise on the encoder-wheel speed while moving, m/s (quantisation removed)."""
    moving = np.abs(wheel_speed_mps) > min_speed_mps
    return white_noise(wheel_speed_mps, moving, quantum_mps, 20.0 / 12.0, n_boot, rng)


def steer_noise(steer_rad: np.ndarray, quantum_rad: float, n_boot: int,
                rng: np.random.Generator) -> Estimate:
    """White noise on the steering reading, rad (rounding removed)."""
    return white_noise(steer_rad, np.ones(len(steer_rad), bool), quantum_rad, 6.0 / 12.0,
                       n_boot, rng)


def gps_noise(gps_t_s: np.ndarray, gps_xy_m: np.ndarray, odom_t_s: np.ndarray,
              wheel_speed_mps: np.ndarray, steer_rad: np.ndarray, n_boot: int,
              rng: np.random.Generator) -> Estimate:
    """Per-axis std of the white GPS noise, m, from the residual of a local cubic.

    Only fixes whose 2 s window has steady odometry (speed within
    :data:`STEADY_SPEED_MPS`, steering within :data:`STEADY_STEER_RAD` and under
    :data:`STEADY_MAX_STEER_RAD`) are used: there the motion is an arc a cubic fits to
    well under a millimetre. For white noise the squared 2-D residual is
    ``(1 - h0) sigma^2 chi2(2)``; the MEDIAN is used
    (``sigma^2 = median / ((1 - h0) 2 ln 2)``) against the odd jump.
    """
    xy = np.asarray(gps_xy_m, dtype=np.float64)
    if len(xy) < 3 * GPS_SG_WINDOW:
        return NAN
    h0 = float(savgol_coeffs(GPS_SG_WINDOW, GPS_SG_ORDER)[GPS_SG_WINDOW // 2])
    res = xy - savgol_filter(xy, GPS_SG_WINDOW, GPS_SG_ORDER, axis=0)
    half = GPS_SG_WINDOW // 2
    e2_all = (res**2).sum(axis=1)
    steady = np.zeros(len(xy), dtype=bool)
    span = half * float(np.median(np.diff(gps_t_s)))
    lo = np.searchsorted(odom_t_s, gps_t_s - span)
    hi = np.searchsorted(odom_t_s, gps_t_s + span)
    for i in range(half, len(xy) - half):
        a, b = lo[i], hi[i]
        if b - a < 3:
            continue
        v, g = wheel_speed_mps[a:b], steer_rad[a:b]
        steady[i] = bool(np.ptp(v) <= STEADY_SPEED_MPS and np.ptp(g) <= STEADY_STEER_RAD
                         and float(np.max(np.abs(g))) <= STEADY_MAX_STEER_RAD)
    e2 = e2_all[steady]
    if len(e2) < 20:
        return NAN
    k = (1.0 - h0) * 2.0 * math.log(2.0)

    def sigma(x: np.ndarray) -> float:
        return math.sqrt(float(np.median(x)) / k)

    value = sigma(e2)
    nb = len(e2) // GPS_BLOCK
    se = math.nan
    if n_boot > 1 and nb > 1:
        blocks = e2[: nb * GPS_BLOCK].reshape(nb, GPS_BLOCK)
        se = float(np.std([sigma(blocks[rng.integers(0, nb, nb)].ravel()) for _ in range(n_boot)]))
    return Estimate(value, se, len(e2))


def gps_static_scatter(gps_t_s: np.ndarray, gps_xy_m: np.ndarray, odom_t_s: np.ndarray,
                       wheel_speed_mps: np.ndarray, min_stop_s: float = 5.0) -> Estimate:
    """Per-axis std of the fixes about their mean while the vehicle stands still for at
    least ``min_stop_s`` (the slow part of the GPS error that the white estimate misses);
    SE from the spread between stops."""
    still = np.interp(gps_t_s, odom_t_s, (np.abs(wheel_speed_mps) < 1e-6).astype(float)) > 0.999
    edges = np.flatnonzero(np.diff(np.concatenate([[0], still.astype(int), [0]])))
    var_sum, dof, per_stop = 0.0, 0, []
    for a, b in zip(edges[::2], edges[1::2], strict=True):
        if gps_t_s[b - 1] - gps_t_s[a] < min_stop_s or b - a < 10:
            continue
        seg = gps_xy_m[a:b]
        v = float(((seg - seg.mean(axis=0)) ** 2).sum())
        var_sum += v
        dof += 2 * (b - a - 1)
        per_stop.append(math.sqrt(v / (2 * (b - a - 1))))
    if dof == 0:
        return NAN
    se = float(np.std(per_stop) / math.sqrt(len(per_stop))) if len(per_stop) > 1 else math.nan
    return Estimate(math.sqrt(var_sum / dof), se, dof)
