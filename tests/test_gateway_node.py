"""The gateway as a subprocess: slcan on a pty + LMS on a serial pty (or UDP) -> Zenoh.

The test plays the vehicle: it serves slcan text frames and LMS telegrams on
pseudo-terminals behind stable symlinks, and listens on Zenoh (loopback, free port) for
odometry, scans and health. Robustness: bad CAN frames, a garbage serial stream and a
truncated telegram are counted in health, nothing crashes; the CAN pty disappears and
comes back, the gateway reconnects and health reports the outage.
"""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from protocol.can import CanPacker
from protocol.lms import encode_measured_values
from protocol.messages import Health, LaserScan, Odometry, decode
from protocol.paths import INSTALL_ROOT
from protocol.streams import key_for
from protocol.vehicle import load_profile
from services.runtime.session import open_session
from tests.conftest import StopProcess
from tests.test_gateway_helpers import PtyPort, slcan_line, wait_until

VID = "gwtest"
PROFILE = load_profile("acfr_ute")


class _Bus:
    """Zenoh subscriber side of the test: collects decoded odometry, scans, health."""

    def __init__(self, port: int) -> None:
        self.session = open_session(listen=[f"tcp/127.0.0.1:{port}"])
        self.lock = threading.Lock()
        self.odometry: list[Odometry] = []
        self.scans: list[LaserScan] = []
        self.health: list[Health] = []
        self._subs = [
            self.session.declare_subscriber(key_for("odometry", VID), self._sink(Odometry, self.odometry)),
            self.session.declare_subscriber(key_for("scan", VID), self._sink(LaserScan, self.scans)),
            self.session.declare_subscriber(key_for("health", VID, service="gateway"),
                                            self._sink(Health, self.health)),
        ]

    def _sink(self, cls: type, out: list) -> Callable[[object], None]:  # type: ignore[type-arg]
        def cb(sample) -> None:  # type: ignore[no-untyped-def]
            msg = decode(sample.payload.to_bytes(), cls)
            with self.lock:
                out.append(msg)
        return cb

    def last_health(self) -> Health | None:
        with self.lock:
            return self.health[-1] if self.health else None

    def n(self, what: str) -> int:
        with self.lock:
            return len(getattr(self, what))

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self.session.close()


@pytest.fixture
def zenoh_port(free_port: Callable[[], int]) -> int:
    return free_port()


def _start_gateway(port: int, *sets: str) -> subprocess.Popen[bytes]:
    args = [sys.executable, "-m", "services.cli", "gateway", "--vehicle-id", VID,
            "--connect", f"tcp/127.0.0.1:{port}", "--set", "health_period_s=0.25",
            "--set", "reconnect.initial_s=0.05", "--set", "reconnect.max_s=0.3"]
    for s in sets:
        args += ["--set", s]
    env = dict(os.environ, PYTHONPATH=str(INSTALL_ROOT))
    return subprocess.Popen(args, cwd=INSTALL_ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)


class _Vehicle:
    """Writes slcan frames of a steady drive and LMS telegrams, in a thread."""

    def __init__(self, can_port: PtyPort, laser_write: Callable[[bytes], None]) -> None:
        self.can_port = can_port
        self.laser_write = laser_write
        self.packer = CanPacker()
        self.ticks = 0
        self.k = 0
        self.speed_raw = PROFILE.speed_raw(2.0)
        self.steer_raw = PROFILE.steer_raw(0.1)
        self.words = (np.arange(361, dtype=np.uint16) % 500 + 300).astype(np.uint16)
        self.words[200] = 8191  # a no-return code
        self.can_on = threading.Event()
        self.can_on.set()
        self.laser_on = threading.Event()
        self.laser_on.set()
        self.extra_laser: list[bytes] = []
        self.lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)

    def _run(self) -> None:
        while not self._stop.wait(0.025):
            self.k += 1
            if self.can_on.is_set():
                self.ticks += self.speed_raw
                try:
                    self.can_port.write(
                        slcan_line(*self.packer.encode_steering(self.steer_raw))
                        + slcan_line(*self.packer.encode_wheel_encoder(self.ticks, self.speed_raw))
                    )
                    self.can_port.drain()
                except (OSError, AssertionError):
                    pass
            if self.k % 8 == 0:
                with self.lock:
                    if not self.laser_on.is_set():
                        continue
                    extra, self.extra_laser = self.extra_laser, []
                    for blob in [*extra, encode_measured_values(self.words)]:
                        with contextlib.suppress(OSError):
                            self.laser_write(blob)


def test_gateway_process_robustness_and_reconnection(
    tmp_path: Path, zenoh_port: int, stop_process: StopProcess
) -> None:
    can_port = PtyPort(tmp_path / "slcan0")
    laser_port = PtyPort(tmp_path / "lms0")
    vehicle = _Vehicle(can_port, laser_port.write)
    bus = _Bus(zenoh_port)  # listens; the gateway connects to it
    proc = _start_gateway(
        zenoh_port, "can.interface=slcan", f"can.channel={can_port.path}",
        "can.sleep_after_open_s=0.0", "laser.transport=serial", f"laser.port={laser_port.path}",
    )
    try:
        vehicle.start()
        assert wait_until(lambda: bus.n("odometry") >= 20 and bus.n("scans") >= 2, 20), (
            proc.poll(), bus.n("odometry"), bus.n("scans"))
        # --- odometry and scans are the vehicle's values
        with bus.lock:
            odom = bus.odometry[-1]
            scan = bus.scans[-1]
        assert odom.header.valid and odom.header.source == "gateway"
        assert odom.wheel_speed_mps == pytest.approx(2.0, abs=PROFILE.speed_mps_per_count)
        assert odom.steer_rad == pytest.approx(0.1, abs=PROFILE.steer_rad_per_count * 2)
        # the stamp is the sample's time on the tracked device clock (the pty adapter here
        # does not stamp: the sample counter), never after the frame was received
        assert odom.hw_stamp_ns is None
        assert 0 <= odom.rx_stamp_ns - odom.header.stamp_ns < 500_000_000
        assert abs(odom.rx_stamp_ns - time.time_ns()) < 5e9
        assert scan.ranges_m.shape == (361,) and np.isnan(scan.ranges_m[200])
        assert np.isnan(scan.ranges_m[:7]).all()
        assert scan.ranges_m[300] == pytest.approx(((300 % 500) + 300) / 100, abs=1e-4)
        assert scan.angle_min_rad == pytest.approx(-np.pi / 2)
        seqs = [o.header.seq for o in bus.odometry[-10:]]
        assert seqs == list(range(seqs[0], seqs[0] + 10))

        # --- bad input: bad CAN frames, a garbage stream and a truncated telegram
        i, d = CanPacker().encode_steering(2000)
        can_port.write(slcan_line(i, d[:7] + bytes([d[7] ^ 0xFF]))  # bad checksum
                       + slcan_line(i, d[:5])                       # wrong DLC
                       + slcan_line(0x321, d)                       # not ours: filtered
                       + b"tQQQ8zz\r"                               # garbled slcan line
                       + bytes(range(128, 256)) + b"\r")            # line noise
        rng = np.random.default_rng(3)
        garbage = rng.integers(0, 256, 3000).astype(np.uint8)
        garbage[::97] = 0x02
        tel = encode_measured_values(vehicle.words)
        with vehicle.lock:
            vehicle.extra_laser += [garbage.tobytes(), tel[:300]]  # truncated, then a good one
        scans_before = bus.n("scans")

        def drops_seen() -> bool:
            h = bus.last_health()
            return (h is not None
                    and all(h.drops.get(r, 0) >= 1 for r in ("bad_checksum", "bad_dlc", "bad_crc"))
                    and h.counts.get("can_bad_lines", 0) >= 1
                    and h.counts.get("laser_garbage_bytes", 0) >= 1000)
        assert wait_until(drops_seen, 10), bus.last_health()
        assert wait_until(lambda: bus.n("scans") >= scans_before + 2, 10)
        h = bus.last_health()
        assert h is not None and h.counts.get("can_reconnects", 0) == 0  # noise is not an outage
        assert proc.poll() is None  # nothing crashed

        # --- the CAN device disappears: health reports the outage ...
        vehicle.can_on.clear()
        can_port.vanish()
        n_before = bus.n("odometry")

        def outage_seen() -> bool:
            h = bus.last_health()
            return h is not None and h.status == "degraded" and h.metrics.get("can_up") == 0.0
        assert wait_until(outage_seen, 10), bus.last_health()
        h = bus.last_health()
        assert h is not None and "can" in h.last_error
        assert h.counts.get("can_link_failures", 0) >= 1
        # ... and comes back: the gateway reconnects, odometry flows, health recovers.
        can_port.reappear()
        vehicle.can_on.set()
        assert wait_until(lambda: bus.n("odometry") >= n_before + 20, 15)

        def recovered() -> bool:
            h = bus.last_health()
            return h is not None and h.status == "ok" and h.counts.get("can_reconnects") == 1
        assert wait_until(recovered, 10), bus.last_health()

        # --- the laser port dies in the middle of a telegram: counted as truncated
        with vehicle.lock:
            vehicle.laser_on.clear()
            laser_port.write(tel[:400])
        time.sleep(0.3)  # let the gateway read the partial telegram
        laser_port.vanish()

        def truncated_seen() -> bool:
            h = bus.last_health()
            return (h is not None and h.drops.get("truncated", 0) == 1
                    and h.metrics.get("laser_up") == 0.0)
        assert wait_until(truncated_seen, 10), bus.last_health()
        n_scans = bus.n("scans")
        laser_port.reappear()
        vehicle.laser_on.set()
        assert wait_until(lambda: bus.n("scans") >= n_scans + 2, 10)

        def laser_back() -> bool:
            h = bus.last_health()
            return h is not None and h.counts.get("laser_reconnects") == 1 and h.status == "ok"
        assert wait_until(laser_back, 10), bus.last_health()
        assert proc.poll() is None
    finally:
        vehicle.stop()
        stopped = stop_process(proc)
        bus.close()
        can_port.close()
        laser_port.close()
    err = stopped.stderr.decode(errors="replace")
    assert stopped.returncode == 0, err
    assert "can link down" in err and "can link up again (reconnect 1)" in err, err


def test_gateway_process_udp_laser(
    free_port: Callable[[], int], stop_process: StopProcess
) -> None:
    zport, uport = free_port(), free_port()
    bus = _Bus(zport)
    proc = _start_gateway(zport, "can.enabled=false", "laser.transport=udp",
                          f"laser.udp_port={uport}")
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        words = np.full(361, 1234, np.uint16)
        good = encode_measured_values(words)
        bad = bytearray(good)
        bad[50] ^= 1

        def send_and_wait() -> bool:
            tx.sendto(good, ("127.0.0.1", uport))
            tx.sendto(bytes(bad), ("127.0.0.1", uport))
            tx.sendto(b"\x02\x80junk", ("127.0.0.1", uport))
            h = bus.last_health()
            return (bus.n("scans") >= 3 and h is not None and h.drops.get("bad_framing", 0) >= 1
                    and h.metrics.get("laser_up") == 1.0 and h.counts.get("laser_scans_out", 0) >= 3)
        assert wait_until(send_and_wait, 20, step_s=0.1), (proc.poll(), bus.n("scans"))
        with bus.lock:
            scan = bus.scans[-1]
        assert scan.ranges_m[100] == pytest.approx(12.34, abs=1e-4)
        h = bus.last_health()
        assert h is not None and h.drops.get("bad_crc", 0) >= 1
        assert "can_up" not in h.metrics and h.counts["laser_telegrams"] >= 3
    finally:
        tx.close()
        stopped = stop_process(proc)
        bus.close()
    assert stopped.returncode == 0, stopped.stderr.decode(errors="replace")


def test_gateway_cli_rejects_bad_config() -> None:
    from services.gateway.node import cli

    assert cli(["--set", "can.interfacex=slcan"]) == 2
    assert cli(["--set", "laser.transport=carrier-pigeon", "--set", "can.enabled=false"]) == 2
