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

#: A clean stop must take no longer than this, s.
STOP_WITHIN_S = 3.0


def _alive(session: zenoh.Session, key: str) -> bool:
    return any(r.ok is not None for r in session.liveliness().get(key, timeout=0.5))


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_node_subprocess_exits_zero_on_stop_signal(
    signum: signal.Signals, free_port: Callable[[], int]
) -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "heartbeat", "--listen", ep,
         "--name", "sigtest", "--set", "health_period_s=0.2"],
        cwd=INSTALL_ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )
    try:
        with open_session(connect=[ep]) as peer:
            token = key_for("liveliness", "ute1", service="sigtest")
            deadline = time.monotonic() + 15.0
            while not _alive(peer, token):
                assert proc.poll() is None, proc.communicate()
                assert time.monotonic() < deadline, "node never declared its token"
                time.sleep(0.05)
            t0 = time.monotonic()
            proc.send_signal(signum)
            rc = proc.wait(timeout=STOP_WITHIN_S + 2.0)
            took = time.monotonic() - t0
            deadline = time.monotonic() + 3.0
            while _alive(peer, token) and time.monotonic() < deadline:
                time.sleep(0.05)
            assert not _alive(peer, token), "token outlived the process"
    finally:
        if proc.poll() is None:
            proc.kill()
        _, err = proc.communicate(timeout=5.0)
    assert rc == 0, err.decode(errors="replace")
    assert took < STOP_WITHIN_S, f"stop took {took:.2f} s"
    assert b"Traceback" not in err, err.decode(errors="replace")
