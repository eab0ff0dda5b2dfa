"""``natnav report run.mcap -o DIR``: the metrics table and figures of a recording.

Reads the raw channels of a recording (finished or cut short), decodes the poses,
ground truth, landmarks and map, scores the poses against the truth with
:mod:`services.recorder.metrics` and draws :mod:`services.recorder.figures`. Writes
``DIR/metrics.md`` (Markdown table), ``DIR/metrics.json`` and ``DIR/path.png``,
``DIR/heading.png``, ``DIR/errors.png``, ``DIR/innovations.png``; prints the table.

:func:`extract` (recording -> arrays) is pure apart from decoding, and is what the
demo calls on its own recording.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from protocol import messages as pm
from protocol.errors import DecodeError
from services.recorder import channels as ch
from services.recorder.mcapio import RecordedMessage, read_recording
from services.recorder.metrics import (
    Metrics,
    Track,
    Truth,
    align,
    format_table,
    innovations,
    summarize,
)


@dataclass(frozen=True)
class RunData:
    """What a report needs from a recording.

    Attributes:
        track: the localizer's poses. truth: the ground truth.
        map_xy_m: (L, 2) landmarks of the last map update (empty if none); map_cov:
            (L, 2, 2) their covariances.
        observed_xy_m: (O, 2) landmark observations in the world frame, placed with
            the estimate interpolated at each scan's stamp.
        scan_stamp_ns: (S,) stamps of the landmark messages; scan_obs: per message,
            (range_m, bearing_rad, cov_xy) in the laser frame.
        undecodable: raw messages that did not decode.
    """

    track: Track
    truth: Truth
    map_xy_m: np.ndarray
    map_cov: np.ndarray
    observed_xy_m: np.ndarray
    scan_stamp_ns: np.ndarray
    scan_obs: list[tuple[np.ndarray, np.ndarray, np.ndarray]]
    undecodable: int


def _track(poses: list[pm.Pose]) -> Track:
    poses.sort(key=lambda p: p.header.stamp_ns)
    n = len(poses)
    return Track(
        np.array([p.header.stamp_ns for p in poses], dtype=np.int64),
        np.array([[p.x_m, p.y_m, p.phi_rad] for p in poses], dtype=float).reshape(n, 3),
        np.array([p.cov for p in poses], dtype=float).reshape(n, 3, 3),
        np.array([p.status for p in poses], dtype=object),
        np.array([p.updated for p in poses], dtype=bool),
        np.array([p.nis for p in poses], dtype=float),
        np.array([p.matched for p in poses], dtype=np.int64),
    )


def _truth(fixes: list[pm.GroundTruth]) -> Truth:
    fixes.sort(key=lambda g: g.header.stamp_ns)
    n = len(fixes)
    return Truth(
        np.array([g.header.stamp_ns for g in fixes], dtype=np.int64),
        np.array([[g.x_m, g.y_m] for g in fixes], dtype=float).reshape(n, 2),
        np.array([g.phi_rad for g in fixes], dtype=float),
        np.array([g.sigma_m for g in fixes], dtype=float),
    )


def landmarks_to_world(track: Track, scans: list[pm.Landmarks]) -> np.ndarray:
    """(O, 2) laser-frame landmark positions put in the world with the estimate at each
    scan's stamp (scans outside the track's span are skipped)."""
    if len(track) == 0:
        return np.zeros((0, 2))
    te = track.stamp_ns.astype(np.float64)
    phi_u = np.unwrap(track.pose[:, 2])
    out = []
    for lm in scans:
        t = float(lm.header.stamp_ns)
        if not te[0] <= t <= te[-1] or len(lm) == 0:
            continue
        x = np.interp(t, te, track.pose[:, 0])
        y = np.interp(t, te, track.pose[:, 1])
        phi = np.interp(t, te, phi_u)
        c, s = math.cos(phi), math.sin(phi)
        lx = lm.x_m.astype(float)
        ly = lm.y_m.astype(float)
        out.append(np.stack([x + c * lx - s * ly, y + s * lx + c * ly], axis=1))
    return np.concatenate(out) if out else np.zeros((0, 2))


def extract(messages: Iterable[RecordedMessage]) -> RunData:
    """Decode the raw pose, ground-truth, landmark and map messages of a recording."""
    poses: list[pm.Pose] = []
    fixes: list[pm.GroundTruth] = []
    scans: list[pm.Landmarks] = []
    last_map: pm.MapReply | None = None
    bad = 0
    for m in messages:
        if not m.is_raw:
            continue
        stream = m.metadata.get(ch.META_STREAM, "")
        if stream not in ("pose", "ground_truth", "landmarks", "map_update"):
            continue
        try:
            msg: pm.Message = pm.decode(m.data)
        except DecodeError:
            bad += 1
            continue
        if isinstance(msg, pm.Pose):
            poses.append(msg)
        elif isinstance(msg, pm.GroundTruth):
            fixes.append(msg)
        elif isinstance(msg, pm.Landmarks):
            scans.append(msg)
        elif isinstance(msg, pm.MapReply) and (
                last_map is None or msg.map_version >= last_map.map_version):
            last_map = msg
    track = _track(poses)
    map_xy = (np.stack([last_map.x_m, last_map.y_m], axis=1) if last_map is not None
              else np.zeros((0, 2)))
    map_cov = last_map.cov_xy if last_map is not None else np.zeros((0, 2, 2))
    scans.sort(key=lambda lm: lm.header.stamp_ns)
    return RunData(
        track, _truth(fixes), map_xy, map_cov, landmarks_to_world(track, scans),
        np.array([lm.header.stamp_ns for lm in scans], dtype=np.int64),
        [(lm.range_m.astype(float), lm.bearing_rad.astype(float), lm.cov_xy.astype(float))
         for lm in scans],
        bad)


def write_report(recording: Path, out_dir: Path) -> tuple[Metrics, list[Path]]:
    """Score and draw ``recording`` into ``out_dir``; returns the metrics and files written."""
    from services.recorder.figures import write_figures  # matplotlib only when drawing

    rec = read_recording(recording)
    data = extract(rec.messages)
    errors = align(data.track, data.truth)
    innov = innovations(data.track, data.scan_stamp_ns, data.scan_obs, data.map_xy_m,
                        data.map_cov)
    metrics = summarize(data.track, errors, innov)
    out_dir.mkdir(parents=True, exist_ok=True)
    table = format_table(metrics)
    header = (f"# natnav report: {recording.name}\n\n"
              f"{'finished' if rec.finished else 'CUT SHORT (recorder did not close it)'}, "
              f"{len(rec.raw())} raw messages, {data.undecodable} undecodable.\n\n")
    (out_dir / "metrics.md").write_text(header + table)
    (out_dir / "metrics.json").write_text(json.dumps(
        {k: (v if math.isfinite(v) else None) for k, v in metrics.values.items()}, indent=2))
    figs = write_figures(out_dir, data.track, data.truth, errors, data.map_xy_m,
                         data.observed_xy_m, innov)
    return metrics, [out_dir / "metrics.md", out_dir / "metrics.json", *figs]


def cli(argv: list[str]) -> int:
    """Entry point of ``natnav report``; returns the exit code."""
    p = argparse.ArgumentParser(prog="natnav report", description=__doc__.split("\n\n")[0])
    p.add_argument("recording", type=Path, help="MCAP file written by natnav record")
    p.add_argument("-o", "--out", type=Path, required=True, help="output directory")
    ns = p.parse_args(argv)
    if not ns.recording.is_file():
        sys.stderr.write(f"natnav report: no such file {ns.recording}\n")
        return 2
    metrics, files = write_report(ns.recording, ns.out)
    sys.stdout.write(format_table(metrics))
    for f in files:
        sys.stdout.write(f"wrote {f}\n")
    if metrics.values.get("poses", 0) == 0:
        sys.stderr.write("natnav report: the recording holds no pose\n")
        return 1
    return 0
