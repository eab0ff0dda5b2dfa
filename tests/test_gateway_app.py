"""Gateway wiring in-process (no Zenoh): virtual CAN + UDP laser -> publish callables, health."""

from __future__ import annotations

import socket
import time
from collections.abc import Callable, Iterator

import can
import numpy as np
import pytest

from protocol.can import CanPacker
from protocol.lms import encode_measured_values
from protocol.messages import LaserScan, Odometry
from services.gateway.app import DEFAULTS, Gateway
from services.runtime.config import load_config
from services.runtime.health import HealthState
from tests.test_gateway_helpers import wait_until


@pytest.fixture
def gateway(free_port: Callable[[], int]) -> Iterator[tuple[Gateway, list[Odometry], list[LaserScan], int]]:
    udp_port = free_port()
    cfg = load_config("gateway", DEFAULTS, [
        "--set", "can.interface=virtual", "--set", "can.channel=gw-app-test",
        "--set", "laser.transport=udp", "--set", f"laser.udp_port={udp_port}",
        "--set", "can.silence_s=0.5", "--set", "laser.silence_s=0.5",
        "--set", "reconnect.initial_s=0.02", "--set", "health_period_s=0.2",
    ], environ={})
    odom: list[Odometry] = []
    scans: list[LaserScan] = []
    health = HealthState("gateway", "test", time.monotonic_ns())
    gw = Gateway(cfg, publish_odometry=odom.append, publish_scan=scans.append, health=health)
    gw.start()
    try:
        yield gw, odom, scans, udp_port
    finally:
        gw.stop()


def test_frames_and_datagrams_flow_and_health_follows(gateway) -> None:  # type: ignore[no-untyped-def]
    gw, odom, scans, udp_port = gateway
    assert wait_until(lambda: all(link.status.up for link in gw.links))
    packer = CanPacker()
    with can.Bus(interface="virtual", channel="gw-app-test") as tx, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as utx:
        for k in range(10):
            for arb_id, data in (packer.encode_steering(2022),
                                 packer.encode_wheel_encoder(k * 50, 50)):
                tx.send(can.Message(arbitration_id=arb_id, data=data, is_extended_id=False))
        utx.sendto(encode_measured_values(np.full(361, 700, np.uint16)), ("127.0.0.1", udp_port))
        assert wait_until(lambda: len(odom) == 10 and len(scans) == 1)
        assert gw.update_health() == "ok"
        counts = gw.health.counts()
        assert counts["can_frames_ok"] == 20 and counts["can_odometry_out"] == 10
        assert counts["laser_scans_out"] == 1
        assert odom[-1].header.valid and odom[-1].wheel_speed_mps > 0
        assert scans[0].ranges_m[100] == pytest.approx(7.0)
    # Silence on both links: degraded (the links are still up), then data -> ok after
    # the hold of 3 health periods.
    now = time.time_ns()
    assert gw.update_health(now + 1_000_000_000) == "degraded"
    assert gw.health.latest(time.monotonic_ns(), now).status == "degraded"
    later = now + 1_300_000_000
    gw.can_link.status.last_data_ns = later  # type: ignore[union-attr]
    gw.laser_link.status.last_data_ns = later  # type: ignore[union-attr]
    assert gw.update_health(later) == "degraded"  # within the hold after the outage
    assert gw.update_health(later + 400_000_000) == "ok"


def test_bad_frames_become_health_drops(gateway) -> None:  # type: ignore[no-untyped-def]
    gw, odom, _, udp_port = gateway
    assert wait_until(lambda: all(link.status.up for link in gw.links))
    packer = CanPacker()
    i, d = packer.encode_steering(2022)
    with can.Bus(interface="virtual", channel="gw-app-test") as tx, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as utx:
        tx.send(can.Message(arbitration_id=i, data=d[:4], is_extended_id=False))
        tx.send(can.Message(arbitration_id=i, data=d[:7] + bytes([d[7] ^ 0xFF]),
                            is_extended_id=False))
        utx.sendto(b"\x02\x80junk", ("127.0.0.1", udp_port))
        assert wait_until(lambda: sum(gw.health.drops().values()) >= 3)
    drops = gw.health.drops()
    assert drops["bad_dlc"] == 1 and drops["bad_framing"] == 1 and drops["bad_checksum"] == 1
    assert odom == []
    assert gw.health.latest(time.monotonic_ns(), time.time_ns()).status == "degraded"


def test_every_frame_is_counted_and_foreign_traffic_warns(gateway) -> None:  # type: ignore[no-untyped-def]
    """No kernel filters by default: unknown ids, extended and remote frames reach the
    gateway and are counted; above can.foreign_warn_fps (20) health says so ([5/8] 5)."""
    gw, odom, _, _ = gateway
    assert wait_until(lambda: all(link.status.up for link in gw.links))
    assert gw.can_link.can_filters == []  # type: ignore[union-attr]
    packer = CanPacker()
    t0 = time.time_ns()
    assert gw.update_health(t0) == "ok"
    foreign = ([can.Message(arbitration_id=0x321, data=bytes(8), is_extended_id=False)] * 30
               + [can.Message(arbitration_id=0x1ABCDEF0, data=bytes(4), is_extended_id=True)] * 20
               + [can.Message(arbitration_id=0x200, is_remote_frame=True, is_extended_id=False)] * 10)
    with can.Bus(interface="virtual", channel="gw-app-test") as tx:
        for m in foreign:
            tx.send(m)
        for k in range(5):
            for arb_id, data in (packer.encode_steering(2022),
                                 packer.encode_wheel_encoder(k * 50, 50)):
                tx.send(can.Message(arbitration_id=arb_id, data=data, is_extended_id=False))
        assert wait_until(lambda: gw.can.frames_in == 70)  # type: ignore[union-attr]
    drops = gw.health.drops()
    assert (drops["unknown_id"], drops["extended_id"], drops["remote_frame"]) == (30, 20, 10)
    assert len(odom) == 5  # the vehicle's frames still make odometry
    # 60 foreign frames within one second of health time: 60 frames/s > 20
    assert gw.update_health(t0 + 1_000_000_000) == "degraded"
    h = gw.health.latest(time.monotonic_ns(), t0)
    assert h.metrics["can_foreign_fps"] == pytest.approx(60.0)
    assert h.metrics["can_bus_fps"] == pytest.approx(70.0)
    assert h.counts["can_foreign_frames"] == 60
    # (the links are silent at the health time given: those problems are named too)
    assert ("foreign CAN traffic 60 frames/s > 20 (top ids 0x321 x30, 0x1ABCDEF0 (ext) x20, "
            "0x200 x10)") in h.last_error, h.last_error
    # a quiet period after it: the rate falls, the warning ends (after the outage hold)
    assert gw.update_health(t0 + 2_000_000_000) == "degraded"
    assert gw.health.latest(time.monotonic_ns(), t0).metrics["can_foreign_fps"] == 0.0


def test_kernel_filters_can_be_turned_on(free_port: Callable[[], int]) -> None:
    cfg = load_config("gateway", DEFAULTS, [
        "--set", "can.interface=virtual", "--set", "can.channel=gw-filters",
        "--set", "laser.enabled=false", "--set", "can.kernel_filters=true"], environ={})
    gw = Gateway(cfg, publish_odometry=lambda m: None, publish_scan=lambda m: None,
                 health=HealthState("gateway", "test", time.monotonic_ns()))
    assert gw.can_link is not None and gw.can is not None
    assert {f["can_id"] for f in gw.can_link.can_filters} == set(gw.can.frame_ids())


def test_telegrams_of_an_unknown_layout_name_their_drop_in_health_and_in_the_demo(
        gateway) -> None:  # type: ignore[no-untyped-def]
    """Telegrams come, no scan does: the gateway's health says why in one line (the drop
    reason, its count and what the telegram had), and ``natnav demo`` stops with it."""
    from services.demo.run import no_scans_reason  # noqa: PLC0415 - the demo's side

    gw, _odom, scans, udp_port = gateway
    assert wait_until(lambda: all(link.status.up for link in gw.links))
    assert gw.laser_stall() == ""  # nothing came in yet: nothing to say
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as utx:
        for _ in range(5):
            utx.sendto(encode_measured_values(np.full(250, 700, np.uint16)),
                       ("127.0.0.1", udp_port))
        assert wait_until(lambda: gw.health.drops().get("beam_count", 0) == 5)
    assert scans == []
    gw.update_health()
    line = gw.health.latest(time.monotonic_ns(), time.time_ns()).last_error
    assert line.startswith("gateway dropped 5 laser telegrams: beam_count (telegram of 250 "
                           "values: no LMS2xx layout"), line

    class _Col:  # what the demo's collector holds: the services' latest health
        health = {"gateway": gw.health.latest(time.monotonic_ns(), time.time_ns())}

    assert no_scans_reason(_Col(), 10.0) == line  # type: ignore[arg-type]
