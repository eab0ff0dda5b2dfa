"""``natnav css-plot``: the paper's Fig. 4-style scale-space map and Fig. 2-style plot of
the dominant points of a segment, for any scan of an ACFR run (PNG, matplotlib Agg).

    natnav css-plot --data DIR --run 1 --scan K -o out/ [--segment ID] [--unit arc_m]
                    [--vehicle-profile NAME|PATH]

Writes ``scan<K>_overview.png`` (the whole scan, segments and dominant points) and, per
chosen segment, ``scan<K>_seg<ID>_scalespace.png`` (extrema of |kappa| in the s-sigma
plane, dominant points' tracks) and ``scan<K>_seg<ID>_points.png`` (the segment with
its start (square), end (asterisk), points, dominant points, and |kappa|(s) at a few
scales). Without ``--segment`` the segments holding dominant points are drawn (or the
longest one).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from navdata.acfr import AcfrDataError, load_profiled_run
from protocol.errors import DataError, UsageError
from protocol.vehicle import add_vehicle_profile_argument, load_profile
from services.extractor.core import extract
from services.extractor.evaluate import posed_scans
from services.extractor.params import NORMALISED_DEFAULTS, CssParams
from services.extractor.types import ExtractionResult, SegmentScaleSpace
from services.runtime.command import entry_point
from services.runtime.config import ArgumentParser


def _parser() -> argparse.ArgumentParser:
    ap = ArgumentParser(prog="natnav css-plot", description=__doc__.split("\n")[0])
    ap.add_argument("--data", type=Path, default=None, help="data folder (default: the project's ACFR copy)")
    ap.add_argument("--run", type=int, default=1, help="run number (1 or 2)")
    ap.add_argument("--scan", type=int, required=True, help="scan index in the run (0-based)")
    add_vehicle_profile_argument(ap)
    ap.add_argument("-o", "--out", type=Path, default=Path("out"), help="output folder")
    ap.add_argument("--segment", type=int, default=None, help="segment id to draw (default: see above)")
    ap.add_argument("--unit", choices=("arc_m", "normalised"), default="arc_m", help="unit of sigma")
    return ap


@entry_point("css-plot")
def cli(argv: list[str]) -> int:
    """Entry point of ``natnav css-plot``; returns the exit code."""
    args = _parser().parse_args(argv)
    from protocol.paths import DATA_DIR

    data = args.data if args.data is not None else DATA_DIR
    profile = load_profile(args.vehicle_profile)
    try:
        run = posed_scans(load_profiled_run(data, args.run, profile), profile.geometry)
    except (OSError, AcfrDataError) as exc:
        raise DataError(f"cannot read run {args.run}: {exc}", where=str(data)) from exc
    if not 0 <= args.scan < run.t_s.size:
        raise UsageError(f"--scan must be in 0..{run.t_s.size - 1}", where="command line")
    params = CssParams() if args.unit == "arc_m" else NORMALISED_DEFAULTS
    res = extract(run.ranges_m[args.scan], run.angles_rad, params, want_scale_space=True)
    paths = draw(res, params, args.out, f"scan{args.scan}", args.segment)
    for p in paths:
        sys.stdout.write(f"{p}\n")
    return 0 if paths else 1


def _chosen(res: ExtractionResult, segment: int | None) -> list[SegmentScaleSpace]:
    spaces = res.scale_space or []
    if segment is not None:
        return [s for s in spaces if s.segment_id == segment]
    with_points = {q.segment_id for q in res.points if q.kind == "corner"}
    chosen = [s for s in spaces if s.segment_id in with_points]
    if not chosen and spaces:
        chosen = [max(spaces, key=lambda s: s.length_m)]
    return chosen


def draw(res: ExtractionResult, params: CssParams, out_dir: Path, stem: str, segment: int | None = None) -> list[Path]:
    """Write the PNGs for one extraction (with its scale space); returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    paths: list[Path] = []
    unit = "m" if params.sigma_unit == "arc_m" else "normalised s"
    spaces = res.scale_space or []

    fig, ax = plt.subplots(figsize=(7, 6))
    for sp in spaces:
        ax.plot(sp.x_m, sp.y_m, ".-", ms=3, lw=0.6)
        ax.annotate(str(sp.segment_id), (sp.x_m[0], sp.y_m[0]), fontsize=7)
    for q in res.points:
        ax.plot(q.x_m, q.y_m, "k*" if q.kind == "corner" else "ro", ms=9 if q.kind == "corner" else 6)
    ax.plot(0, 0, "k^")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, laser forward)")
    ax.set_ylabel("y (m, laser left)")
    ax.set_title(f"{stem}: curve segments, corners (*) and poles (o)")
    paths.append(out_dir / f"{stem}_overview.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    for sp in _chosen(res, segment):
        pts = [q for q in res.points if q.segment_id == sp.segment_id and q.kind == "corner"]
        fig, ax = plt.subplots(figsize=(7, 4.5))
        for j, sig in enumerate(sp.sigmas):
            ax.plot(sp.s_at_scale[j], np.full(sp.s_at_scale[j].shape, sig), "k.", ms=4)
        for q in pts:
            ax.axvline(q.s, color="r", lw=0.8)
            ax.plot(q.s, q.sigma_identified, "rx", ms=9)
        ax.axhline(params.sigma_tr, color="b", lw=0.6, ls="--", label="sigma_tr")
        ax.set_xlim(0, 1)
        ax.set_xlabel("path length s at sigma_min (normalised)")
        ax.set_ylabel(f"sigma ({unit})")
        ax.set_title(f"scale-space map of |kappa| maxima, segment {sp.segment_id} ({sp.length_m:.2f} m)")
        ax.legend(loc="upper right", fontsize=8)
        paths.append(out_dir / f"{stem}_seg{sp.segment_id}_scalespace.png")
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)

        fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.5))
        a1.plot(sp.x_m, sp.y_m, "k.", ms=4)
        a1.plot(sp.x_m[0], sp.y_m[0], "ks", mfc="none", ms=9)
        a1.plot(sp.x_m[-1], sp.y_m[-1], "k*", ms=9)
        for q in pts:
            a1.plot(q.x_m, q.y_m, "rx", ms=10, mew=2)
        a1.set_aspect("equal", adjustable="datalim")
        a1.set_xlabel("x (m)")
        a1.set_ylabel("y (m)")
        a1.set_title("segment: start (square), end (*), dominant points (x)")
        show = sorted({0, len(sp.sigmas) // 2, len(sp.sigmas) - 1})
        for j in show:
            a2.plot(sp.s_grid, sp.kappa_grid[:, j], lw=1, label=f"sigma={sp.sigmas[j]:.3g}")
            a2.plot(sp.s_at_scale[j], sp.kappa_at_scale[j], "x", ms=6)
        a2.set_xlabel("s")
        a2.set_ylabel("|kappa| (1/m)")
        a2.set_title("smoothed curvature and its extrema")
        a2.legend(fontsize=8)
        fig.tight_layout()
        paths.append(out_dir / f"{stem}_seg{sp.segment_id}_points.png")
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)
    return paths
