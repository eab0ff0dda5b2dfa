"""``natnav demo``: argument parsing and output of the demo (see :mod:`services.demo.run`)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from protocol.errors import NatnavError, UsageError
from protocol.vehicle import add_vehicle_profile_argument
from services.demo.run import Demo, DemoInterrupted, DemoOptions, failure
from services.extractor.params import ExtractorParams
from services.gateway.params import GatewayParams
from services.localizer.params import LocalizerParams
from services.mapper.node import MapperParams
from services.runtime.command import entry_point
from services.runtime.config import COMMON_DEFAULTS, ArgumentParser, parse_sets
from services.runtime.params import defaults as schema_defaults

#: Services whose config ``--set`` may override, and their parameters.
SCHEMAS: dict[str, type] = {"gateway": GatewayParams, "extractor": ExtractorParams,
                            "mapper": MapperParams, "localizer": LocalizerParams}
SERVICES = tuple(SCHEMAS)

EPILOG = """\
examples:
  natnav demo                                   the paper's trial, real time (about 2.5 min)
  natnav demo --duration 15 --json              first 15 s of the trial, one JSON object
  natnav demo --scenario figure_eight           any hw_sim scenario file or shipped name
  natnav demo --map out/demo/map.sqlite         skip the mapping run, localise in this map
  natnav demo --dataset data/acfr-carpark-2001 --map-run 1 --run 2    the real ACFR logs

While it runs, watch it from another terminal through its router (printed at start):
  natnav echo pose --connect tcp/127.0.0.1:PORT
"""


def _parser() -> argparse.ArgumentParser:
    p = ArgumentParser(
        prog="natnav demo", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Run hw_sim (the paper's trial) and the natnav stack (gateway, extractor, "
                    "map service, localizer) as separate processes over Zenoh on the real wire "
                    "protocols: a mapping run with ground truth, the map, a localization run "
                    "scored against ground truth, and the paper's figures.",
        epilog=EPILOG)
    src = p.add_mutually_exclusive_group()
    src.add_argument("--scenario", metavar="FILE",
                     help="hw_sim scenario file or shipped name (default: paper_trial)")
    src.add_argument("--dataset", metavar="DIR",
                     help="replay the ACFR logs of DIR (layout of data/acfr-carpark-2001/)")
    p.add_argument("--map-run", type=int, default=1, metavar="N",
                   help="with --dataset: run the map is built from (default 1)")
    p.add_argument("--run", type=int, default=2, metavar="N",
                   help="with --dataset: run to localise (default 2)")
    p.add_argument("--map", dest="map_path", type=Path, metavar="FILE",
                   help="use this SQLite map and skip the mapping run")
    p.add_argument("--out", type=Path, default=Path("out/demo"), metavar="DIR",
                   help="output folder: figures, map, result.json, logs/ (default out/demo)")
    p.add_argument("--clock", default="realtime", metavar="CLOCK",
                   help="hw_sim clock: realtime (default) or scaled:N (hw_sim and the stack "
                        "run N times faster: the devices carry simulated time and the gateway "
                        "stamps on it)")
    p.add_argument("--duration", dest="duration_s", type=float, metavar="S",
                   help="cut each run to its first S seconds")
    p.add_argument("--laser-rate", dest="laser_rate_hz", type=float, choices=(5.0, 37.5, 75.0),
                   metavar="HZ", help="LMS scan rate of the localization run: 5, 37.5 or 75 Hz "
                                      "(the map is built at the scenario's rate)")
    p.add_argument("--seed", type=int, metavar="N",
                   help="noise seed of the mapping run (localization: N + 1; default the "
                        "scenario's)")
    p.add_argument("--can", default="auto", choices=("auto", "slcan", "socketcan"),
                   help="CAN transport: socketcan on vcan0 when it exists (auto), else slcan on "
                        "a pseudo-terminal")
    p.add_argument("--port", type=int, metavar="PORT",
                   help="TCP port of the demo's router on 127.0.0.1 (default: a free one)")
    p.add_argument("--vehicle-id", default="ute1", metavar="ID")
    add_vehicle_profile_argument(p, default=None, default_text="the scenario's [vehicle] "
                                 "profile; acfr_ute for --dataset")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="SVC.KEY=VALUE",
                   help="config override for one service (gateway, extractor, mapper, "
                        "localizer; TOML value), e.g. extractor.persist_k=1; repeatable")
    p.add_argument("--localizer-set", action="append", default=[], metavar="KEY=VALUE",
                   help="config override for the localizer (TOML value); repeatable")
    p.add_argument("--no-figures", dest="figures", action="store_false",
                   help="skip the PNG figures")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object on stdout (progress stays on stderr)")
    p.add_argument("--no-fail", dest="fail", action="store_false",
                   help="exit 0 even when the scored run is worse than the paper's figure "
                        "(peak error 25 cm, 2 deg); for exploring")
    return p


def _service_sets(items: list[str]) -> dict[str, dict[str, Any]]:
    """``SVC.KEY=VALUE`` items -> service -> {key: value}, each key and value checked
    against the service's parameters (before anything starts).

    Raises:
        UsageError: an item that is not SERVICE.KEY=VALUE of a demo service.
        UnknownKeyError, BadValueError: naming the service's key.
    """
    out: dict[str, dict[str, Any]] = {}
    for item in items:
        target, sep, value = item.partition("=")
        svc, dot, key = target.strip().partition(".")
        if not sep or not dot or svc not in SERVICES or not key:
            raise UsageError(f"--set expects SERVICE.KEY=VALUE with SERVICE one of "
                             f"{', '.join(SERVICES)}, got {item!r}", where="command line")
        out.setdefault(svc, {}).update(_sets(svc, [f"{key}={value}"], "--set"))
    return out


def _sets(service: str, items: list[str], origin: str) -> dict[str, Any]:
    """``KEY=VALUE`` items of one service, checked against its keys and the common ones."""
    keys = {**COMMON_DEFAULTS, **schema_defaults(SCHEMAS[service])}
    values, _ = parse_sets(service, keys, items, origin)
    return values


def _verdict(result: dict[str, Any], fail: bool) -> tuple[str, bool]:
    """The demo's last line and whether it exits 1: worse than the paper's figure
    (``result["paper"]``) or diverged (:func:`~services.demo.run.failure`); with
    ``fail`` False (``--no-fail``) the line still says so, the exit is 0."""
    paper = result.get("paper", {"ok": False, "line": "FAILED: no score"})
    problems = [] if paper["ok"] else [str(paper["line"]).removeprefix("FAILED: ")]
    why = failure(result)
    if why:
        problems.append(why)
    if not problems:
        return f"natnav demo: {paper['line']}", False
    tail = "; exit 1 (--no-fail to exit 0)" if fail else " (--no-fail: exit 0)"
    return f"natnav demo: FAILED: {'; '.join(problems)}{tail}", fail


@entry_point("demo")
def cli(argv: list[str]) -> int:
    """Entry point of ``natnav demo``; returns the exit code (0 ok, 1 failed, diverged
    (:func:`~services.demo.run.failure`) or worse than the paper's figure, unless
    ``--no-fail``; 2 bad arguments, 130 Ctrl-C)."""
    args = _parser().parse_args(argv)
    if args.clock != "realtime" and not args.clock.startswith("scaled:"):
        print("natnav demo: --clock must be realtime or scaled:N", file=sys.stderr)
        return 2
    try:
        opts = DemoOptions(
            scenario=args.scenario, dataset=args.dataset, map_run=args.map_run, run=args.run,
            out=args.out, clock=args.clock, can=args.can, port=args.port,
            map_path=args.map_path, duration_s=args.duration_s, vehicle_id=args.vehicle_id,
            figures=args.figures, seed=args.seed, laser_rate_hz=args.laser_rate_hz,
            vehicle_profile=args.vehicle_profile,
            service_sets=_service_sets(args.sets),
            localizer_set=_sets("localizer", args.localizer_set, "--localizer-set"))
    except ValueError as exc:
        print(f"natnav demo: {exc}", file=sys.stderr)
        return 2
    demo = Demo(opts)
    try:
        result = demo.run()
    except DemoInterrupted:
        print("natnav demo: interrupted; every process stopped", file=sys.stderr)
        return 130
    except NatnavError:
        raise  # bad input: entry_point's one line, status 2
    except (RuntimeError, OSError, ValueError) as exc:
        if demo.stop.is_set():
            print("natnav demo: interrupted; every process stopped", file=sys.stderr)
            return 130
        print(f"natnav demo: {exc}", file=sys.stderr)
        return 1
    verdict, failed = _verdict(result, args.fail)
    if args.json:
        out = {k: v for k, v in result.items() if k != "table"}
        print(json.dumps(out, default=str), flush=True)
        print(verdict, file=sys.stderr)
    else:
        print(result["table"])
        for f in result.get("figures", []):
            print(f"figure: {f}")
        print(f"result: {Path(opts.out) / 'result.json'}")
        print(verdict)
    return 1 if failed else 0
