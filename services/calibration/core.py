"""The whole calibration: every estimate, per run and jointly (pure; no I/O)."""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from protocol.vehicle import VehicleGeometry
from services.calibration import laser, noise, odometry
from services.calibration.logs import SensorLogs
from services.calibration.stats import NAN, Estimate

Progress = Callable[[str], None]

#: Steering readings at which the turn-rate error is reported, deg (+ = left).
TURN_RATE_AT_DEG = (10.0, -10.0, 20.0, -20.0, 34.0, -34.0)
#: Time between two concatenated runs in a joint fit, s (no window or fix spans it).
JOINT_GAP_S = 1000.0


@dataclass(frozen=True)
class Settings:
    """Calibration settings (units in the names).

    Attributes:
        window_s: odometry fit window; residual_windows_s: the two window lengths of the
            residual (batch-means) models.
        min_speed_mps: a sample moves when faster than this.
        n_boot: bootstrap resamples for every SE.
        seed: seed of the bootstrap.
        steer_limit_rad: range of the steering polynomials (the sensor block's inverse).
        filter_ref_period_s: period the localizer's process-noise stds refer to.
    """

    window_s: float = 5.0
    residual_windows_s: tuple[float, float] = (5.0, 10.0)
    min_speed_mps: float = 0.5
    n_boot: int = 50
    seed: int = 0
    steer_limit_rad: float = 0.63
    filter_ref_period_s: float = 0.025


@dataclass(frozen=True)
class Result:
    """Calibration of one set of runs (one run, or all jointly).

    Attributes:
        label: ``"run1"`` ... or ``"joint"``.
        values: name -> :class:`Estimate` (names and units in :data:`QUANTITIES`).
        theta: (6,) odometry parameters (:data:`odometry.PARAMS` order).
        reading_poly: ``[bias, gain, quadratic, cubic]`` of the steering READING as a
            cubic of the true angle (the simulator's model).
    """

    label: str
    values: dict[str, Estimate]
    theta: np.ndarray
    reading_poly: np.ndarray


@dataclass(frozen=True)
class Calibration:
    """Per-run results and the joint one (``joint`` is ``runs[0]`` for a single run)."""

    runs: list[Result]
    joint: Result
    settings: Settings = field(default_factory=Settings)

    def spread(self, name: str) -> float:
        """Largest minus smallest per-run value of a quantity (NaN with one run)."""
        v = [r.values[name].value for r in self.runs if math.isfinite(r.values[name].value)]
        return max(v) - min(v) if len(v) > 1 else math.nan


#: name -> (unit, meaning), in table order.
QUANTITIES: dict[str, tuple[str, str]] = {
    "speed_scale": ("", "true wheel travel / travel of the nominal calibration"),
    "speed_noise_mps": ("m/s", "white wheel-speed noise at the CAN rate (quantisation removed)"),
    "slip_std": ("", "slip left after the scale: Gauss-Markov std (fraction of travel)"),
    "slip_tau_s": ("s", "slip correlation time"),
    "steer_offset_rad": ("rad", "true steer = offset + gain r + q r^2 + c r^3 (r: nominal reading)"),
    "steer_gain": ("", "steering gain"),
    "steer_quadratic_per_rad": ("1/rad", "steering quadratic term (left/right asymmetry)"),
    "steer_cubic_per_rad2": ("1/rad^2", "steering cubic term (large angles)"),
    **{f"turn_rate_ratio_{'L' if a > 0 else 'R'}{abs(a):.0f}deg": (
        "", f"true turn rate / the nominal model's at {abs(a):.0f} deg {'left' if a > 0 else 'right'}")
       for a in TURN_RATE_AT_DEG},
    "steer_noise_rad": ("rad", "white LVDT noise at the CAN rate (rounding removed)"),
    "steer_drift_std_rad": ("rad", "steering error left after the fit: Gauss-Markov std"),
    "steer_drift_tau_s": ("s", "its correlation time"),
    "filter_speed_scale_std": ("", "localizer speed_scale_std (white equivalent of the slip)"),
    "filter_steer_std_rad": ("rad", "localizer steer_std_rad (white equivalent of the drift)"),
    "range_noise_m": ("m", "laser range noise, planar fits (quantisation removed)"),
    "dropout_prob": ("", "share of beams with no return where both neighbours hit one surface"),
    "mixed_pixel_prob": ("", "probability of a blended beam at an edge (> 0.5 m step)"),
    "gps_noise_m": ("m", "white GPS noise per axis (local cubic residual)"),
    "gps_static_std_m": ("m", "GPS scatter per axis while standing (slow error)"),
    "odom_time_offset_s": ("s", "odometry stamp + this = GPS time"),
    "laser_gps_time_offset_s": ("s", "scan stamp + this = GPS time (reflectors)"),
    "laser_time_offset_s": ("s", "scan stamp + this = odometry time"),
    "odom_fit_rms_m": ("m", "GPS residual of the fit windows after calibration"),
    "odom_nominal_rms_m": ("m", "the same with the nominal profile"),
}


def _ratio_at(theta: np.ndarray, reading_rad: float) -> float:
    return odometry.turn_rate_ratio(theta, reading_rad)


def _derived(fit: odometry.OdometryFit, fn: Callable[[np.ndarray], float]) -> Estimate:
    se = float(np.std([fn(b) for b in fit.boot])) if len(fit.boot) > 1 else math.nan
    return Estimate(fn(fit.theta), se, fit.windows)


def _quadrature(a: Estimate, b: Estimate, sign: float) -> Estimate:
    return Estimate(a.value + sign * b.value, math.hypot(a.se, b.se), min(a.n, b.n))


def calibrate_set(
    label: str, logs: SensorLogs, windows: Sequence[Sequence[odometry.Window]], geom: VehicleGeometry,
    settings: Settings, progress: Progress | None = None,
) -> Result:
    """Every estimate for one set of runs: ``logs`` (one run, or several concatenated on
    one clock) and ``windows`` = per window length (``settings.window_s`` then the two
    residual lengths), the fit windows of those runs."""
    rng = np.random.default_rng(settings.seed)
    say = progress or (lambda _m: None)
    nb = settings.n_boot
    say(f"{label}: odometry fit on {len(windows[0])} windows of {settings.window_s:g} s"
        f" ({nb} bootstrap resamples)")
    fit = odometry.fit_odometry(list(windows[0]), geom, nb, rng)
    th = fit.theta
    v: dict[str, Estimate] = {name: fit.estimate(name) for name in odometry.PARAMS}
    for a in TURN_RATE_AT_DEG:
        key = f"turn_rate_ratio_{'L' if a > 0 else 'R'}{abs(a):.0f}deg"
        v[key] = _derived(fit, functools.partial(_ratio_at, reading_rad=math.radians(a)))
    say(f"{label}: white noise, laser, GPS")
    speed_hf = noise.speed_noise(logs.wheel_speed_mps, logs.speed_quantum_mps, nb, rng,
                                 settings.min_speed_mps)
    steer_hf = noise.steer_noise(logs.steer_rad, logs.steer_quantum_rad, nb, rng)
    gain = float(th[2])
    moving = np.abs(logs.wheel_speed_mps) > settings.min_speed_mps
    v2 = float(np.mean(logs.wheel_speed_mps[moving] ** 2)) if moving.any() else 1.0
    dt = float(np.median(np.diff(logs.odom_t_s)))
    say(f"{label}: residual slip and steering drift (windows of "
        f"{settings.residual_windows_s[0]:g} and {settings.residual_windows_s[1]:g} s)")
    ts, tl = settings.residual_windows_s
    short = odometry.window_offsets(th, list(windows[1]), geom)
    long = odometry.window_offsets(th, list(windows[2]), geom)
    slip, drift = odometry.residual_models(
        short, long, ts, tl, nb, rng,
        hf_var=(speed_hf.value**2 / v2, (steer_hf.value * gain) ** 2), dt_s=dt)
    v["slip_std"] = slip.std
    v["slip_tau_s"] = slip.tau_s
    v["steer_drift_std_rad"] = drift.std.scaled(1.0 / gain)  # a reading error, not a true-angle one
    v["steer_drift_tau_s"] = drift.tau_s
    v["speed_noise_mps"] = noise.remove_slow_share(speed_hf, slip.density, slip.tau_s, dt, v2)
    v["steer_noise_rad"] = noise.remove_slow_share(steer_hf, drift.density, drift.tau_s, dt,
                                                   1.0 / gain**2)
    ref = settings.filter_ref_period_s
    for key, res in (("filter_speed_scale_std", slip), ("filter_steer_std_rad", drift)):
        d = res.density
        val = math.sqrt(d.value / ref) if d.value > 0 else 0.0
        v[key] = Estimate(val, 0.5 * d.se / math.sqrt(d.value * ref) if d.value > 0 else math.nan, d.n)
    v["range_noise_m"] = laser.range_noise(logs, nb, rng)
    v["dropout_prob"] = laser.dropout_rate(logs, nb, rng)
    v["mixed_pixel_prob"] = laser.mixed_pixel_rate(logs, nb, rng)
    v["gps_noise_m"] = noise.gps_noise(logs.gps_t_s, logs.gps_xy_m, logs.odom_t_s,
                                       logs.wheel_speed_mps, logs.steer_rad, nb, rng)
    v["gps_static_std_m"] = noise.gps_static_scatter(logs.gps_t_s, logs.gps_xy_m, logs.odom_t_s,
                                                     logs.wheel_speed_mps)
    steer_fix = odometry.true_steer(th, np.interp(logs.gps_t_s, logs.odom_t_s, logs.steer_rad))
    say(f"{label}: laser time offset against the GPS (reflectors)")
    v["laser_gps_time_offset_s"] = laser.laser_time_offset(logs, geom, nb, rng, steer_fix)
    v["laser_time_offset_s"] = _quadrature(v["laser_gps_time_offset_s"], v["odom_time_offset_s"], -1.0)
    v["odom_fit_rms_m"] = Estimate(fit.rms_m, math.nan, fit.windows)
    v["odom_nominal_rms_m"] = Estimate(fit.nominal_rms_m, math.nan, fit.windows)
    poly = odometry.reading_polynomial(th, settings.steer_limit_rad)
    return Result(label, {k: v.get(k, NAN) for k in QUANTITIES}, th, poly)


def concatenate(logs: Sequence[SensorLogs]) -> SensorLogs:
    """Several runs on one clock, each shifted to start :data:`JOINT_GAP_S` after the
    previous one ends (same sensors assumed: quanta and beams of the first)."""
    if len(logs) == 1:
        return logs[0]
    parts = []
    shift = 0.0
    for lg in logs:
        t0 = min(float(lg.odom_t_s[0]), float(lg.gps_t_s[0]),
                 float(lg.scan_t_s[0]) if len(lg.scan_t_s) else math.inf)
        parts.append((lg, shift - t0))
        t1 = max(float(lg.odom_t_s[-1]), float(lg.gps_t_s[-1]),
                 float(lg.scan_t_s[-1]) if len(lg.scan_t_s) else -math.inf)
        shift += (t1 - t0) + JOINT_GAP_S
    cat = np.concatenate
    refl = np.unique(np.round(cat([lg.reflectors_xy for lg in logs]), 2), axis=0)
    first = logs[0]
    return replace(
        first,
        name="+".join(lg.name for lg in logs),
        odom_t_s=cat([lg.odom_t_s + s for lg, s in parts]),
        wheel_speed_mps=cat([lg.wheel_speed_mps for lg in logs]),
        steer_rad=cat([lg.steer_rad for lg in logs]),
        gps_t_s=cat([lg.gps_t_s + s for lg, s in parts]),
        gps_xy_m=cat([lg.gps_xy_m for lg in logs]),
        scan_t_s=cat([lg.scan_t_s + s for lg, s in parts]),
        ranges_m=cat([lg.ranges_m for lg in logs]),
        no_return=cat([lg.no_return for lg in logs]),
        intensity=cat([lg.intensity for lg in logs]),
        reflectors_xy=refl,
    )


def calibrate(logs: Sequence[SensorLogs], geom: VehicleGeometry, settings: Settings | None = None,
              progress: Progress | None = None) -> Calibration:
    """Calibrate each run and all runs jointly.

    Raises:
        ValueError: no logs, or a run without enough driving for the odometry fit.
    """
    if not logs:
        raise ValueError("no runs to calibrate")
    s = settings or Settings()
    lengths = (s.window_s, *s.residual_windows_s)
    per_run_windows = [[odometry.make_windows(lg, T, s.min_speed_mps) for T in lengths] for lg in logs]
    results = [calibrate_set(lg.name, lg, w, geom, s, progress)
               for lg, w in zip(logs, per_run_windows, strict=True)]
    if len(logs) == 1:
        return Calibration(results, results[0], s)
    joint_windows = [[w for run in per_run_windows for w in run[i]] for i in range(3)]
    joint = calibrate_set("joint", concatenate(logs), joint_windows, geom, s, progress)
    return Calibration(results, joint, s)
