"""The laser half of the HIL path: hw_sim's LMS telegrams into the real gateway.

hw_sim's laser sinks (a serial pseudo-terminal, or UDP datagrams to loopback) carry
SICK LMS2xx measured-values telegrams encoded by :mod:`protocol.lms`; the gateway
(in-process, CAN off) reads them with its serial or UDP link and publishes scans.
Every telegram sent must become one scan, in order, with the ranges sent (cm
quantisation), and the no-return code and the beams that see the ute marked invalid.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from hw_sim.transports.laser_link import PtyLaserSink, UdpLaserSink
from protocol.lms import encode_datagram, encode_measured_values
from protocol.messages import LaserScan
from protocol.vehicle import load_profile
from services.gateway.app import DEFAULTS, Gateway
from services.runtime.config import flatten
from services.runtime.health import HealthState

pytestmark = pytest.mark.hil

#: Beams of the ute's LMS (180 degrees in 0.5 degree steps).
N_BEAMS = 361
#: The LMS code for "no return" in the 13-bit range field (8191 cm).
NO_RETURN_CM = 8191
#: Scans sent, and their rate (the LMS's slowest mode), frames/s.
N_SCANS = 10
SCAN_RATE_HZ = 5.0


def scan_words(k: int) -> np.ndarray:
    """(361,) uint16 range words of scan ``k``, cm: a wall that moves, with no-returns."""
    beams = np.arange(N_BEAMS)
    cm = 500 + 3 * k + (beams * 7) % 900
    cm[(beams + k) % 37 == 0] = NO_RETURN_CM
    return cm.astype(np.uint16)


class _Scans:
    def __init__(self) -> None:
        self.items: list[LaserScan] = []
        self._lock = threading.Lock()

    def append(self, scan: LaserScan) -> None:
        with self._lock:
            self.items.append(scan)

    def __len__(self) -> int:
        with self._lock:
            return len(self.items)


@pytest.fixture(params=["pty", "udp"])
def laser_link(
    request: pytest.FixtureRequest, free_port: Callable[[], int]
) -> Iterator[tuple[str, PtyLaserSink | UdpLaserSink, dict[str, object]]]:
    """A hw_sim laser sink and the gateway settings that read it."""
    if request.param == "pty":
        pty_sink = PtyLaserSink(write_timeout_s=2.0)
        try:
            yield "pty", pty_sink, {"laser.transport": "serial", "laser.port": pty_sink.path}
        finally:
            pty_sink.close()
    else:
        port = free_port()
        udp_sink = UdpLaserSink(port)
        try:
            yield "udp", udp_sink, {"laser.transport": "udp", "laser.udp_port": port}
        finally:
            udp_sink.close()


def test_every_telegram_becomes_a_scan(
    laser_link: tuple[str, PtyLaserSink | UdpLaserSink, dict[str, object]],
) -> None:
    kind, sink, settings = laser_link
    cfg = flatten(DEFAULTS)
    cfg.update({"can.enabled": False, "reconnect.initial_s": 0.02, **settings})
    scans = _Scans()
    health = HealthState("gateway", "hil-laser", time.monotonic_ns())
    gw = Gateway(cfg, publish_odometry=lambda _o: None, publish_scan=scans.append, health=health)
    gw.start()
    try:
        assert gw.laser_link is not None
        deadline = time.monotonic() + 30.0
        while not gw.laser_link.status.up and time.monotonic() < deadline:
            time.sleep(0.01)
        assert gw.laser_link.status.up, "gateway never opened the laser link"
        encode = encode_measured_values if kind == "pty" else encode_datagram
        start = time.perf_counter()
        for k in range(N_SCANS):
            delay_s = start + k / SCAN_RATE_HZ - time.perf_counter()
            if delay_s > 0:
                time.sleep(delay_s)
            assert sink.send(encode(scan_words(k)))
        deadline = time.monotonic() + 30.0
        while len(scans) < N_SCANS and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        gw.stop()
    assert len(scans) == N_SCANS
    assert sink.stats.sent == N_SCANS and sink.stats.dropped == 0
    masked = np.zeros(N_BEAMS, dtype=bool)
    masked[list(load_profile("acfr_ute").laser.masked_beams)] = True  # they see the ute
    for k, scan in enumerate(scans.items):
        cm = scan_words(k).astype(np.float64)
        returned = (cm != NO_RETURN_CM) & ~masked
        ranges = np.asarray(scan.ranges_m, dtype=np.float64)
        assert ranges.shape == (N_BEAMS,)
        np.testing.assert_allclose(ranges[returned], cm[returned] * 0.01, atol=1e-6)
        assert np.all(np.isnan(ranges[~returned]))
    assert sum(health.drops().values()) == 0
