"""The paper's figures of a scored run (matplotlib, Agg backend): the one figure set.

``natnav report``, the demo and ``natnav eval --figures`` draw through
:func:`write_figures`:

- :func:`path_figure` (Figs. 8-9): estimated path vs ground truth, with the map
  landmarks, the landmarks observed along the way and (simulation) the world's
  objects (world frame, x east / y north, m);
- :func:`heading_figure` (Fig. 9b): estimated heading and ground truth against time;
- :func:`errors_figure` (Fig. 10a): x, y and heading errors against time with the
  filter's +-2 sigma bounds;
- :func:`innovations_figure` (Fig. 10b): range and bearing innovations of the matched
  landmarks with their 1 and 2 sigma bounds, the NIS of each update against its
  chi-square 95 % bound (2 degrees of freedom per matched landmark), and landmarks
  matched per update;
- :func:`scale_space_figure` (Fig. 4): the scale-space map of one scan.

File names (:data:`FIGURE_FILES`): the paper's numbering (``fig10a_errors.png``, the
demo) or short names (``errors.png``, ``natnav report``).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from services.scoring.metrics import (  # noqa: E402
    Errors,
    Innovations,
    RunRecord,
    Score,
    Track,
    Truth,
    chi2_quantile,
    observed_world_xy,
)

if TYPE_CHECKING:
    from hw_sim.world import World

#: Figure resolution, dots per inch.
DPI = 120
#: figure -> (paper-numbered file name, short file name).
FIGURE_FILES: dict[str, tuple[str, str]] = {
    "path": ("fig08_09_path.png", "path.png"),
    "heading": ("fig09b_heading.png", "heading.png"),
    "errors": ("fig10a_errors.png", "errors.png"),
    "innovations": ("fig10b_innovations.png", "innovations.png"),
}
SCALE_SPACE_FILE = "fig04_scale_space.png"

#: Probability of the NIS bound drawn.
NIS_BOUND_P = 0.95


def _t0(*stamps: np.ndarray) -> float:
    firsts = [float(s[0]) for s in stamps if len(s)]
    return min(firsts) if firsts else 0.0


def _finish(fig: Figure, ax: Any, xlabel: str, ylabel: str, title: str) -> Figure:
    """Labels, grid, legend (when anything is labelled) and title of a one-axes figure."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="best", fontsize=8)
    ax.set_title(title)
    fig.tight_layout()
    return fig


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
    ax.set_aspect("equal", adjustable="datalim")
    return _finish(fig, ax, "x east [m]", "y north [m]", title)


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
    return _finish(fig, ax, "time [s]", "heading [deg]", title)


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
        ax.plot(t[upd], np.array([chi2_quantile(NIS_BOUND_P, 2 * int(k)) for k in m]) / m, "-", lw=0.8, c="tab:red",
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
    record: RunRecord,
    score: Score,
    *,
    title: str = "",
    paper_names: bool = False,
    world: World | None = None,
    scan: tuple[np.ndarray, np.ndarray] | None = None,
    dpi: int = DPI,
) -> list[Path]:
    """Draw the figures of a scored run into ``out_dir``; returns the files written.

    Args:
        record: the run (track, truth, observations and map when known).
        score: its score (:func:`services.scoring.metrics.score`): the aligned
            errors and the recomputed innovations.
        title: run description for the titles.
        paper_names: name the files after the paper's figures (:data:`FIGURE_FILES`).
        world: the simulated world drawn under the path (as the paper's Fig. 8).
        scan: ``(ranges_m (N,), bearings_rad (N,))`` of one scan for Fig. 4, or None.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    suffix = f" ({title})" if title else ""
    observed = (observed_world_xy(record.track, record.observations)
                if record.observations is not None else None)
    path_fig = path_figure(record.track, record.truth, record.map_xy_m, observed,
                           title=f"Figs. 8-9: path and landmarks{suffix}")
    if world is not None:
        _draw_world(path_fig.axes[0], world)
    figs = {
        "path": path_fig,
        "heading": heading_figure(record.track, record.truth, title=f"Fig. 9b: heading{suffix}"),
        "errors": errors_figure(score.errors,
                                title=f"Fig. 10a: errors with 2-sigma bounds{suffix}"),
        "innovations": innovations_figure(record.track, score.innov,
                                          title=f"Fig. 10b: innovations with bounds{suffix}"),
    }
    paths = []
    for key, fig in figs.items():
        p = out_dir / FIGURE_FILES[key][0 if paper_names else 1]
        fig.savefig(p, dpi=dpi)
        plt.close(fig)
        paths.append(p)
    if scan is not None:
        paths.append(scale_space_figure(out_dir / SCALE_SPACE_FILE, *scan))
    return paths


def _draw_world(ax: Any, world: World) -> None:
    """Outlines of the world's static objects on ``ax`` (light grey, under the data)."""
    for corners in world.car_corners():
        c = np.vstack([corners, corners[:1]])
        ax.plot(c[:, 0], c[:, 1], "-", color="0.75", lw=0.7, zorder=0)
    for x1, y1, x2, y2 in world.lines:
        ax.plot([x1, x2], [y1, y2], "-", color="0.6", lw=1.0, zorder=0)
    for x, y, r in np.vstack([world.poles, world.trees]).reshape(-1, 3):
        ax.add_patch(plt.Circle((x, y), max(r, 0.15), color="0.6", fill=False, zorder=0))


def scale_space_figure(path: Path, ranges_m: np.ndarray, bearings_rad: np.ndarray) -> Path:
    """Fig. 4: the scale-space map of one scan, written to ``path``.

    Drawn by the extractor's plot code (:func:`services.extractor.plot.draw`, which also
    writes the scan overview and the dominant points of the segment next to it, as
    ``fig04_*``), else by a small fallback here.
    """
    from services.extractor.core import DEFAULT_PARAMS, extract

    res = extract(ranges_m, bearings_rad, DEFAULT_PARAMS, want_scale_space=True)
    draw = _extractor_draw()
    if draw is not None:
        written = [Path(p) for p in draw(res, DEFAULT_PARAMS, path.parent, "fig04")]
        spaces = [p for p in written if p.name.endswith("_scalespace.png")]
        if spaces:
            spaces[0].replace(path)
            return path
    spaces_ = res.scale_space or []
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(12, 5))
    ok = np.isfinite(ranges_m)
    ax0.plot(ranges_m[ok] * np.cos(bearings_rad[ok]), ranges_m[ok] * np.sin(bearings_rad[ok]),
             ".", color="0.5", ms=2, label="scan")
    for q in res.points:
        ax0.plot(q.x_m, q.y_m, "r^" if q.kind == "corner" else "bs", ms=5)
    ax0.set_aspect("equal", adjustable="datalim")
    ax0.set_xlabel("x forward (m)")
    ax0.set_ylabel("y left (m)")
    ax0.set_title("scan (laser frame) and dominant points")
    if spaces_:
        seg = max(spaces_, key=lambda sp: len(sp.x_m))
        for sig, sv in zip(seg.sigmas, seg.s_at_scale, strict=True):
            ax1.plot(sv, np.full(len(sv), sig), "k.", ms=2)
        ax1.set_title(f"scale-space map of segment {seg.segment_id} ({seg.length_m:.1f} m)")
    ax1.set_xlabel("s (path length)")
    ax1.set_ylabel("sigma")
    fig.suptitle("Fig. 4: curvature scale space of one scan")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def _extractor_draw() -> Callable[..., list[Any]] | None:
    """The extractor's ``draw(result, params, out_dir, stem)``, if it exists."""
    try:
        mod = importlib.import_module("services.extractor.plot")
    except ImportError:
        return None
    fn = getattr(mod, "draw", None)
    return fn if callable(fn) else None
