"""natnav router + natnav echo: a separate process sees poses through the router."""

from __future__ import annotations

import io
import json
import subprocess
import sys
import threading
import time
from collections.abc import Callable

import numpy as np

from protocol.messages import Header, Pose
from protocol.paths import INSTALL_ROOT
from services.runtime.config import load_config
from services.runtime.echo import Echo, KeyStats
from services.runtime.launch import wait_tcp_ready
from services.runtime.node import Node
from tests.conftest import StopProcess

NATNAV = [sys.executable, "-m", "services.cli"]


def _pose(i: int) -> Pose:
    return Pose(Header(time.time_ns(), 0, "", True), x_m=float(i), y_m=-1.5, phi_rad=0.25,
                cov=np.diag([0.01, 0.02, 0.001]), status="tracking", nis=float("nan"))


def test_echo_pose_through_the_router(
    free_port: Callable[[], int], stop_process: StopProcess
) -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = subprocess.Popen([*NATNAV, "router", "--listen", ep], cwd=INSTALL_ROOT,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    stop = threading.Event()
    try:
        assert wait_tcp_ready(ep, 15.0, alive=lambda: router.poll() is None), router.communicate()
        cfg = load_config("localizer", {}, ["--zenoh-config", "client", "--connect", ep], environ={})
        with Node("localizer", cfg) as node:
            pub = node.publisher("pose")

            def publish() -> None:
                i = 0
                while not stop.wait(0.05):  # 20 Hz
                    pub.put(_pose(i))
                    i += 1

            thread = threading.Thread(target=publish)
            thread.start()
            try:
                echo = subprocess.run(
                    [*NATNAV, "echo", "pose", "--connect", ep, "--json", "--count", "10",
                     "--duration", "20"],
                    cwd=INSTALL_ROOT, capture_output=True, text=True, timeout=40,
                )
                table = subprocess.run(
                    [*NATNAV, "echo", "pose", "--connect", ep, "--count", "3", "--duration", "20"],
                    cwd=INSTALL_ROOT, capture_output=True, text=True, timeout=40,
                )
            finally:
                stop.set()
                thread.join()
    finally:
        stopped = stop_process(router)
    assert stopped.returncode == 0 and not stopped.killed
    assert echo.returncode == 0, echo.stderr
    lines = [json.loads(line) for line in echo.stdout.splitlines()]
    assert len(lines) == 10
    first, last = lines[0], lines[-1]
    assert first["key"] == "natnav/ute1/pose" and first["kind"] == "pose"
    assert first["y_m"] == -1.5 and first["status"] == "tracking" and first["nis"] is None
    assert first["cov"] == [[0.01, 0.0, 0.0], [0.0, 0.02, 0.0], [0.0, 0.0, 0.001]]
    assert first["header"]["source"] == "localizer"
    # consecutive seqs and x, a rate near 20 Hz and a small age
    assert [x["header"]["seq"] for x in lines] == list(range(first["header"]["seq"], first["header"]["seq"] + 10))
    assert last["x_m"] - first["x_m"] == 9.0
    assert 5.0 < last["rate_hz"] < 60.0
    assert all(0.0 <= x["age_ms"] < 1000.0 for x in lines)
    assert table.returncode == 0, table.stderr
    rows = table.stdout.splitlines()
    assert len(rows) == 3 and all(r.startswith("natnav/ute1/pose  n=") for r in rows)
    assert "status='tracking'" in rows[0] and "cov=[3x3]" in rows[0]


def test_echo_printer_table_rows_and_rates() -> None:
    out = io.StringIO()
    printer = Echo("pose", out, as_json=False, live=False)
    now = time.time_ns()
    printer.on_message("natnav/ute1/pose", _pose(1), now)
    printer.on_bad("natnav/ute1/pose", "junk")
    assert printer.received == 1 and printer.bad == 1
    assert out.getvalue().startswith("natnav/ute1/pose  n=1 rate=0.0Hz")
    st = KeyStats()
    for i in range(11):
        st.add(_pose(i), now_s=100.0 + 0.1 * i, rx_ns=0)
    assert abs(st.rate_hz() - 10.0) < 1e-9
    st.add(_pose(0), now_s=200.0, rx_ns=0)  # old arrivals leave the window
    assert st.rate_hz() == 0.0 and st.count == 12
