"""``natnav calibrate``: fit the vehicle's odometry, laser and GPS errors from runs with
RTK GPS, and write what the filter and the simulator need.

Examples::

    natnav calibrate --data data/acfr-carpark-2001            # runs 1 and 2, table
    natnav calibrate --data data/acfr-carpark-2001 --json     # one JSON object on stdout
    natnav sim --offline -o run.npz --scenario calibration_drive
    natnav calibrate --run-file run.npz --profile acfr_ute    # a simulated run

Every value is fitted on each run and on all runs jointly, with a bootstrap standard
error; the "spread" column is the largest minus the smallest per-run value (the
honest uncertainty when it exceeds the SEs: runs differ more than noise says).

It writes, into --out (default out/calibration):

  <profile>_calibrated.toml  vehicle profile with the fitted wheel scale, steering
                             polynomial and laser time offset (use it with
                             --vehicle-profile)
  localizer_noise.toml       the localizer's process noise for that profile
  sensors.toml               a hw_sim sensor block ([scenario] sensors = "PATH"): the
                             errors of the real vehicle against the NOMINAL profile
  calibration.json           everything, as --json prints it

How each value is estimated: docs/calibration.md.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from protocol.errors import NatnavError
from protocol.vehicle import load_profile, profile_path
from services.calibration import outputs
from services.calibration.core import Calibration, Settings, calibrate
from services.calibration.logs import SensorLogs, geometry_for, logs_from_run
from services.runtime.command import entry_point
from services.runtime.config import ArgumentParser


class CalibrateError(NatnavError, ValueError):
    """A user error of ``natnav calibrate`` (printed as one line, exit status 2)."""


def _parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="natnav calibrate", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    src = p.add_argument_group("source (one of)")
    src.add_argument("--data", default=None, metavar="DIR",
                     help="folder in the layout of data/acfr-carpark-2001 (runN_ute.csv, "
                          "runN_laser.npz, runN_gps.csv, optional survey_points.csv)")
    src.add_argument("--run-file", action="append", default=[], metavar="NPZ",
                     help="a run saved by `natnav sim --offline -o` (repeatable)")
    p.add_argument("--runs", default=None,
                   help="comma-separated run numbers in --data (default: every runN found)")
    p.add_argument("--profile", default="acfr_ute",
                   help="NOMINAL vehicle profile the logs are decoded with (name or path; "
                        "default acfr_ute)")
    p.add_argument("--encoder-wheel", default="", choices=("", "rear_left", "rear_right"),
                   help="where the encoder sits (default: the profile's encoder_side)")
    p.add_argument("--out", default="out/calibration", metavar="DIR",
                   help="folder for the written files (default out/calibration)")
    p.add_argument("--no-write", action="store_true", help="print only, write no file")
    p.add_argument("--name", default=None,
                   help="name of the sensor block (default: the data folder's name)")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.add_argument("--markdown", action="store_true",
                   help="print the table as markdown (as in docs/calibration.md)")
    d = Settings()
    p.add_argument("--bootstrap", type=int, default=d.n_boot, metavar="N",
                   help=f"bootstrap resamples for every standard error (default {d.n_boot}; "
                        "0 = none, fastest)")
    p.add_argument("--window", type=float, default=d.window_s, metavar="S",
                   help=f"odometry fit window, s (default {d.window_s:g})")
    p.add_argument("--seed", type=int, default=d.seed, help="bootstrap seed (default 0)")
    return p


def _load(args: argparse.Namespace) -> tuple[list[SensorLogs], str]:
    profile = load_profile(args.profile)
    from hw_sim.dataset import load_dataset
    from hw_sim.sim import Run

    logs: list[SensorLogs] = []
    if args.data and args.run_file:
        raise CalibrateError("give --data or --run-file, not both")
    if args.data:
        root = Path(args.data)
        if not root.is_dir():
            raise CalibrateError(f"--data {root}: not a folder")
        if args.runs:
            try:
                numbers = [int(x) for x in args.runs.split(",") if x.strip()]
            except ValueError as e:
                raise CalibrateError(f"--runs {args.runs!r}: expected numbers like 1,2") from e
        else:
            numbers = sorted(int(p.name[3:-8]) for p in root.glob("run*_ute.csv")
                             if p.name[3:-8].isdigit())
        if not numbers:
            raise CalibrateError(f"--data {root}: no runN_ute.csv found")
        for n in numbers:
            run = load_dataset(root, n, str(profile_path(args.profile)))
            logs.append(logs_from_run(run, profile, f"run{n}"))
        source = f"{root.as_posix()} runs {', '.join(map(str, numbers))}"
    elif args.run_file:
        for i, f in enumerate(args.run_file):
            try:
                run = Run.load(f)
            except (OSError, KeyError, ValueError) as e:
                raise CalibrateError(f"--run-file {f}: cannot read a run: {e}") from e
            logs.append(logs_from_run(run, profile, f"file{i + 1}"))
        source = ", ".join(args.run_file)
    else:
        raise CalibrateError("give --data DIR or --run-file NPZ (see --help)")
    return logs, source


def _write(cal: Calibration, args: argparse.Namespace, source: str) -> list[Path]:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    profile = load_profile(args.profile)
    text = profile_path(args.profile).read_text(encoding="utf-8")
    name = args.name or (Path(args.data).name.replace("-", "_") if args.data else "calibrated")
    files = {
        out / f"{profile.name}_calibrated.toml":
            outputs.calibrated_profile(text, profile, cal, source),
        out / "localizer_noise.toml": outputs.localizer_noise(cal, source),
        out / "sensors.toml": outputs.sensor_block(cal, name, source),
        out / "calibration.json": json.dumps(outputs.to_json(cal), indent=1) + "\n",
    }
    for path, body in files.items():
        path.write_text(body, encoding="utf-8")
    return list(files)


@entry_point("calibrate")
def cli(argv: list[str]) -> int:
    """Entry point; returns the exit status (2 on a user error: one line on stderr)."""
    args = _parser().parse_args(argv)
    t0 = time.monotonic()

    def progress(msg: str) -> None:
        print(f"calibrate: [{time.monotonic() - t0:5.1f} s] {msg}", file=sys.stderr, flush=True)

    if args.bootstrap < 0 or args.window <= 0:
        raise CalibrateError("--bootstrap must be >= 0 and --window > 0")
    logs, source = _load(args)
    progress(f"{len(logs)} run(s) from {source}")
    profile = load_profile(args.profile)
    geom = geometry_for(profile, args.encoder_wheel)
    settings = Settings(window_s=args.window, n_boot=args.bootstrap, seed=args.seed)
    try:
        cal = calibrate(logs, geom, settings, progress)
    except NatnavError:
        raise
    except ValueError as e:
        raise CalibrateError(str(e)) from e
    written = [] if args.no_write else _write(cal, args, source)
    for p in written:
        progress(f"wrote {p}")
    if args.json:
        doc = outputs.to_json(cal)
        doc["written"] = [str(p) for p in written]
        print(json.dumps(doc))
    elif args.markdown:
        print(outputs.markdown_table(cal))
    else:
        print(outputs.table(cal))
    return 0
