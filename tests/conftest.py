"""Shared fixtures: free loopback ports, stopping service processes, and a leak check
for sessions and processes.

Every test runs under :func:`no_leaks`: a test that leaves a Zenoh session open (one
opened through :func:`services.runtime.session.open_session`) or a child process alive
fails. A test that starts a service as a subprocess stops it with :func:`stop_process`.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import pytest

from protocol.paths import DATA_DIR


def _child_pids() -> set[int]:
    """Return the pids of live (non-zombie) direct children of this process."""
    me = os.getpid()
    out: set[int] = set()
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat", encoding="ascii") as f:
                stat = f.read()
        except OSError:
            continue
        # Fields after the ")" that closes comm: state, ppid, ...
        rest = stat.rsplit(")", 1)[-1].split()
        if len(rest) >= 2 and int(rest[1]) == me and rest[0] != "Z":
            out.add(int(entry))
    return out


def _open_tracked_sessions() -> int:
    try:
        from services.runtime import session as rt_session
    except ImportError:
        return 0
    counter = getattr(rt_session, "open_session_count", None)
    return int(counter()) if callable(counter) else 0


@pytest.fixture(autouse=True)
def no_leaks() -> Iterator[None]:
    """Fail a test that leaves a tracked Zenoh session or a child process behind."""
    children_before = _child_pids()
    sessions_before = _open_tracked_sessions()
    yield
    deadline = time.monotonic() + 5.0
    leaked = _child_pids() - children_before
    while leaked and time.monotonic() < deadline:
        time.sleep(0.05)
        leaked = _child_pids() - children_before
    sessions_after = _open_tracked_sessions()
    problems = []
    if leaked:
        problems.append(f"child processes left running: {sorted(leaked)}")
    if sessions_after > sessions_before:
        problems.append(f"Zenoh sessions left open: {sessions_after - sessions_before}")
    if problems:
        pytest.fail("; ".join(problems))


def _pick_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def free_port() -> Callable[[], int]:
    """Return a function that gives a currently free TCP port on 127.0.0.1 per call."""
    given: set[int] = set()

    def pick() -> int:
        while True:
            port = _pick_port()
            if port not in given:
                given.add(port)
                return port

    return pick


@pytest.fixture
def data_dir() -> Path:
    """The project's copy of the ACFR car-park runs."""
    return DATA_DIR


#: How long :func:`stop_process` waits for a process to exit after the signal, seconds:
#: a service closes its Zenoh session within 2 s (tests/test_runtime_signals.py); the
#: recorder finishes its MCAP file and the launcher stops its children first, on a
#: machine shared by several test runs.
STOP_TIMEOUT_S = 20.0


@dataclass(frozen=True)
class Stopped:
    """How a process ended under :func:`stop_process`.

    Attributes:
        returncode: its exit status (negative: the signal that killed it).
        stdout, stderr: what it wrote, ``str`` or ``bytes`` as its pipes give; None when
            the stream was not a pipe or not read (``read=False``).
        took_s: from the signal to the exit, seconds.
        killed: it was still running after the timeout and was killed.
    """

    returncode: int
    stdout: Any
    stderr: Any
    took_s: float
    killed: bool


class StopProcess(Protocol):
    """The type of the :func:`stop_process` fixture."""

    def __call__(self, proc: subprocess.Popen[Any], timeout_s: float = STOP_TIMEOUT_S, *,
                 signum: int = signal.SIGINT, read: bool = True) -> Stopped: ...


def _stop(proc: subprocess.Popen[Any], timeout_s: float = STOP_TIMEOUT_S, *,
          signum: int = signal.SIGINT, read: bool = True) -> Stopped:
    t0 = time.monotonic()
    if proc.poll() is None:
        proc.send_signal(signum)

    def finish(timeout: float | None) -> tuple[Any, Any]:
        if read:
            return proc.communicate(timeout=timeout)
        proc.wait(timeout=timeout)
        return None, None

    killed = False
    try:
        out, err = finish(timeout_s)
    except subprocess.TimeoutExpired:
        killed = True
        proc.kill()
        out, err = finish(None)
    return Stopped(proc.returncode, out, err, time.monotonic() - t0, killed)


@pytest.fixture(scope="session")
def stop_process() -> StopProcess:
    """Stop a service subprocess as its user would: ``stop_process(proc)`` sends SIGINT
    (or ``signum``), waits up to ``timeout_s`` for the exit, kills the process if it is
    still running, and returns a :class:`Stopped` (exit status, output, time taken,
    whether it had to be killed). ``read=False`` waits without reading the pipes (for a
    process whose output another thread reads). Safe on a process that already exited."""
    return _stop
