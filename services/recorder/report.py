"""``natnav report run.mcap -o DIR``: the metrics table and figures of a recording.

Reads the raw channels of a recording (finished or cut short), decodes the poses,
ground truth, landmarks and map into a :class:`~services.scoring.metrics.RunRecord`
(:func:`extract`), scores it with :func:`services.scoring.metrics.score` and draws
the paper's figures with :func:`services.scoring.figures.write_figures`
(:func:`report`). Writes ``DIR/metrics.md`` (Markdown table), ``DIR/metrics.json``
and ``DIR/path.png``, ``DIR/heading.png``, ``DIR/errors.png``,
``DIR/innovations.png``; prints the table. The metrics are defined in
docs/scoring.md.

The demo records its localization run the same way and reports it through
:func:`report` too.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from protocol import messages as pm
from protocol.errors import DecodeError
from services.recorder import channels as ch
from services.recorder.mcapio import RecordedMessage, read_recording
from services.runtime.command import entry_point
from services.runtime.config import ArgumentParser
from services.scoring.metrics import (
    Observations,
    RunRecord,
    Score,
    Track,
    Truth,
    format_markdown,
    score,
)

if TYPE_CHECKING:
    from hw_sim.world import World

#: Streams a report reads.
REPORT_STREAMS = ("pose", "ground_truth", "landmarks", "map_update")


@dataclass(frozen=True)
class Decoded:
    """The messages of a recording a report reads, decoded, in file order.

    Attributes:
        poses, truth, landmarks: the messages; pose_log_ns: (K,) the recorder's receive
        time of each pose, ns. last_map: the map update of the highest version, or None.
        undecodable: raw messages of those streams that did not decode.
    """

    poses: list[pm.Pose]
    pose_log_ns: np.ndarray
    truth: list[pm.GroundTruth]
    landmarks: list[pm.Landmarks]
    last_map: pm.MapReply | None
    undecodable: int


def decode_messages(messages: Iterable[RecordedMessage]) -> Decoded:
    """Decode the raw pose, ground-truth, landmark and map messages of a recording."""
    poses: list[pm.Pose] = []
    log_ns: list[int] = []
    fixes: list[pm.GroundTruth] = []
    scans: list[pm.Landmarks] = []
    last_map: pm.MapReply | None = None
    bad = 0
    for m in messages:
        if not m.is_raw or m.metadata.get(ch.META_STREAM, "") not in REPORT_STREAMS:
            continue
        try:
            msg: pm.Message = pm.decode(m.data)
        except DecodeError:
            bad += 1
            continue
        if isinstance(msg, pm.Pose):
            poses.append(msg)
            log_ns.append(m.log_time_ns)
        elif isinstance(msg, pm.GroundTruth):
            fixes.append(msg)
        elif isinstance(msg, pm.Landmarks):
            scans.append(msg)
        elif isinstance(msg, pm.MapReply) and (
                last_map is None or msg.map_version >= last_map.map_version):
            last_map = msg
    return Decoded(poses, np.array(log_ns, dtype=np.int64), fixes, scans, last_map, bad)


def truth_of(fixes: list[pm.GroundTruth]) -> Truth:
    """The truth of ``GroundTruth`` messages, in stamp order."""
    fixes = sorted(fixes, key=lambda g: g.header.stamp_ns)
    n = len(fixes)
    return Truth(
        np.array([g.header.stamp_ns for g in fixes], dtype=np.int64),
        np.array([[g.x_m, g.y_m] for g in fixes], dtype=float).reshape(n, 2),
        np.array([g.phi_rad for g in fixes], dtype=float),
        np.array([g.sigma_m for g in fixes], dtype=float),
    )


def record_of(d: Decoded) -> RunRecord:
    """The run record of decoded messages (the map: the last map update, if any)."""
    m = d.last_map
    return RunRecord(
        Track.from_poses(d.poses), truth_of(d.truth), scans=len(d.landmarks),
        observations=Observations.from_landmarks(d.landmarks),
        map_xy_m=np.stack([m.x_m, m.y_m], axis=1) if m is not None else np.zeros((0, 2)),
        map_cov=np.asarray(m.cov_xy, float) if m is not None else np.zeros((0, 2, 2)),
        undecodable=d.undecodable)


def extract(messages: Iterable[RecordedMessage]) -> RunRecord:
    """The run record of a recording's raw messages."""
    return record_of(decode_messages(messages))


def report(record: RunRecord, out_dir: Path, *, header: str = "", command: str = "report",
           title: str = "", paper_names: bool = False, figures: bool = True,
           world: World | None = None, scan: tuple[np.ndarray, np.ndarray] | None = None,
           ) -> tuple[Score, list[Path]]:
    """Score ``record`` and write ``metrics.md``, ``metrics.json`` and the figures into
    ``out_dir``; returns the score and the files written.

    ``metrics.json`` carries every metric and ``command``'s legacy keys; ``title``,
    ``paper_names``, ``world`` and ``scan`` go to
    :func:`services.scoring.figures.write_figures`."""
    s = score(record)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "metrics.md").write_text(header + format_markdown(s))
    (out_dir / "metrics.json").write_text(json.dumps(s.to_json(command), indent=2) + "\n")
    files = [out_dir / "metrics.md", out_dir / "metrics.json"]
    if figures:
        from services.scoring.figures import write_figures  # matplotlib only when drawing

        files += write_figures(out_dir, record, s, title=title, paper_names=paper_names,
                               world=world, scan=scan)
    return s, files


def write_report(recording: Path, out_dir: Path) -> tuple[Score, list[Path]]:
    """Score and draw ``recording`` into ``out_dir``; returns the score and files written."""
    rec = read_recording(recording)
    record = extract(rec.messages)
    header = (f"# natnav report: {recording.name}\n\n"
              f"{'finished' if rec.finished else 'CUT SHORT (recorder did not close it)'}, "
              f"{len(rec.raw())} raw messages, {record.undecodable} undecodable.\n\n")
    return report(record, out_dir, header=header, title=recording.name)


@entry_point("report")
def cli(argv: list[str]) -> int:
    """Entry point of ``natnav report``; returns the exit code."""
    p = ArgumentParser(prog="natnav report", description=__doc__.split("\n\n")[0])
    p.add_argument("recording", type=Path, help="MCAP file written by natnav record")
    p.add_argument("-o", "--out", type=Path, required=True, help="output directory")
    ns = p.parse_args(argv)
    if not ns.recording.is_file():
        sys.stderr.write(f"natnav report: no such file {ns.recording}\n")
        return 2
    s, files = write_report(ns.recording, ns.out)
    sys.stdout.write(format_markdown(s))
    for f in files:
        sys.stdout.write(f"wrote {f}\n")
    if s.values["poses"] == 0:
        sys.stderr.write("natnav report: the recording holds no pose\n")
        return 1
    return 0
