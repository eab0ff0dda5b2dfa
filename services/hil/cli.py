"""``natnav hil [--json]``: run the vcan HIL suite wherever it can run.

Natively when ``vcan0`` exists (or can be created: as root, on a kernel with vcan),
on both transports (socketcan on vcan0, slcan on a pty); otherwise in a throw-away QEMU
guest that boots the installed Debian kernel and has real vcan0 (socketcan). ``--json``
prints one JSON object (see :meth:`services.hil.suite.SuiteReport.as_json`).
Exit status: 0 when the suite passed with zero loss, 1 when it did not, 2 when the
guest cannot be set up (missing packages: run ``.ci/apt-hil.sh``).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path

from protocol.paths import checkout_root
from services.hil import native
from services.hil.initramfs import HilSetupError
from services.hil.suite import CACHE_DIR, SuiteReport, probe_rates, run_guest, run_native
from services.runtime.command import entry_point
from services.runtime.config import ArgumentParser

#: Run folders kept under ``.hil/runs`` (older ones are removed).
KEEP_RUNS = 5


def _parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="natnav hil", description=__doc__.split("\n\n")[0])
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument(
        "--where",
        choices=("auto", "native", "guest"),
        default="auto",
        help="auto: native if vcan0 exists or can be created, else the QEMU guest",
    )
    p.add_argument(
        "--timeout-s", type=float, default=900.0, help="hard timeout of the run (default 900)"
    )
    p.add_argument(
        "--results", type=Path, default=None,
        help="results folder (default .hil/runs/<stamp>; holds junit.xml, frames.json, console.log)",
    )  # fmt: skip
    p.add_argument(
        "--rates", action="store_true",
        help="instead of the suite, measure the frames/s sustained with zero loss",
    )  # fmt: skip
    p.add_argument(
        "--transport", choices=("socketcan", "slcan"), default="socketcan",
        help="transport of --rates (default socketcan)",
    )  # fmt: skip
    p.add_argument("-v", "--verbose", action="store_true", help="stream the guest console")
    return p


def _default_results() -> Path:
    runs = CACHE_DIR / "runs"
    runs.mkdir(parents=True, exist_ok=True)
    old = sorted(p for p in runs.iterdir() if p.is_dir())
    for stale in old[: max(0, len(old) - KEEP_RUNS + 1)]:
        shutil.rmtree(stale, ignore_errors=True)
    return runs / f"{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}-{os.getpid()}"


def _print_human(report: SuiteReport) -> None:
    where = "QEMU guest" if report.in_guest else "this machine"
    print(
        f"natnav hil: {'PASS' if report.ok else 'FAIL'} on {where}, "
        f"transports {', '.join(report.transports) or '-'}"
    )
    print(
        f"  tests: {report.tests.passed} passed, {report.tests.failed} failed, "
        f"{report.tests.errors} errors, {report.tests.skipped} skipped"
    )
    print(
        f"  frames: {report.frames_sent} sent, {report.frames_decoded} decoded; "
        f"bad frames: {report.bad_frames_sent} injected, {report.bad_frames_rejected} dropped"
    )
    for transport, rate in sorted(report.burst_rate_hz.items()):
        print(f"  burst on {transport}: sent at {rate:.0f} frames/s")
    boot = f", boot {report.boot_s:.1f} s" if report.boot_s is not None else ""
    print(f"  wall {report.wall_s:.1f} s{boot}; results in {report.results_dir}")
    if report.timed_out:
        print("  the run hit its hard timeout and was killed")


def _stream(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def _rates(args: argparse.Namespace, results: Path, *, in_guest: bool) -> int:
    try:
        out = probe_rates(
            results, in_guest=in_guest, transport=args.transport, timeout_s=args.timeout_s,
            on_line=_stream if args.verbose else None,
        )  # fmt: skip
    except HilSetupError as e:
        print(f"natnav hil: cannot boot the guest: {e}", file=sys.stderr)
        return 2
    if out is None:
        print(f"natnav hil: the rate probe failed; see {results}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(out))
    else:
        where = "QEMU guest" if in_guest else "this machine"
        print(
            f"natnav hil: {out['transport']} on {where} sustains "
            f"{out['max_sustained_hz']:.0f} frames/s with zero loss"
        )
        for step in out["steps"]:
            print(
                f"  {step['rate_hz']:>7.0f} Hz: achieved {step['achieved_hz']:>7.1f}, "
                f"lost {step['lost']}, drain {step['drain_s']:.3f} s, "
                f"{'ok' if step['sustained'] else 'NOT sustained'}"
            )
    return 0


@entry_point("hil")
def cli(argv: list[str]) -> int:
    """Entry point of ``natnav hil``; returns the exit status."""
    args = _parser().parse_args(argv)
    if checkout_root() is None:
        print("natnav hil: runs the suite of a natnav checkout (tests/hil and its .venv); "
              "this natnav is installed from a wheel", file=sys.stderr)
        return 2
    results = args.results or _default_results()
    use_native = args.where == "native" or (args.where == "auto" and native.ensure_vcan())
    if args.rates:
        return _rates(args, results, in_guest=not use_native and args.transport == "socketcan")
    if use_native:
        if not native.ensure_vcan():
            print(
                "natnav hil: no usable vcan0 here (as root: modprobe vcan; "
                "ip link add dev vcan0 type vcan; ip link set up vcan0)",
                file=sys.stderr,
            )
            return 2
        report = run_native(results, timeout_s=args.timeout_s, echo=not args.json)
    else:
        verbose = args.verbose or not args.json
        try:
            report = run_guest(
                results, timeout_s=args.timeout_s, on_line=_stream if verbose else None
            )
        except HilSetupError as e:
            print(f"natnav hil: cannot boot the guest: {e}", file=sys.stderr)
            return 2
    if args.json:
        print(json.dumps(report.as_json()))
    else:
        _print_human(report)
    return 0 if report.ok else 1
