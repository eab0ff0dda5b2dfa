"""The report's figures (matplotlib, Agg backend), shared by ``natnav report`` and the demo.

- :func:`path_figure`: estimated path vs ground truth, with map landmarks and the
  landmarks observed along the way (world frame, x east / y north, m).
- :func:`errors_figure`: x, y and heading errors against time with the filter's
  +-2 sigma bounds.
- :func:`heading_figure`: estimated heading and ground truth against time (the
  paper's Fig. 9(b)).
- :func:`innovations_figure`: range and bearing innovations of the matched
  landmarks with their 1 and 2 sigma bounds (the paper's Fig. 10(b)), the NIS of
  each update against its chi-square 95 % bound (2 degrees of freedom per matched
  landmark), and landmarks matched per update.

Each returns a ``Figure``; :func:`write_figures` saves them as PNG files.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from scipy.stats import chi2  # noqa: E402

from services.recorder.metrics import Errors, Innovations, Track, Truth  # noqa: E402

#: Probability of the NIS bound drawn.
NIS_BOUND_P = 0.95


def _t0(*stamps: np.ndarray) -> float:
    firsts = [float(s[0]) for s in stamps if len(s)]
    return min(firsts) if firsts else 0.0


def path_figure(
    track: Track,
    truth: Truth,
    map_xy_m: np.ndarray | None = None,
    observed_xy_m: np.ndarray | None = None,
    title: str = "Path",
) -> Figure:
    """Estimated path (line), truth (dots), map (squares), observations (small dots).

    Args:
        map_xy_m: (L, 2) map landmarks, world frame, m; optional.
        observed_xy_m: (O, 2) landmark observations put in the world with the
            estimate, m; optional.
    """
    fig, ax = plt.subplots(figsize=(8, 7))
    if observed_xy_m is not None and len(observed_xy_m):
        ax.scatter(observed_xy_m[:, 0], observed_xy_m[:, 1], s=2, c="0.6", alpha=0.4,
                   label="observed landmarks", zorder=1)
    if map_xy_m is not None and len(map_xy_m):
        ax.scatter(map_xy_m[:, 0], map_xy_m[:, 1], s=30, marker="s", facecolors="none",
                   edgecolors="tab:orange", label="map landmarks", zorder=2)
    if len(truth):
        ax.plot(truth.xy_m[:, 0], truth.xy_m[:, 1], ".", ms=3, c="tab:green",
                label="ground truth", zorder=3)
    if len(track):
        ax.plot(track.pose[:, 0], track.pose[:, 1], "-", lw=1.2, c="tab:blue",
                label="estimate", zorder=4)
        ax.plot(track.pose[0, 0], track.pose[0, 1], "o", c="tab:blue", ms=6)
    ax.set_xlabel("x east [m]")
    ax.set_ylabel("y north [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="best", fontsize=8)
    ax.set_title(title)
    fig.tight_layout()
    return fig


def errors_figure(errors: Errors, title: str = "Errors with 2-sigma bounds") -> Figure:
    """Errors on x, y (m) and heading (deg) against time, with +-2 sigma of the filter."""
    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    t = (errors.stamp_ns.astype(np.float64) - _t0(errors.stamp_ns)) / 1e9
    scale = (1.0, 1.0, 180.0 / np.pi)
    labels = ("x error [m]", "y error [m]", "heading error [deg]")
    for i, ax in enumerate(axes):
        e = errors.err[:, i] * scale[i]
        s = 2.0 * errors.sigma[:, i] * scale[i]
        ax.fill_between(t, -s, s, color="tab:blue", alpha=0.2, label="+-2 sigma")
        ax.plot(t, e, "-", lw=0.8, c="k", label="error")
        ax.axhline(0.0, c="0.5", lw=0.5)
        ax.set_ylabel(labels[i])
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("time [s]")
    axes[0].set_title(title)
    fig.tight_layout()
    return fig


def heading_figure(track: Track, truth: Truth, title: str = "Heading") -> Figure:
    """Estimated heading (line) and ground-truth heading (dots), deg, against time."""
    fig, ax = plt.subplots(figsize=(9, 4))
    t0 = _t0(track.stamp_ns, truth.stamp_ns)
    if len(track):
        ax.plot((track.stamp_ns - t0) / 1e9, np.degrees(np.unwrap(track.pose[:, 2])), "-",
                lw=1.2, c="tab:blue", label="estimate")
    ok = np.isfinite(truth.phi_rad) if len(truth) else np.zeros(0, bool)
    if ok.any():
        ax.plot((truth.stamp_ns[ok] - t0) / 1e9, np.degrees(np.unwrap(truth.phi_rad[ok])), ".",
                ms=3, c="tab:green", label="ground truth")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("heading [deg]")
    ax.grid(True, alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="best", fontsize=8)
    ax.set_title(title)
    fig.tight_layout()
    return fig


def innovations_figure(track: Track, innov: Innovations | None = None,
                       title: str = "Innovations") -> Figure:
    """Range / bearing innovations with 1 and 2 sigma bounds; NIS; landmarks matched."""
    fig, axes = plt.subplots(4, 1, figsize=(9, 10), sharex=True)
    t0 = _t0(track.stamp_ns, innov.stamp_ns if innov is not None else np.zeros(0))
    if innov is not None and len(innov):
        ti = (innov.stamp_ns.astype(np.float64) - t0) / 1e9
        order = np.argsort(ti, kind="stable")
        for k, (ax, scale, label) in enumerate(zip(
                axes[:2], (1.0, 180.0 / np.pi), ("range innovation [m]", "bearing innovation [deg]"),
                strict=True)):
            s = innov.std[order, k] * scale
            ax.plot(ti[order], innov.innov[order, k] * scale, ".", ms=3, c="k", label="innovation")
            for m, style in ((1, ":"), (2, "--")):
                ax.plot(ti[order], m * s, style, lw=0.8, c="tab:red", label=f"+-{m} sigma")
                ax.plot(ti[order], -m * s, style, lw=0.8, c="tab:red")
            ax.set_ylabel(label)
    upd = track.updated & np.isfinite(track.nis) & (track.matched > 0) if len(track) else \
        np.zeros(0, bool)
    t = (track.stamp_ns.astype(np.float64) - t0) / 1e9
    ax, bx = axes[2], axes[3]
    if upd.any():
        # Pose.nis is the mean of `matched` 2-dof NIS values: chi2(2m) / m.
        m = track.matched[upd]
        ax.plot(t[upd], track.nis[upd], ".", ms=3, c="k", label="NIS (mean per landmark)")
        ax.plot(t[upd], chi2.ppf(NIS_BOUND_P, 2 * m) / m, "-", lw=0.8, c="tab:red",
                label=f"chi2 {NIS_BOUND_P:.0%} bound of the mean (2 dof / landmark)")
        ax.set_yscale("log")
        bx.plot(t[upd], track.matched[upd], ".", ms=3, c="tab:blue")
    ax.set_ylabel("NIS")
    bx.set_ylabel("landmarks matched")
    bx.set_xlabel("time [s]")
    for a in axes:
        a.grid(True, alpha=0.3)
        if a.get_legend_handles_labels()[0]:
            a.legend(loc="upper right", fontsize=8)
    axes[0].set_title(title)
    fig.tight_layout()
    return fig


def write_figures(
    out_dir: Path,
    track: Track,
    truth: Truth,
    errors: Errors,
    map_xy_m: np.ndarray | None = None,
    observed_xy_m: np.ndarray | None = None,
    innov: Innovations | None = None,
    dpi: int = 120,
) -> list[Path]:
    """Save ``path.png``, ``heading.png``, ``errors.png`` and ``innovations.png``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    figs = {
        "path.png": path_figure(track, truth, map_xy_m, observed_xy_m),
        "heading.png": heading_figure(track, truth),
        "errors.png": errors_figure(errors),
        "innovations.png": innovations_figure(track, innov),
    }
    paths = []
    for name, fig in figs.items():
        p = out_dir / name
        fig.savefig(p, dpi=dpi)
        plt.close(fig)
        paths.append(p)
    return paths
