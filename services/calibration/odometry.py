"""Odometry calibration against GPS: wheel scale, steering polynomial, time offset.

Model (the paper's Eq. 1 at the rear axle, the laser point as Eq. 2, integrated as
exact arcs): the true steering angle is a cubic of the reading decoded with the
nominal profile, ``g = c0 + c1 r + c2 r^2 + c3 r^3``; the rear-axle speed is
``k ve / (1 - tan(g) y_e / L)`` for the encoder wheel at lateral offset ``y_e``; an
odometry sample stamped ``t`` happened at GPS time ``t + tau``. A speed count covers
the interval after its stamp and a steering reading is an instant, so the steering
over an interval is the mean of its two end readings.

Fit: the run is cut into windows of ``window_s`` seconds in which the vehicle moves;
in each window the dead-reckoned laser track is laid on the GPS fixes by the best
rigid motion (2-D Procrustes, closed form), so a window's unknown start pose never
enters the fit; the six parameters ``[k, c0, c1, c2, c3, tau]`` minimise the robust
(soft-L1, 5 cm) sum of the remaining GPS residuals over all windows (variable
projection). Standard errors: bootstrap over windows.

What is left after the fit (slip, steering play, tyre side-slip) is measured by
re-fitting a free scale and a free steering offset in each window ("batch means"):
their variance across windows of two lengths gives a Gauss-Markov model (std and
correlation time) for the simulator and a white-noise density for the filter.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from protocol.kinematics import arc_increments, axle_speed_mps
from protocol.vehicle import VehicleGeometry
from services.calibration.logs import SensorLogs
from services.calibration.stats import Estimate

#: Parameter names of the fit, in order.
PARAMS = ("speed_scale", "steer_offset_rad", "steer_gain", "steer_quadratic_per_rad",
          "steer_cubic_per_rad2", "odom_time_offset_s")
#: Nominal model (the profile as it is).
NOMINAL = np.array([1.0, 0.0, 1.0, 0.0, 0.0, 0.0])
#: Typical size of each parameter's correction (scales the solver's steps).
_X_SCALE = np.array([0.01, 0.01, 0.01, 0.1, 0.1, 0.05])
#: Robust loss scale of a GPS residual, m.
LOSS_SCALE_M = 0.05
#: GPS fixes within this of a window's ends are not used (room for tau), s.
EDGE_S = 0.3
#: A window counts as moving when this share of its samples is faster than min speed.
MOVING_SHARE = 0.8


@dataclass(frozen=True)
class Window:
    """One fit window: t_s (N,) odometry stamps, dt_s (N,) sample lengths, ve (N,) wheel
    speed, steer (N,) reading; gps_t_s (F,), gps_xy_m (F, 2) fixes inside it."""

    t_s: np.ndarray
    dt_s: np.ndarray
    ve: np.ndarray
    steer: np.ndarray
    gps_t_s: np.ndarray
    gps_xy_m: np.ndarray


def make_windows(logs: SensorLogs, window_s: float, min_speed_mps: float = 0.5,
                 min_fixes: int = 8) -> list[Window]:
    """Non-overlapping windows of ``window_s`` in which the vehicle moves."""
    t = logs.odom_t_s
    if len(t) < 3:
        return []
    dt_all = np.diff(t, append=t[-1] + float(np.median(np.diff(t))))
    moving = np.abs(logs.wheel_speed_mps) > min_speed_mps
    out: list[Window] = []
    t0 = float(t[0])
    step = max(0.5, window_s / 10.0)
    while t0 + window_s <= t[-1]:
        i0, i1 = np.searchsorted(t, [t0, t0 + window_s])
        g = (logs.gps_t_s >= t[i0] + EDGE_S) & (logs.gps_t_s <= t[i1 - 1] - EDGE_S)
        if i1 - i0 > 10 and moving[i0:i1].mean() >= MOVING_SHARE and g.sum() >= min_fixes:
            out.append(Window(t[i0:i1], dt_all[i0:i1], logs.wheel_speed_mps[i0:i1],
                              logs.steer_rad[i0:i1], logs.gps_t_s[g], logs.gps_xy_m[g]))
            t0 += window_s
        else:
            t0 += step
    return out


def true_steer(theta: np.ndarray, reading: np.ndarray) -> np.ndarray:
    """Steering angle (rad) the fitted model gives for readings (any shape)."""
    r = np.asarray(reading, dtype=np.float64)
    return theta[1] + theta[2] * r + theta[3] * r * r + theta[4] * r**3


def dead_reckon(theta: np.ndarray, w: Window, geom: VehicleGeometry) -> tuple[np.ndarray, np.ndarray]:
    """Laser-point track of a window from a zero start pose: ``(t_s (N+1,), xy (N+1, 2))``
    with the times on the GPS clock."""
    g = true_steer(theta, interval_steer(w.steer))
    vc = axle_speed_mps(theta[0] * w.ve, g, geom)
    chord, dphi = arc_increments(vc, g, w.dt_s, geom)
    phi = np.concatenate([[0.0], np.cumsum(dphi)])
    mid = phi[:-1] + 0.5 * dphi
    x = np.concatenate([[0.0], np.cumsum(chord * np.cos(mid))])
    y = np.concatenate([[0.0], np.cumsum(chord * np.sin(mid))])
    c, s = np.cos(phi), np.sin(phi)
    lx = x + geom.laser_ahead_m * c - geom.laser_left_m * s
    ly = y + geom.laser_ahead_m * s + geom.laser_left_m * c
    t = np.concatenate([w.t_s, [w.t_s[-1] + w.dt_s[-1]]]) + theta[5]
    return t, np.column_stack([lx, ly])


def procrustes_residual(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(F, 2) residual of the best rigid 2-D motion of points ``p`` (F, 2) onto ``q``."""
    pc = p - p.mean(axis=0)
    qc = q - q.mean(axis=0)
    h = pc.T @ qc
    ang = math.atan2(h[0, 1] - h[1, 0], h[0, 0] + h[1, 1])
    c, s = math.cos(ang), math.sin(ang)
    return pc @ np.array([[c, s], [-s, c]]) - qc


def window_residuals(theta: np.ndarray, w: Window, geom: VehicleGeometry) -> np.ndarray:
    """(2 F,) GPS residuals of one window after the rigid alignment, m."""
    t, xy = dead_reckon(theta, w, geom)
    p = np.column_stack([np.interp(w.gps_t_s, t, xy[:, 0]), np.interp(w.gps_t_s, t, xy[:, 1])])
    return procrustes_residual(p, w.gps_xy_m).ravel()


@dataclass(frozen=True)
class Batch:
    """Windows stacked for a vectorised residual: (W, N) inputs padded with dt = 0, and
    the fixes flattened with their window index (``owner``)."""

    t_s: np.ndarray
    dt_s: np.ndarray
    ve: np.ndarray
    steer_mid: np.ndarray
    owner: np.ndarray
    gps_t_s: np.ndarray
    gps_xy_m: np.ndarray
    count: np.ndarray

    @classmethod
    def of(cls, windows: list[Window]) -> Batch:
        n = max(len(w.t_s) for w in windows)
        k = len(windows)
        t = np.zeros((k, n))
        dt = np.zeros((k, n))
        ve = np.zeros((k, n))
        st = np.zeros((k, n))
        for i, w in enumerate(windows):
            m = len(w.t_s)
            t[i, :m], dt[i, :m], ve[i, :m], st[i, :m] = w.t_s, w.dt_s, w.ve, interval_steer(w.steer)
            t[i, m:] = w.t_s[-1] + w.dt_s[-1] + 1e-9 * np.arange(1, n - m + 1)
        owner = np.concatenate([np.full(len(w.gps_t_s), i) for i, w in enumerate(windows)])
        return cls(t, dt, ve, st, owner,
                   np.concatenate([w.gps_t_s for w in windows]),
                   np.concatenate([w.gps_xy_m for w in windows]),
                   np.bincount(owner, minlength=k).astype(float))


#: Row offset that makes the stacked window times one increasing sequence, s.
_ROW_SPAN_S = 1e6


def interval_steer(steer: np.ndarray) -> np.ndarray:
    """Steering over each sample interval: the mean of the readings at its two ends
    (a reading is an instant, a speed count covers the interval after its stamp), (..., N)."""
    nxt = np.concatenate([steer[..., 1:], steer[..., -1:]], axis=-1)
    return 0.5 * (steer + nxt)


def batch_residuals(theta: np.ndarray, b: Batch, geom: VehicleGeometry) -> np.ndarray:
    """All windows' GPS residuals after each window's rigid alignment, (2 F,), m."""
    g = true_steer(theta, b.steer_mid)
    vc = axle_speed_mps(theta[0] * b.ve, g, geom)
    chord, dphi = arc_increments(vc, g, b.dt_s, geom)
    zero = np.zeros((len(b.ve), 1))
    phi = np.hstack([zero, np.cumsum(dphi, axis=1)])
    mid = phi[:, :-1] + 0.5 * dphi
    x = np.hstack([zero, np.cumsum(chord * np.cos(mid), axis=1)])
    y = np.hstack([zero, np.cumsum(chord * np.sin(mid), axis=1)])
    c, s = np.cos(phi), np.sin(phi)
    lx = x + geom.laser_ahead_m * c - geom.laser_left_m * s
    ly = y + geom.laser_ahead_m * s + geom.laser_left_m * c
    t = np.hstack([b.t_s, b.t_s[:, -1:] + 1e-3]) + theta[5]
    rows = np.arange(len(t))[:, None] * _ROW_SPAN_S
    tf = (t - t[:, :1] + rows).ravel()
    tq = b.gps_t_s - t[b.owner, 0] + b.owner * _ROW_SPAN_S
    p = np.column_stack([np.interp(tq, tf, lx.ravel()), np.interp(tq, tf, ly.ravel())])
    q = b.gps_xy_m
    k = len(b.count)
    pm = np.column_stack([np.bincount(b.owner, p[:, i], k) for i in (0, 1)]) / b.count[:, None]
    qm = np.column_stack([np.bincount(b.owner, q[:, i], k) for i in (0, 1)]) / b.count[:, None]
    pc, qc = p - pm[b.owner], q - qm[b.owner]
    h00 = np.bincount(b.owner, pc[:, 0] * qc[:, 0], k)
    h01 = np.bincount(b.owner, pc[:, 0] * qc[:, 1], k)
    h10 = np.bincount(b.owner, pc[:, 1] * qc[:, 0], k)
    h11 = np.bincount(b.owner, pc[:, 1] * qc[:, 1], k)
    ang = np.arctan2(h01 - h10, h00 + h11)[b.owner]
    ca, sa = np.cos(ang), np.sin(ang)
    rx = pc[:, 0] * ca - pc[:, 1] * sa - qc[:, 0]
    ry = pc[:, 0] * sa + pc[:, 1] * ca - qc[:, 1]
    return np.column_stack([rx, ry]).ravel()


def residuals(theta: np.ndarray, windows: list[Window], geom: VehicleGeometry) -> np.ndarray:
    """All windows' residuals, concatenated, m."""
    return batch_residuals(theta, Batch.of(windows), geom)


@dataclass(frozen=True)
class OdometryFit:
    """Result of :func:`fit_odometry`: theta (6,) in :data:`PARAMS` order, se (6,) from the
    window bootstrap (NaN without), rms_m of the GPS residuals after the fit,
    nominal_rms_m before it, windows used, boot (B, 6) bootstrap parameter sets."""

    theta: np.ndarray
    se: np.ndarray
    rms_m: float
    nominal_rms_m: float
    windows: int
    boot: np.ndarray

    def estimate(self, name: str) -> Estimate:
        """One parameter as an :class:`Estimate`."""
        i = PARAMS.index(name)
        return Estimate(float(self.theta[i]), float(self.se[i]), self.windows)


def _solve(windows: list[Window], geom: VehicleGeometry, x0: np.ndarray) -> np.ndarray:
    sol = least_squares(batch_residuals, x0, args=(Batch.of(windows), geom), loss="soft_l1",
                        f_scale=LOSS_SCALE_M, x_scale=_X_SCALE)
    return np.asarray(sol.x)


def fit_odometry(windows: list[Window], geom: VehicleGeometry, n_boot: int,
                 rng: np.random.Generator) -> OdometryFit:
    """Fit :data:`PARAMS` on ``windows``; bootstrap ``n_boot`` times over windows.

    Raises:
        ValueError: fewer than 3 windows (not enough driving to fit six parameters).
    """
    if len(windows) < 3:
        raise ValueError(f"only {len(windows)} windows with the vehicle moving: need 3 or more")
    theta = _solve(windows, geom, NOMINAL.copy())
    boot = np.zeros((0, len(PARAMS)))
    if n_boot > 0:
        rows = []
        for _ in range(n_boot):
            pick = rng.integers(0, len(windows), len(windows))
            rows.append(_solve([windows[i] for i in pick], geom, theta.copy()))
        boot = np.array(rows)
    se = boot.std(axis=0) if len(boot) > 1 else np.full(len(PARAMS), math.nan)
    return OdometryFit(theta, se, float(np.sqrt(np.mean(residuals(theta, windows, geom) ** 2))),
                       float(np.sqrt(np.mean(residuals(NOMINAL, windows, geom) ** 2))),
                       len(windows), boot)


# ------------------------------------------------------------------ what the fit leaves


def window_offsets(theta: np.ndarray, windows: list[Window], geom: VehicleGeometry
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Per window, the free scale and steering-offset corrections on top of ``theta``.

    Returns:
        ``(d (W, 2), var (W, 2))``: ``[d_scale, d_offset_rad]`` per window and the
        variance of each from the window's own fit (GPS noise), to be removed.
    """
    d = np.zeros((len(windows), 2))
    var = np.zeros((len(windows), 2))
    for i, w in enumerate(windows):
        def f(p: np.ndarray, w: Window = w) -> np.ndarray:
            th = theta.copy()
            th[0] *= 1.0 + p[0]
            th[1] += p[1]
            return window_residuals(th, w, geom)

        sol = least_squares(f, np.zeros(2), loss="soft_l1", f_scale=LOSS_SCALE_M,
                            x_scale=np.array([0.01, 0.01]))
        d[i] = sol.x
        J = sol.jac
        dof = max(len(sol.fun) - 2 - 3, 1)  # 2 here + 3 of the rigid alignment
        s2 = float(np.sum(sol.fun**2)) / dof
        try:
            var[i] = np.diag(np.linalg.inv(J.T @ J)) * s2
        except np.linalg.LinAlgError:
            var[i] = np.nan
    return d, var


def _g(x: float) -> float:
    """Variance of the mean of a unit Gauss-Markov process over ``x`` correlation times."""
    if x < 1e-6:
        return 1.0
    return 2.0 * (x - 1.0 + math.exp(-x)) / (x * x)


#: Correlation times the Gauss-Markov fit may return, s.
TAU_RANGE_S = (0.25, 30.0)


def gauss_markov_fit(v_short: float, v_long: float, t_short: float, t_long: float
                     ) -> tuple[float, float]:
    """``(std, tau_s)`` of a Gauss-Markov process whose means over ``t_short`` and
    ``t_long`` seconds have variances ``v_short`` and ``v_long``.

    The ratio ``v_short / v_long`` runs from 1 (tau much longer than the windows) to
    ``t_long / t_short`` (white); tau is clipped to :data:`TAU_RANGE_S`.
    """
    if not (v_long > 0 and v_short > 0):
        return 0.0, TAU_RANGE_S[0]
    r = v_short / v_long
    lo, hi = math.log(TAU_RANGE_S[0]), math.log(TAU_RANGE_S[1])
    def ratio(log_tau: float) -> float:
        tau = math.exp(log_tau)
        return _g(t_short / tau) / _g(t_long / tau)
    if r >= ratio(lo):
        tau = TAU_RANGE_S[0]
    elif r <= ratio(hi):
        tau = TAU_RANGE_S[1]
    else:
        a, b = lo, hi  # ratio() falls as tau grows
        for _ in range(60):
            m = 0.5 * (a + b)
            if ratio(m) > r:
                a = m
            else:
                b = m
        tau = math.exp(0.5 * (a + b))
    std = math.sqrt(v_long / _g(t_long / tau))
    return std, tau


@dataclass(frozen=True)
class Residual:
    """A Gauss-Markov model of what the fit leaves, for one quantity.

    std, tau_s: the process (simulator); density: ``2 std^2 tau`` (unit^2 s), its
    white-noise spectral density, which a filter with white control noise must carry;
    each an :class:`Estimate` (bootstrap over windows). var_short / var_long: the
    window-to-window variances that went in (GPS share removed).
    """

    std: Estimate
    tau_s: Estimate
    density: Estimate
    var_short: float
    var_long: float


def residual_models(
    short: tuple[np.ndarray, np.ndarray], long: tuple[np.ndarray, np.ndarray],
    t_short: float, t_long: float, n_boot: int, rng: np.random.Generator,
    hf_var: tuple[float, float] = (math.inf, math.inf), dt_s: float = 0.025,
) -> tuple[Residual, Residual]:
    """Gauss-Markov models of the scale and steering-offset residuals from the per-window
    corrections (:func:`window_offsets`) at two window lengths.

    ``hf_var`` is, per quantity, the white-equivalent variance the second differences
    measure at the sample period ``dt_s`` (in the residual's unit). A Gauss-Markov
    process puts ``density dt / (3 tau^2)`` there, so tau is raised until it takes at
    most half of it: the windows only resolve times of seconds, the second differences
    bound what is faster.
    """
    def variances(d: np.ndarray, var: np.ndarray) -> np.ndarray:
        ok = np.all(np.isfinite(var), axis=1)
        d, var = d[ok], var[ok]
        if len(d) < 3:
            return np.array([math.nan, math.nan])
        return np.maximum(d.var(axis=0, ddof=1) - var.mean(axis=0), 1e-12)

    def models(vs: np.ndarray, vl: np.ndarray) -> np.ndarray:
        out = []
        for j in range(2):
            std, tau = gauss_markov_fit(float(vs[j]), float(vl[j]), t_short, t_long)
            density = 2.0 * std * std * tau
            if math.isfinite(hf_var[j]) and hf_var[j] > 0:
                tau_hf = math.sqrt(2.0 * density * dt_s / (3.0 * hf_var[j]))
                if tau_hf > tau:
                    tau = min(tau_hf, TAU_RANGE_S[1])
                    std = math.sqrt(float(vl[j]) / _g(t_long / tau))
                    density = 2.0 * std * std * tau
            out.append([std, tau, density])
        return np.array(out)

    vs, vl = variances(*short), variances(*long)
    point = models(vs, vl)
    boots = []
    for _ in range(n_boot):
        i = rng.integers(0, len(short[0]), len(short[0]))
        k = rng.integers(0, len(long[0]), len(long[0]))
        boots.append(models(variances(short[0][i], short[1][i]), variances(long[0][k], long[1][k])))
    b = np.array(boots) if boots else np.full((1, 2, 3), math.nan)
    se = np.nanstd(b, axis=0) if len(boots) > 1 else np.full((2, 3), math.nan)
    n = len(long[0])
    res = tuple(
        Residual(Estimate(float(point[j, 0]), float(se[j, 0]), n),
                 Estimate(float(point[j, 1]), float(se[j, 1]), n),
                 Estimate(float(point[j, 2]), float(se[j, 2]), n),
                 float(vs[j]), float(vl[j]))
        for j in range(2)
    )
    return res[0], res[1]


# ------------------------------------------------------------------ derived quantities


def turn_rate_ratio(theta: np.ndarray, reading_rad: float) -> float:
    """True turn rate over the nominal model's at a steering reading: ``tan(g)/tan(r)``."""
    return float(math.tan(float(true_steer(theta, np.array(reading_rad)))) / math.tan(reading_rad))


def reading_polynomial(theta: np.ndarray, limit_rad: float) -> np.ndarray:
    """``[bias, gain, quadratic, cubic]`` of the READING as a cubic of the true angle
    (the inverse of the fit, least squares over +-``limit_rad``): the simulator's
    steering error model."""
    g = np.linspace(-limit_rad, limit_rad, 201)
    r = g.copy()
    for _ in range(50):  # Newton on true_steer(r) = g (monotonic for any sane fit)
        f = true_steer(theta, r) - g
        df = theta[2] + 2.0 * theta[3] * r + 3.0 * theta[4] * r * r
        r = r - f / df
    coef = np.polyfit(g, r, 3)  # highest power first
    return np.array([coef[3], coef[2], coef[1], coef[0]])
