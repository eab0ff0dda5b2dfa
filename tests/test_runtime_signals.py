"""A node subprocess stops cleanly (exit 0, session closed, token gone) on SIGINT/SIGTERM."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from collections.abc import Callable

import pytest
import zenoh

from protocol.paths import INSTALL_ROOT
from protocol.streams import key_for
from services.runtime.session import open_session
from tests.conftest import Stopped, StopProcess

#: A clean stop must take no longer than this, s.
STOP_WITHIN_S = 3.0


def _alive(session: zenoh.Session, key: str) -> bool:
    return any(r.ok is not None for r in session.liveliness().get(key, timeout=0.5))


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_node_subprocess_exits_zero_on_stop_signal(
    signum: signal.Signals, free_port: Callable[[], int], stop_process: StopProcess
) -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "heartbeat", "--listen", ep,
         "--name", "sigtest", "--set", "health_period_s=0.2"],
        cwd=INSTALL_ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )
    stopped: Stopped | None = None
    try:
        with open_session(connect=[ep]) as peer:
            token = key_for("liveliness", "ute1", service="sigtest")
            deadline = time.monotonic() + 15.0
            while not _alive(peer, token):
                assert proc.poll() is None, proc.communicate()
                assert time.monotonic() < deadline, "node never declared its token"
                time.sleep(0.05)
            stopped = stop_process(proc, STOP_WITHIN_S + 2.0, signum=signum)
            deadline = time.monotonic() + 3.0
            while _alive(peer, token) and time.monotonic() < deadline:
                time.sleep(0.05)
            assert not _alive(peer, token), "token outlived the process"
    finally:
        if stopped is None:  # the test failed before the stop
            stop_process(proc)
    assert stopped is not None
    err = stopped.stderr.decode(errors="replace")
    assert stopped.returncode == 0, err
    assert stopped.took_s < STOP_WITHIN_S, f"stop took {stopped.took_s:.2f} s"
    assert "Traceback" not in err, err
