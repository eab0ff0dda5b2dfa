"""Run the HIL suite (``tests/hil``) and read its reports, natively or in the guest.

The suite writes a junit XML report (test counts) and a frame ledger (frames sent and
decoded at both ends, see ``tests/hil/ledger.py``) into a results folder; both paths
use the same command line and environment, only where it runs differs.

:func:`parse_junit`, :func:`summarise` and :func:`suite_argv` are pure; the runners do
process I/O.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from protocol.paths import INSTALL_ROOT
from services.hil.harness import CONSOLE_FILE, DEFAULT_TIMEOUT_S, GuestSpec, run_in_guest

#: The suite, relative to the checkout (:func:`protocol.paths.checkout_root`, which the
#: guest sees at the same path): the runners run in :data:`protocol.paths.INSTALL_ROOT`.
SUITE_PATH = "tests/hil"
#: Report files the suite writes into the results folder.
JUNIT_FILE = "junit.xml"
FRAMES_FILE = "frames.json"
RATES_FILE = "rates.json"
#: Environment the suite reads (see ``tests/hil/conftest.py``).
TRANSPORT_ENV = "NATNAV_HIL_TRANSPORT"
FRAMES_ENV = "NATNAV_HIL_FRAMES"
#: Default cache of the guest's initramfs (gitignored).
CACHE_DIR = INSTALL_ROOT / ".hil"


@dataclass(frozen=True)
class SuiteCounts:
    """Outcome counts of one pytest run (from its junit report)."""

    passed: int = 0
    failed: int = 0
    errors: int = 0
    skipped: int = 0


@dataclass(frozen=True)
class SuiteReport:
    """What one run of the suite did; :meth:`as_json` is ``natnav hil --json``.

    Attributes:
        transport: ``socketcan`` when real vcan was used, else the transport run.
        transports: every transport the run covered.
        in_guest: the suite ran in the QEMU guest.
        frames_sent: valid frames put on the bus, summed over the tests.
        frames_decoded: frames the receivers decoded, summed over the tests.
        bad_frames_sent: injected bad frames (checksum, counter, DLC, foreign ids).
        bad_frames_rejected: of those, how many were counted and dropped.
        tests: pass/fail counts.
        exit_status: pytest's exit status, None if it never reported one.
        timed_out: the run was killed at its hard timeout.
        wall_s: wall time of the run, seconds (boot included in the guest).
        boot_s: guest boot time to stage 2, seconds (None natively).
        results_dir: folder with the reports and, in the guest, the console log.
        burst_rate_hz: achieved send rate of the burst test per transport, frames/s.
        trial: pose errors of the shortened trial per transport (``peak_pos_m``,
            ``rms_pos_m``, ``peak_heading_deg``, ``rms_heading_deg``, ...).
    """

    transport: str
    transports: tuple[str, ...]
    in_guest: bool
    frames_sent: int
    frames_decoded: int
    bad_frames_sent: int
    bad_frames_rejected: int
    tests: SuiteCounts
    exit_status: int | None
    timed_out: bool
    wall_s: float
    boot_s: float | None
    results_dir: Path
    burst_rate_hz: dict[str, float]
    trial: dict[str, dict[str, float]] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        """True when pytest exited 0, ran at least one test, and nothing was lost."""
        return (
            self.exit_status == 0
            and not self.timed_out
            and self.tests.passed > 0
            and self.tests.failed == 0
            and self.tests.errors == 0
            and self.frames_decoded == self.frames_sent
        )

    def as_json(self) -> dict[str, Any]:
        """The ``natnav hil --json`` object."""
        return {
            "transport": self.transport,
            "transports": list(self.transports),
            "in_guest": self.in_guest,
            "frames_sent": self.frames_sent,
            "frames_decoded": self.frames_decoded,
            "bad_frames_sent": self.bad_frames_sent,
            "bad_frames_rejected": self.bad_frames_rejected,
            "passed": self.tests.passed,
            "failed": self.tests.failed + self.tests.errors,
            "skipped": self.tests.skipped,
            "ok": self.ok,
            "exit_status": self.exit_status,
            "timed_out": self.timed_out,
            "wall_s": round(self.wall_s, 2),
            "boot_s": None if self.boot_s is None else round(self.boot_s, 2),
            "burst_rate_hz": {k: round(v, 1) for k, v in self.burst_rate_hz.items()},
            **_trial_keys(self.trial.get(self.transport, {})),
            "trial": self.trial,
            "results_dir": str(self.results_dir),
        }


#: Trial figures ``natnav hil --json`` prints at the top level (for the main transport).
TRIAL_KEYS = ("peak_pos_m", "rms_pos_m", "peak_heading_deg", "rms_heading_deg")


def _trial_keys(trial: dict[str, float]) -> dict[str, float | None]:
    """``trial_peak_pos_m`` etc. of one transport's trial (None when it did not run)."""
    return {f"trial_{k}": trial.get(k) for k in TRIAL_KEYS}


def parse_junit(text: str) -> SuiteCounts:
    """Return the counts of a pytest junit XML report (``<testsuites>`` or ``<testsuite>``)."""
    root = ET.fromstring(text)
    suites = [root] if root.tag == "testsuite" else list(root.iter("testsuite"))
    total = failed = errors = skipped = 0
    for suite in suites:
        total += int(suite.get("tests", "0"))
        failed += int(suite.get("failures", "0"))
        errors += int(suite.get("errors", "0"))
        skipped += int(suite.get("skipped", "0"))
    return SuiteCounts(total - failed - errors - skipped, failed, errors, skipped)


def summarise(
    ledger: dict[str, Any] | None,
    tests: SuiteCounts,
    *,
    requested: Sequence[str],
    in_guest: bool,
    exit_status: int | None,
    timed_out: bool,
    wall_s: float,
    boot_s: float | None,
    results_dir: Path,
) -> SuiteReport:
    """Combine the ledger (``frames.json`` content, None if missing) and the counts."""
    ledger = ledger or {}
    transports = tuple(ledger.get("transports") or requested)
    bursts = {
        str(e["transport"]): float(e["rate_hz"])
        for e in ledger.get("entries", [])
        if e.get("test") == "burst" and e.get("rate_hz") is not None
    }
    return SuiteReport(
        transport="socketcan"
        if "socketcan" in transports
        else (transports[0] if transports else ""),
        transports=transports,
        in_guest=in_guest,
        frames_sent=int(ledger.get("frames_sent", 0)),
        frames_decoded=int(ledger.get("frames_decoded", 0)),
        bad_frames_sent=int(ledger.get("bad_frames_sent", 0)),
        bad_frames_rejected=int(ledger.get("bad_frames_rejected", 0)),
        tests=tests,
        exit_status=exit_status,
        timed_out=timed_out,
        wall_s=wall_s,
        boot_s=boot_s,
        results_dir=results_dir,
        burst_rate_hz=bursts,
        trial={str(k): dict(v) for k, v in (ledger.get("trial") or {}).items()},
    )


def suite_argv(python: str, results_dir: Path, pytest_args: Sequence[str] = ()) -> list[str]:
    """Return the pytest command of the suite, writing its junit report to ``results_dir``."""
    return [
        python, "-m", "pytest", SUITE_PATH, "-q", "-p", "no:cacheprovider",
        f"--junitxml={results_dir / JUNIT_FILE}", *pytest_args,
    ]  # fmt: skip


def probe_argv(python: str, transport: str, results_dir: Path) -> list[str]:
    """Return the rate-probe command (``tests/hil/rate_probe.py``), JSON to ``rates.json``."""
    return [
        python, "-m", "tests.hil.rate_probe", "--transport", transport,
        "--out", str(results_dir / RATES_FILE),
    ]  # fmt: skip


def probe_rates(
    results_dir: Path,
    *,
    in_guest: bool,
    transport: str = "socketcan",
    timeout_s: float = DEFAULT_TIMEOUT_S,
    on_line: Callable[[str], None] | None = None,
    cache_dir: Path = CACHE_DIR,
    python: str = sys.executable,
) -> dict[str, Any] | None:
    """Run the rate probe natively or in the guest; return its JSON (None if it failed).

    The result gains ``in_guest``, ``wall_s`` and (in the guest) ``boot_s``.
    """
    results_dir = _fresh(results_dir)
    (results_dir / RATES_FILE).unlink(missing_ok=True)
    argv = probe_argv(python, transport, results_dir)
    start = time.monotonic()
    boot_s: float | None = None
    if in_guest:
        spec = GuestSpec(argv=argv, cwd=INSTALL_ROOT, results_dir=results_dir, timeout_s=timeout_s)
        guest = run_in_guest(spec, cache_dir, on_line=on_line)
        boot_s = guest.boot_s
    else:
        subprocess.run(
            argv,
            cwd=INSTALL_ROOT,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            timeout=timeout_s,
            check=False,
        )
    try:
        out: dict[str, Any] = json.loads((results_dir / RATES_FILE).read_text())
    except (OSError, ValueError):
        return None
    out.update(in_guest=in_guest, wall_s=round(time.monotonic() - start, 2), boot_s=boot_s)
    return out


def suite_env(transports: Sequence[str], results_dir: Path) -> dict[str, str]:
    """Return the environment that selects the transports and names the ledger file."""
    return {TRANSPORT_ENV: ",".join(transports), FRAMES_ENV: str(results_dir / FRAMES_FILE)}


def read_reports(results_dir: Path) -> tuple[dict[str, Any] | None, SuiteCounts]:
    """Read ``frames.json`` and ``junit.xml`` from a results folder (missing -> empty)."""
    try:
        ledger = json.loads((results_dir / FRAMES_FILE).read_text())
    except (OSError, ValueError):
        ledger = None
    try:
        tests = parse_junit((results_dir / JUNIT_FILE).read_text())
    except (OSError, ET.ParseError):
        tests = SuiteCounts()
    return ledger, tests


def _fresh(results_dir: Path) -> Path:
    results_dir = results_dir.resolve()
    results_dir.mkdir(parents=True, exist_ok=True)
    for name in (JUNIT_FILE, FRAMES_FILE):
        (results_dir / name).unlink(missing_ok=True)
    return results_dir


def run_guest(
    results_dir: Path,
    *,
    timeout_s: float = DEFAULT_TIMEOUT_S,
    pytest_args: Sequence[str] = (),
    on_line: Callable[[str], None] | None = None,
    cache_dir: Path = CACHE_DIR,
    python: str = sys.executable,
) -> SuiteReport:
    """Boot the QEMU guest and run the suite there on real vcan0 (transport socketcan)."""
    results_dir = _fresh(results_dir)
    transports = ("socketcan",)
    spec = GuestSpec(
        argv=suite_argv(python, results_dir, pytest_args),
        cwd=INSTALL_ROOT,
        results_dir=results_dir,
        env=suite_env(transports, results_dir),
        timeout_s=timeout_s,
    )
    result = run_in_guest(spec, cache_dir, on_line=on_line)
    ledger, tests = read_reports(results_dir)
    return summarise(
        ledger, tests, requested=transports, in_guest=True,
        exit_status=result.exit_status, timed_out=result.timed_out,
        wall_s=result.wall_s, boot_s=result.boot_s, results_dir=results_dir,
    )  # fmt: skip


def run_native(
    results_dir: Path,
    *,
    transports: Sequence[str] = ("socketcan", "slcan"),
    timeout_s: float = DEFAULT_TIMEOUT_S,
    pytest_args: Sequence[str] = (),
    python: str = sys.executable,
    echo: bool = True,
) -> SuiteReport:
    """Run the suite in a child pytest on this machine (socketcan needs vcan0)."""
    results_dir = _fresh(results_dir)
    env = {**os.environ, **suite_env(transports, results_dir)}
    start = time.monotonic()
    with (results_dir / CONSOLE_FILE).open("wb") as log:
        proc = subprocess.Popen(
            suite_argv(python, results_dir, pytest_args),
            cwd=INSTALL_ROOT,
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=None if echo else log,
            stderr=subprocess.STDOUT if not echo else None,
        )
        timed_out = False
        try:
            status: int | None = proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            timed_out = True
            proc.kill()
            proc.wait()
            status = None
    ledger, tests = read_reports(results_dir)
    return summarise(
        ledger, tests, requested=transports, in_guest=False, exit_status=status,
        timed_out=timed_out, wall_s=time.monotonic() - start, boot_s=None,
        results_dir=results_dir,
    )  # fmt: skip


__all__ = [
    "CACHE_DIR",
    "SuiteReport",
    "SuiteCounts",
    "parse_junit",
    "read_reports",
    "run_guest",
    "run_native",
    "summarise",
]
