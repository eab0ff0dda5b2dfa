"""Shared fixtures: free loopback ports and a leak check for sessions and processes.

Every test runs under :func:`no_leaks`: a test that leaves a Zenoh session open (one
opened through :func:`services.runtime.session.open_session`) or a child process alive
fails.
"""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Callable, Iterator
from pathlib import Path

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
