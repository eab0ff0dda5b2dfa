"""``natnav sim``: run the simulated vehicle (or replay the ACFR logs) on the real wire protocols.

Examples::

    natnav sim --scenario hw_sim/scenarios/paper_trial.toml --can slcan --laser pty
    natnav sim --can virtual --laser udp:5600 --clock scaled:4 --truth none
    natnav sim --dataset data/acfr-carpark-2001 --run 2 --can slcan --laser pty
    natnav sim --offline -o run.npz --scenario figure_eight

Where each stream is served is printed first (``hw_sim: can slcan /dev/pts/7``), then
one ``hw_sim: ready {json}`` line that tools can parse; a summary JSON line ends the run.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import signal
import sys
import threading
from collections.abc import Sequence
from types import FrameType
from typing import Any, cast

from hw_sim.clock import ClockMode, Pacer
from hw_sim.errors import HwSimError
from hw_sim.scenario import LMS_SCAN_RATES_HZ, Scenario, load_scenario
from hw_sim.sim import Run, simulate
from hw_sim.transports.base import ByteSink, CanSink
from hw_sim.transports.factory import open_can_sink, open_laser_sink
from protocol.vehicle import DEFAULT_PROFILE, add_vehicle_profile_argument
from services.runtime.command import entry_point
from services.runtime.config import ArgumentParser


def _parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="natnav sim", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    src = p.add_argument_group("source (one of)")
    src.add_argument("--scenario", default=None,
                     help="scenario TOML file or shipped name (default: paper_trial)")
    src.add_argument("--dataset", default=None, help="folder in the ACFR car-park layout")
    src.add_argument("--run", type=int, default=1, help="run number in --dataset (default 1)")
    src.add_argument("--run-file", default=None, help="a run saved with --offline (NPZ)")
    p.add_argument("--seed", type=int, default=None,
                   help="sensor-noise seed (the world stays as the file builds it)")
    add_vehicle_profile_argument(p, default=None,
                                 default_text="the scenario's [vehicle] profile; acfr_ute for --dataset")
    p.add_argument("--world-seed", type=int, default=None,
                   help="rebuild the world (parking jitter) and all noise from this seed")
    p.add_argument("--phase", default="mapping", choices=("mapping", "localization"),
                   help="mapping: the world as built (default); localization: with the "
                        "scenario's [world.changes] (cars gone, new, re-parked; extra movers)")
    p.add_argument("--duration", type=float, default=None, help="override the duration, s")
    p.add_argument("--laser-rate", type=float, default=None, choices=LMS_SCAN_RATES_HZ,
                   help="override the LMS scan rate, Hz")
    p.add_argument("--offline", action="store_true", help="write the whole run to -o and exit")
    p.add_argument("--check", action="store_true",
                   help="check the scenario (clearance, corners in view) and exit")
    p.add_argument("-o", "--output", default=None, help="NPZ file for --offline")
    p.add_argument("--can", default="slcan",
                   help="slcan | socketcan[:IFACE] | virtual[:CHANNEL] | none (default slcan)")
    p.add_argument("--laser", default="pty", help="pty | udp:PORT | none (default pty)")
    p.add_argument("--laser-baud", type=int, default=38400, metavar="BAUD",
                   help="serial baud the pty models: each telegram reaches the reader when its "
                   "last byte would (default 38400, the gateway's laser.baud)")
    p.add_argument("--laser-sweep-to-send", type=float, default=0.0, metavar="S",
                   help="the scanner's delay from the end of a sweep to its first byte, s "
                   "(default 0, the gateway's laser.sweep_to_send_s)")
    p.add_argument("--faults", default=None, metavar="PLAN",
                   help="link faults on a schedule of simulated time, e.g. "
                        "laser-cut@18+2,can-cut@23+2,can-foreign@28+5:2000,"
                        "laser-garbage@34+2:5000 (KIND@START+DURATION[:RATE]; hw_sim/faults.py)")
    p.add_argument("--stall", default=None, metavar="S/EVERY",
                   help="a late sender: stop S seconds of wall time every EVERY seconds of "
                   "simulated time, e.g. 0.3/5 (device times are not affected)")
    p.add_argument("--truth", default="zenoh", choices=("zenoh", "none"),
                   help="ground truth over Zenoh (default) or not at all")
    p.add_argument("--clock", default="realtime", help="realtime | scaled:N | fast")
    p.add_argument("--wait-client", type=float, default=0.0, metavar="S",
                   help="with --can slcan: wait up to S seconds for the client to open the channel")
    p.add_argument("--vehicle-id", default="ute1", help="vehicle id of the Zenoh keys")
    p.add_argument("--zenoh-config", default=None, help="Zenoh JSON5 config (default peer)")
    p.add_argument("--connect", action="append", default=[], help="Zenoh endpoint to connect to")
    p.add_argument("--listen", action="append", default=[], help="Zenoh endpoint to listen on")
    return p


def _scenario(args: argparse.Namespace) -> Scenario:
    sc = load_scenario(args.scenario, seed=args.world_seed, phase=args.phase)
    if args.vehicle_profile is not None:
        sc = dataclasses.replace(sc, profile=args.vehicle_profile)
    if args.seed is not None:  # noise only: the world (and so the map) stays the file's
        sc = dataclasses.replace(sc, seed=args.seed)
    if args.duration is not None:
        if not 0 < args.duration <= sc.drive.duration_s:
            raise HwSimError(f"--duration must be in (0, {sc.drive.duration_s}]")
        sc = dataclasses.replace(sc, duration_s=args.duration)
    if args.laser_rate is not None:
        sc = dataclasses.replace(sc, laser=dataclasses.replace(sc.laser, rate_hz=args.laser_rate))
    return sc


def _load_run(args: argparse.Namespace) -> Run:
    if sum(x is not None for x in (args.scenario, args.dataset, args.run_file)) > 1:
        raise HwSimError("give one of --scenario, --dataset, --run-file")
    if args.dataset is not None or args.run_file is not None:
        if args.dataset is not None:
            from hw_sim.dataset import load_dataset

            run = load_dataset(args.dataset, args.run, args.vehicle_profile or DEFAULT_PROFILE)
        else:
            run = Run.load(args.run_file)
        if args.duration is None:
            return run
        if not args.duration > 0:
            raise HwSimError("--duration must be > 0")
        return run.until(args.duration)
    return simulate(_scenario(args))


def _check(args: argparse.Namespace) -> int:
    import numpy as np

    from hw_sim.checks import min_clearance_m, visible_corners

    sc = _scenario(args)
    vis = visible_corners(sc, simulate(sc))
    clearance = min_clearance_m(sc, np.arange(0.0, sc.duration_s, 0.25))
    _say(f"check {sc.name}: clearance {clearance:.2f} m, car corners in view (30 m) min "
         f"{vis.min()} median {np.median(vis):.0f} over {len(vis)} scans")
    return 0 if clearance > 0.0 and vis.min() > 0 else 1


def _say(text: str) -> None:
    print(f"hw_sim: {text}", flush=True)


@entry_point("sim")
def cli(argv: Sequence[str]) -> int:
    """Entry point of ``natnav sim``; returns the exit code."""
    args = _parser().parse_args(list(argv))
    try:
        clock = ClockMode.parse(args.clock)
        if args.check:
            return _check(args)
        run = _load_run(args)
        if args.offline:
            if not args.output:
                raise HwSimError("--offline needs -o FILE")
            run.save(args.output)
            _say(f"wrote {args.output}: {len(run.scan_t_s)} scans, {len(run.can_id)} CAN frames, "
                 f"{len(run.gps_t_s)} fixes")
            return 0
        return _serve(args, run, clock)
    except (HwSimError, ValueError, OSError) as e:
        print(f"natnav sim: error: {e}", file=sys.stderr)
        return 2


def _serve(args: argparse.Namespace, run: Run, clock: ClockMode) -> int:
    can_sink: CanSink | None = None
    laser_sink: ByteSink | None = None
    truth: Any = None
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        can_sink = open_can_sink(args.can)
        laser_sink = open_laser_sink(args.laser, baud=args.laser_baud,
                                     sweep_to_send_s=args.laser_sweep_to_send)
        if args.faults:
            from hw_sim.faults import FaultPlan, FaultyByteSink, FaultyCanSink

            plan = FaultPlan.parse(args.faults)
            _say(f"faults {plan.text()}")
            if can_sink is not None:
                can_sink = cast(CanSink, FaultyCanSink(can_sink, plan))
            if laser_sink is not None:
                laser_sink = cast(ByteSink, FaultyByteSink(laser_sink, plan))
        if args.truth == "zenoh":
            from hw_sim.transports.zenoh_truth import ZenohTruthSink

            truth = ZenohTruthSink(args.vehicle_id, zenoh_config=args.zenoh_config,
                                   connect=args.connect, listen=args.listen)
        ready: dict[str, str] = {}
        for name, sink in (("can", can_sink), ("laser", laser_sink), ("ground_truth", truth)):
            if sink is not None:
                ready[name] = sink.describe()
                _say(f"{name} {ready[name]}")
        _say(f"source {run.name}: {len(run.scan_t_s)} scans at {run.scan_rate_hz:g} Hz, "
             f"{len(run.can_id)} CAN frames, {len(run.gps_t_s)} fixes; clock {args.clock}")
        _say("ready " + json.dumps(ready))
        wait_open = getattr(can_sink, "wait_open", None)
        if args.wait_client > 0 and callable(wait_open) and not wait_open(args.wait_client):
            _say(f"no client opened the CAN channel within {args.wait_client} s; starting anyway")
        from hw_sim.player import Stall, play

        stall = Stall.parse(args.stall) if args.stall else None
        stats = play(run, Pacer(clock, stop=stop), can=can_sink, laser=laser_sink, truth=truth,
                     stall=stall)
        summary = {
            "events": stats.events, "can_frames": stats.can_frames, "scans": stats.scans,
            "fixes": stats.fixes, "wall_s": round(stats.wall_s, 3), "sim_s": round(stats.sim_s, 3),
            "max_late_ms": round(stats.max_late_s * 1e3, 3), "stopped": stats.stopped,
            "dropped": {n: s.stats.dropped for n, s in
                        (("can", can_sink), ("laser", laser_sink), ("ground_truth", truth))
                        if s is not None},
        }
        _say("done " + json.dumps(summary))
        return 0
    finally:
        for s in (can_sink, laser_sink, truth):
            if s is not None:
                s.close()
        for sig, handler in old.items():
            signal.signal(sig, handler)


def main() -> int:
    """``python -m hw_sim.cli``."""
    return cli(sys.argv[1:])


if __name__ == "__main__":
    raise SystemExit(main())
