"""The ``natnav`` command: a thin dispatcher to subcommand modules.

Each subcommand lives in its own module exposing ``cli(argv: list[str]) -> int``; the
module is imported only when its subcommand runs, so ``natnav --help`` stays fast and
one broken optional dependency cannot take down every command.
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Sequence

from protocol.errors import NatnavError
from services.runtime.command import EXIT_BAD_INPUT, report

#: subcommand -> (module, one-line help). Keep sorted by workflow, not alphabet.
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("services.demo", "run the full simulated trial (hw_sim + stack) and score it"),
    "launch": ("services.runtime.launch", "start the services of a deploy profile as processes"),
    "status": ("services.runtime.status", "list live services and their latest health"),
    "echo": ("services.runtime.echo", "print any stream of the registry (e.g. pose)"),
    "router": ("services.runtime.router", "run a Zenoh router for off-vehicle clients"),
    "gateway": ("services.gateway.node", "run the sensor gateway service (CAN + laser -> Zenoh)"),
    "extractor": ("services.extractor.node", "run the CSS landmark extractor service"),
    "localizer": ("services.localizer.node", "run the EKF localizer service"),
    "mapper": ("services.mapper.node", "run the map service (Zenoh queryable)"),
    "map": ("services.evaluation.mapcmd", "build, merge or inspect a landmark map (natnav map build ...)"),
    "css-plot": ("services.extractor.plot", "draw the scale-space map and dominant points of a scan"),
    "calibrate": ("services.calibration.cli", "fit odometry, laser and GPS errors from GPS runs (natnav calibrate --data DIR)"),
    "eval": ("services.evaluation.cli", "score localization on real data (natnav eval acfr ...)"),
    "bench": ("services.suite.cli", "benchmarks: natnav bench suite runs the scenario suite offline, one table"),
    "sim": ("hw_sim.cli", "run the simulated vehicle (hw_sim) on the real wire protocols"),
    "hil": ("services.hil.cli", "run the vcan hardware-in-the-loop suite (natively or in a guest)"),
    "record": ("services.recorder.record", "record the registry's recorded streams to MCAP"),
    "replay": ("services.recorder.replay", "publish a recording back with its timing"),
    "report": ("services.recorder.report", "write the paper's figures from a recording"),
    "view": ("services.recorder.view", "Foxglove WebSocket bridge of the live streams"),
    "certs": ("services.runtime.certs", "make a private CA and TLS certificates for the router"),
    "heartbeat": ("services.runtime.heartbeat", "a minimal node publishing only its health (runtime tests)"),
}


def _usage() -> str:
    width = max(len(name) for name in COMMANDS)
    lines = [
        "usage: natnav <command> [options]",
        "",
        "natnav: natural-landmark navigation (CSS landmarks + EKF) as Zenoh services.",
        "",
        "commands:",
    ]
    lines += [f"  {name:<{width}}  {help_}" for name, (_, help_) in COMMANDS.items()]
    lines += ["", "Run 'natnav <command> --help' for the options of one command."]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``natnav`` console script; returns the process exit code."""
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    name, rest = args[0], args[1:]
    if name not in COMMANDS:
        print(f"natnav: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module_name = COMMANDS[name][0]
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name and module_name.startswith(exc.name):
            print(f"natnav: command {name!r} is not available in this build", file=sys.stderr)
            return 2
        raise
    try:
        return int(module.cli(rest))
    except NatnavError as exc:  # a command without its own entry_point: same one line
        report(name, exc)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
