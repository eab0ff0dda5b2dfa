"""The paper's figures of a demo run, as PNG files in the output folder.

- ``fig08_09_path.png``: estimated path against ground truth, with the map's landmarks
  and the observations of the run put in the world (Figs. 8-9);
- ``fig10a_errors.png``: x, y and heading errors with their 2-sigma bounds (Fig. 10a);
- ``fig09b_heading.png``: estimated heading against ground truth;
- ``fig10b_innovations.png``: range and bearing innovations with their 1 and 2 sigma
  bounds (Fig. 10b), the NIS of each update with its chi-square bound, and the
  landmarks matched. The Pose stream carries only the NIS of each update, so the
  innovations are recomputed against the map from the pose just before each scan
  (:func:`services.recorder.metrics.innovations`);
- ``fig04_scale_space.png``: the scale-space map of one scan (Fig. 4).

Figs. 8-10 are drawn by :mod:`services.recorder.figures` (shared with ``natnav
report``); Fig. 4 by the extractor's plot code when it is there, else by a small
fallback here.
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

from protocol.messages import Landmarks  # noqa: E402
from services.recorder import figures as rfig  # noqa: E402
from services.recorder.metrics import Errors, Track, Truth, innovations  # noqa: E402

if TYPE_CHECKING:
    from hw_sim.world import World

#: Figure resolution, dots per inch.
DPI = 120


def write_paper_figures(
    out_dir: Path,
    track: Track,
    truth: Truth,
    errors: Errors,
    map_xy_m: np.ndarray,
    map_cov: np.ndarray,
    landmarks: list[Landmarks],
    observed_xy_m: np.ndarray | None,
    scan: tuple[np.ndarray, np.ndarray] | None,
    title: str,
    world: World | None = None,
) -> list[Path]:
    """Write the figures; returns their paths.

    Args:
        track, truth, errors: the localization run and its aligned errors.
        map_xy_m: (L, 2) map landmarks, world frame, m; map_cov: (L, 2, 2), m^2.
        landmarks: the landmark messages of the run (for the innovations).
        observed_xy_m: (O, 2) observations of the run in the world, m (optional).
        scan: ``(ranges_m (N,), bearings_rad (N,))`` of one scan for Fig. 4, or None.
        title: run description for the figure titles.
        world: the simulated world (parked cars, poles, trees, walls) drawn under the
            path, as the paper's Fig. 8; None for real data.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    innov = innovations(
        track, np.array([m.header.stamp_ns for m in landmarks], dtype=np.int64),
        [(np.asarray(m.range_m, float), np.asarray(m.bearing_rad, float),
          np.asarray(m.cov_xy, float)) for m in landmarks],
        map_xy_m, map_cov)
    path_fig = rfig.path_figure(track, truth, map_xy_m, observed_xy_m,
                                title=f"Figs. 8-9: path and landmarks ({title})")
    if world is not None:
        _draw_world(path_fig.axes[0], world)
    figs = {
        "fig08_09_path.png": path_fig,
        "fig09b_heading.png": rfig.heading_figure(track, truth, title=f"Heading ({title})"),
        "fig10a_errors.png": rfig.errors_figure(errors, title=f"Fig. 10a: errors with 2-sigma "
                                                              f"bounds ({title})"),
        "fig10b_innovations.png": rfig.innovations_figure(
            track, innov, title=f"Fig. 10b: innovations with bounds ({title})"),
    }
    paths = []
    for name, fig in figs.items():
        p = out_dir / name
        fig.savefig(p, dpi=DPI)
        plt.close(fig)
        paths.append(p)
    if scan is not None:
        paths.append(scale_space_figure(out_dir / "fig04_scale_space.png", *scan))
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
