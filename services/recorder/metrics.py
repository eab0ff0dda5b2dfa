"""Localization scores of an estimated track against ground truth (pure).

Shared by ``natnav report`` and the demo: give :func:`align` the estimate and the
truth as arrays (no I/O, no clock) and :func:`summarize` returns the metrics table.

Conventions: poses are of the laser point in the world frame (x east, y north, phi
CCW from east); stamps are ns on the sensors' clock; the estimate is interpolated
at the truth stamps inside its time span (linearly, heading unwrapped first; the
covariance element-wise, which keeps it positive semi-definite). Errors are
``estimate - truth``.

Consistency: ``within_2sigma_*`` is the share of truth samples whose error on that
axis is within two standard deviations of the estimate (0.954 for a consistent
Gaussian filter); NEES is the normalised estimation error squared
``e^T P^-1 e`` (mean 2 for position, 3 for the full pose when consistent); NIS is
the normalised innovation squared the localizer reports with each update.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.stats import chi2

from protocol.pose2d import wrap_angles as wrap_rad  # the one home; old name kept

#: Share of a Gaussian within +-2 sigma on one axis.
TWO_SIGMA_SHARE = 0.9544997361036416
#: Two-sided probability of the chi-square consistency bands.
NEES_BAND_P = 0.95


@dataclass(frozen=True)
class Track:
    """Estimated poses, K samples in stamp order.

    Attributes:
        stamp_ns: (K,) int64. pose: (K, 3) x_m, y_m, phi_rad. cov: (K, 3, 3).
        status: (K,) str (``tracking``, ``dead_reckoning``, ``lost``, ...).
        updated: (K,) bool, True for poses right after a landmark update.
        nis: (K,) float, NaN when no update. matched: (K,) int landmarks matched.
    """

    stamp_ns: np.ndarray
    pose: np.ndarray
    cov: np.ndarray
    status: np.ndarray
    updated: np.ndarray
    nis: np.ndarray
    matched: np.ndarray

    def __len__(self) -> int:
        return len(self.stamp_ns)


@dataclass(frozen=True)
class Truth:
    """Ground truth of the laser point, N samples in stamp order.

    Attributes:
        stamp_ns: (N,) int64. xy_m: (N, 2). phi_rad: (N,) NaN where unknown.
        sigma_m: (N,) 1-sigma accuracy of the truth itself, m.
    """

    stamp_ns: np.ndarray
    xy_m: np.ndarray
    phi_rad: np.ndarray
    sigma_m: np.ndarray

    def __len__(self) -> int:
        return len(self.stamp_ns)


@dataclass(frozen=True)
class Errors:
    """Estimate minus truth at the M truth stamps inside the estimate's span.

    Attributes:
        stamp_ns: (M,). err: (M, 3) ex_m, ey_m, ephi_rad (NaN where truth heading is
        unknown). sigma: (M, 3) estimate standard deviations on x, y, phi.
        nees_pos: (M,) 2-dof position NEES. nees_pose: (M,) 3-dof NEES (NaN where the
        heading is unknown).
    """

    stamp_ns: np.ndarray
    err: np.ndarray
    sigma: np.ndarray
    nees_pos: np.ndarray
    nees_pose: np.ndarray

    def __len__(self) -> int:
        return len(self.stamp_ns)


def align(track: Track, truth: Truth) -> Errors:
    """Errors of ``track`` at the stamps of ``truth`` (see the module doc)."""
    if len(track) == 0 or len(truth) == 0:
        e = np.zeros((0, 3))
        return Errors(np.zeros(0, np.int64), e, e.copy(), np.zeros(0), np.zeros(0))
    te = track.stamp_ns.astype(np.float64)
    tg = truth.stamp_ns.astype(np.float64)
    inside = (tg >= te[0]) & (tg <= te[-1])
    t = tg[inside]
    x = np.interp(t, te, track.pose[:, 0])
    y = np.interp(t, te, track.pose[:, 1])
    phi = np.interp(t, te, np.unwrap(track.pose[:, 2]))
    cov = np.empty((len(t), 3, 3))
    for i in range(3):
        for j in range(3):
            cov[:, i, j] = np.interp(t, te, track.cov[:, i, j])
    err = np.stack([x - truth.xy_m[inside, 0], y - truth.xy_m[inside, 1],
                    wrap_rad(phi - truth.phi_rad[inside])], axis=1)
    sigma = np.sqrt(np.clip(np.diagonal(cov, axis1=1, axis2=2), 0.0, None))
    nees_pos = np.einsum("ni,nij,nj->n", err[:, :2], np.linalg.pinv(cov[:, :2, :2]), err[:, :2])
    has_phi = np.isfinite(err[:, 2])
    nees_pose = np.full(len(t), np.nan)
    if has_phi.any():
        e3 = err[has_phi]
        nees_pose[has_phi] = np.einsum("ni,nij,nj->n", e3, np.linalg.pinv(cov[has_phi]), e3)
    return Errors(truth.stamp_ns[inside], err, sigma, nees_pos, nees_pose)


@dataclass(frozen=True)
class Innovations:
    """Range and bearing innovations of the landmarks matched to the map, J samples.

    Attributes:
        stamp_ns: (J,) scan stamps. innov: (J, 2) observed minus predicted range (m)
        and bearing (rad, wrapped). std: (J, 2) sqrt of the diagonal of the innovation
        covariance S = H P H^T + H_m P_m H_m^T + R.
    """

    stamp_ns: np.ndarray
    innov: np.ndarray
    std: np.ndarray

    def __len__(self) -> int:
        return len(self.stamp_ns)


def _prior_index(track: Track, t_ns: int) -> int:
    """Index of the last pose at or before ``t_ns`` that is not the result of an update
    at ``t_ns`` itself (the prior of that scan's update); -1 if none."""
    i = int(np.searchsorted(track.stamp_ns, t_ns, side="right")) - 1
    while i >= 0 and track.stamp_ns[i] == t_ns and track.updated[i]:
        i -= 1
    return i


def innovations(
    track: Track,
    scan_stamp_ns: np.ndarray,
    scan_obs: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
    map_xy_m: np.ndarray,
    map_cov: np.ndarray | None = None,
    gate_probability: float = 0.99,
) -> Innovations:
    """Innovations of each scan's landmarks against the map, from the prior pose.

    Recomputes what the localizer's update saw (the wire carries only its NIS): for
    each scan, the estimate just before it (see :func:`_prior_index`) predicts the
    range and bearing of every map landmark (the paper's Eq. 3, laser point pose);
    each observation is matched to the landmark of smallest Mahalanobis distance if
    that distance passes the chi-square (2 dof) ``gate_probability`` gate.

    Args:
        track: the estimate.
        scan_stamp_ns: (S,) stamp of each scan.
        scan_obs: per scan, ``(range_m (M,), bearing_rad (M,), cov_xy (M, 2, 2))`` in
            the laser frame.
        map_xy_m: (L, 2) map landmarks, world frame, m. map_cov: (L, 2, 2) or None (0).
        gate_probability: association gate.
    """
    gate = float(chi2.ppf(gate_probability, 2))
    stamps: list[int] = []
    nus: list[np.ndarray] = []
    stds: list[np.ndarray] = []
    if len(track) == 0 or len(map_xy_m) == 0:
        z = np.zeros((0, 2))
        return Innovations(np.zeros(0, np.int64), z, z.copy())
    pm_cov = np.zeros((len(map_xy_m), 2, 2)) if map_cov is None else np.asarray(map_cov, float)
    for t, (rng, brg, cov_xy) in zip(scan_stamp_ns, scan_obs, strict=True):
        i = _prior_index(track, int(t))
        if i < 0 or len(rng) == 0:
            continue
        x, y, phi = track.pose[i]
        P = track.cov[i]
        dx = map_xy_m[:, 0] - x
        dy = map_xy_m[:, 1] - y
        q = dx * dx + dy * dy
        r_hat = np.sqrt(q)
        b_hat = wrap_rad(np.arctan2(dy, dx) - phi)
        # H wrt (x, y, phi) and wrt the landmark (xm, ym), per map landmark: (L, 2, 3), (L, 2, 2).
        H = np.zeros((len(q), 2, 3))
        H[:, 0, 0], H[:, 0, 1] = -dx / r_hat, -dy / r_hat
        H[:, 1, 0], H[:, 1, 1], H[:, 1, 2] = dy / q, -dx / q, -1.0
        Hm = -H[:, :, :2]
        base = H @ P @ H.transpose(0, 2, 1) + Hm @ pm_cov @ Hm.transpose(0, 2, 1)
        for r, b, c in zip(rng, brg, cov_xy, strict=True):
            r, b = float(r), float(b)
            lx, ly = r * math.cos(b), r * math.sin(b)
            J = np.array([[lx / r, ly / r], [-ly / (r * r), lx / (r * r)]])
            R = J @ np.asarray(c, float) @ J.T
            S = base + R
            nu = np.stack([r - r_hat, wrap_rad(b - b_hat)], axis=1)
            d2 = np.einsum("li,lij,lj->l", nu, np.linalg.inv(S), nu)
            k = int(np.argmin(d2))
            if d2[k] <= gate:
                stamps.append(int(t))
                nus.append(nu[k])
                stds.append(np.sqrt(np.diag(S[k])))
    if not stamps:
        z = np.zeros((0, 2))
        return Innovations(np.zeros(0, np.int64), z, z.copy())
    return Innovations(np.array(stamps, np.int64), np.array(nus), np.array(stds))


def _share(mask: np.ndarray) -> float:
    return float(mask.mean()) if mask.size else float("nan")


def _rms(v: np.ndarray) -> float:
    v = v[np.isfinite(v)]
    return float(np.sqrt(np.mean(v**2))) if v.size else float("nan")


def nees_band(dof: int, n: int, p: float = NEES_BAND_P) -> tuple[float, float]:
    """Two-sided ``p`` band of the MEAN of ``n`` chi-square(dof) samples (Bar-Shalom)."""
    if n <= 0:
        return (float("nan"), float("nan"))
    lo = chi2.ppf((1.0 - p) / 2.0, dof * n) / n
    hi = chi2.ppf((1.0 + p) / 2.0, dof * n) / n
    return (float(lo), float(hi))


@dataclass(frozen=True)
class Metrics:
    """The metrics table: ``values`` name -> number, ``units`` name -> unit text."""

    values: dict[str, float] = field(default_factory=dict)
    units: dict[str, str] = field(default_factory=dict)


def summarize(track: Track, errors: Errors, innov: Innovations | None = None) -> Metrics:
    """The metrics table of a track and its errors.

    Rows: position error (RMS, 95th percentile, max), heading error RMS, share within
    2 sigma per axis, mean NEES (position, pose) with their 95 % bands, mean NIS per
    degree of freedom, time per status, updates and matched landmarks; with
    ``innov``, the share of range and bearing innovations within 2 sigma.
    """
    v: dict[str, float] = {}
    u: dict[str, str] = {}

    def put(name: str, value: float, unit: str = "") -> None:
        v[name] = float(value)
        u[name] = unit

    pos = np.hypot(errors.err[:, 0], errors.err[:, 1]) if len(errors) else np.zeros(0)
    put("truth_samples", len(errors))
    put("rms_pos_m", _rms(pos), "m")
    put("p95_pos_m", float(np.percentile(pos, 95)) if pos.size else float("nan"), "m")
    put("max_pos_m", float(pos.max()) if pos.size else float("nan"), "m")
    put("rms_heading_deg", math.degrees(_rms(errors.err[:, 2])), "deg")
    for i, axis in enumerate(("x", "y", "phi")):
        ok = np.isfinite(errors.err[:, i])
        put(f"within_2sigma_{axis}",
            _share(np.abs(errors.err[ok, i]) <= 2.0 * errors.sigma[ok, i]), "share")
    n_pos = int(np.isfinite(errors.nees_pos).sum())
    put("mean_nees_pos", float(np.nanmean(errors.nees_pos)) if n_pos else float("nan"))
    lo, hi = nees_band(2, n_pos)
    put("nees_pos_band_lo", lo)
    put("nees_pos_band_hi", hi)
    n_pose = int(np.isfinite(errors.nees_pose).sum())
    put("mean_nees_pose", float(np.nanmean(errors.nees_pose)) if n_pose else float("nan"))
    # NIS per degree of freedom: Pose.nis is the mean over the matched landmarks of each
    # one's 2-dof (range, bearing) NIS, weighted here by the landmarks behind it.
    upd = track.updated & np.isfinite(track.nis) & (track.matched > 0) if len(track) else \
        np.zeros(0, bool)
    matched = track.matched[upd].astype(np.float64)
    put("updates", int(upd.sum()))
    put("mean_nis_per_dof", float(np.sum(track.nis[upd] * matched) / (2.0 * np.sum(matched)))
        if upd.any() else float("nan"))
    put("matched_per_update", float(track.matched[upd].mean()) if upd.any() else float("nan"))
    if len(track) > 1:
        dt = np.diff(track.stamp_ns.astype(np.float64), append=float(track.stamp_ns[-1])) / 1e9
        put("duration_s", (float(track.stamp_ns[-1]) - float(track.stamp_ns[0])) / 1e9, "s")
        for s in ("tracking", "dead_reckoning", "lost"):
            put(f"{s}_s", float(dt[track.status == s].sum()), "s")
    else:
        put("duration_s", 0.0, "s")
    put("poses", len(track))
    if innov is not None:
        put("innovations", len(innov))
        put("innov_within_2sigma_range",
            _share(np.abs(innov.innov[:, 0]) <= 2.0 * innov.std[:, 0]), "share")
        put("innov_within_2sigma_bearing",
            _share(np.abs(innov.innov[:, 1]) <= 2.0 * innov.std[:, 1]), "share")
    return Metrics(v, u)


def format_table(m: Metrics) -> str:
    """The metrics as a Markdown table (name | value | unit)."""
    lines = ["| metric | value | unit |", "| --- | ---: | --- |"]
    for name, value in m.values.items():
        text = "nan" if not math.isfinite(value) else (
            f"{int(value)}" if value == int(value) and abs(value) < 1e12 and
            not name.startswith(("within", "mean", "rms", "p95", "max", "nees")) else f"{value:.4g}")
        lines.append(f"| {name} | {text} | {m.units.get(name, '')} |")
    return "\n".join(lines) + "\n"
