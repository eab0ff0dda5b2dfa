"""The HIL contract: one suite, every CAN transport (real SocketCAN vcan0, slcan on a pty).

hw_sim's sinks put frames packed with :mod:`protocol.can` on the bus; the real natnav
gateway (:mod:`services.gateway`, in-process, see :mod:`tests.hil.receiver`) reads
them through python-can with kernel-style filters, checks them with the DBC and
publishes odometry. Counts are taken at both ends and written to the ledger. Rates and
lengths come from :mod:`tests.hil.profile` (scaled for the QEMU guest); the assertions
do not change.
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from tests.hil.frames import Frame, FrameSource, send_paced
from tests.hil.ledger import Ledger, LedgerEntry
from tests.hil.links import CanLink
from tests.hil.profile import Profile
from tests.hil.receiver import GatewayReceiver, ReceiverCounts

pytestmark = pytest.mark.hil

#: How long a (re)connection may take before the test fails, seconds.
CONNECT_TIMEOUT_S = 30.0


@pytest.fixture
def gateway(link: CanLink) -> Iterator[GatewayReceiver]:
    """The gateway running on the link's far side, connected and ready."""
    with GatewayReceiver(*link.gateway_side()) as gw:
        assert gw.wait_connected(CONNECT_TIMEOUT_S), "gateway never opened the link"
        assert gw.wait_for(lambda _c: link.ready(), CONNECT_TIMEOUT_S), "link never ready"
        yield gw


def _wire(frames: list[Frame]) -> list[tuple[int, bytes]]:
    return [(f.arbitration_id, f.data) for f in frames]


def assert_odometry_matches_truth(
    counts: ReceiverCounts, frames: list[Frame], *, clean: bool = True
) -> int:
    """Check the gateway's odometry against what hw_sim sent; return the number of
    messages that used the previous sample's steering.

    One odometry per encoder frame, in order, with the encoder's raw counts and a speed
    equal to hw_sim's truth within one raw count. The steering is the gateway's
    documented pairing: the same sample's frame, or, when that one came later than
    the pairing window, the previous sample's (one sample, 25 ms, old); either way its
    raw count is the one sent and the angle equals that sample's truth within half a
    count. On a ``clean`` stream (no bad frames) odometry is valid from the third
    sample on (the parser's hysteresis: 3 good frames).
    """
    profile = FrameSource(max_pairs=1).profile
    speed_quantum_mps = profile.speed_mps_per_count
    steer_quantum_rad = abs(profile.steer_gain * profile.steer_rad_per_count)
    encoders = [f for f in frames if f.name == "WheelEncoder"]
    steering = {f.pair: f for f in frames if f.name == "SteeringLvdt"}
    assert len(counts.odometry) == len(encoders)
    one_old = 0
    for odo, enc in zip(counts.odometry, encoders, strict=True):
        assert odo.encoder_ticks == enc.values["encoder_ticks"]
        assert odo.speed_raw_counts == enc.values["speed_raw_counts"]
        assert abs(odo.wheel_speed_mps - enc.speed_mps) < speed_quantum_mps
        same, previous = steering[enc.pair], steering.get(enc.pair - 1)
        steer = same
        if odo.steer_raw_counts != same.values["steer_raw_counts"] and previous is not None:
            steer = previous
            one_old += 1
        assert odo.steer_raw_counts == steer.values["steer_raw_counts"], enc.pair
        assert abs(odo.steer_rad - steer.steer_rad) <= 0.5 * steer_quantum_rad + 1e-12
        if clean:
            assert odo.header.valid or enc.pair < 3
    return one_old


def test_nominal_rate_zero_loss(
    transport: str, link: CanLink, gateway: GatewayReceiver, profile: Profile, ledger: Ledger
) -> None:
    """At the vehicle's rate every frame sent is decoded, and odometry equals the truth."""
    frames = FrameSource().take(profile.nominal_frames)
    result = send_paced(link, _wire(frames), profile.nominal_rate_hz, group=2)
    gateway.wait_for(lambda c: c.decoded >= result.sent, profile.settle_timeout_s)
    gateway.flush()
    counts = gateway.counts
    entry = LedgerEntry("nominal", transport, result.sent, counts.decoded, rate_hz=result.rate_hz)
    ledger.record(entry)
    assert result.refused == 0
    assert result.sent == len(frames)
    assert counts.decoded == result.sent
    assert (counts.rejected, counts.lost, counts.unexpected_id) == (0, 0, 0)
    entry.steer_one_sample_old = assert_odometry_matches_truth(counts, frames)
    assert gateway.health_status() == "ok"


def test_bad_frames_counted_and_dropped(
    transport: str, link: CanLink, gateway: GatewayReceiver, profile: Profile, ledger: Ledger
) -> None:
    """Bad checksum, stale counter and wrong DLC are each counted and never decoded."""
    good = FrameSource().take(60)
    wire: list[tuple[int, bytes]] = []
    injected = {"checksum": 0, "counter": 0, "dlc": 0}
    for k, f in enumerate(good):
        kind = ("checksum", "counter", "dlc", None, None)[k % 5]
        if kind == "checksum":
            # The corrupted copy comes first, so the good frame's counter still follows.
            bad = bytearray(f.data)
            bad[7] ^= 0x5A
            wire += [(f.arbitration_id, bytes(bad)), (f.arbitration_id, f.data)]
        elif kind == "dlc":
            wire += [(f.arbitration_id, f.data[:7]), (f.arbitration_id, f.data)]
        elif kind == "counter":
            # The same frame twice: the second carries a stale (repeated) counter.
            wire += [(f.arbitration_id, f.data), (f.arbitration_id, f.data)]
        else:
            wire.append((f.arbitration_id, f.data))
            continue
        injected[kind] += 1
    result = send_paced(link, wire, profile.nominal_rate_hz * 4)
    n_bad = sum(injected.values())
    gateway.wait_for(lambda c: c.decoded + c.rejected >= result.sent, profile.settle_timeout_s)
    gateway.flush()
    counts = gateway.counts
    ledger.record(
        LedgerEntry(
            "bad_frames", transport, len(good), counts.decoded,
            bad_frames_sent=n_bad, bad_frames_rejected=counts.rejected,
        )
    )  # fmt: skip
    assert result.sent == len(wire)
    assert (counts.checksum, counts.counter, counts.dlc) == (
        injected["checksum"],
        injected["counter"],
        injected["dlc"],
    )
    assert counts.decoded == len(good)
    assert counts.lost == 0
    assert_odometry_matches_truth(counts, good, clean=False)
    drops = gateway.health.drops()
    assert (drops["bad_checksum"], drops["stale_counter"], drops["bad_dlc"]) == (
        injected["checksum"],
        injected["counter"],
        injected["dlc"],
    )


def test_unknown_ids_counted_and_never_decoded(
    transport: str, link: CanLink, gateway: GatewayReceiver, profile: Profile, ledger: Ledger
) -> None:
    """Frames with ids outside the DBC reach the gateway (no kernel filters by default:
    a flooded or misconfigured bus must be seen) and are each counted as unknown_id,
    never decoded; the vehicle's frames between them decode as usual."""
    good = FrameSource().take(40)
    foreign_ids = (0x000, 0x111, 0x121, 0x210, 0x7FF)
    wire: list[tuple[int, bytes]] = []
    for k, f in enumerate(good):
        wire.append((foreign_ids[k % len(foreign_ids)], bytes(range(8))))
        wire.append((f.arbitration_id, f.data))
    result = send_paced(link, wire, profile.nominal_rate_hz * 4)
    gateway.wait_for(lambda c: c.decoded >= len(good) and c.unexpected_id >= len(good),
                     profile.settle_timeout_s)
    gateway.flush()
    counts = gateway.counts
    ledger.record(
        LedgerEntry(
            "unknown_ids", transport, len(good), counts.decoded,
            bad_frames_sent=len(good), bad_frames_rejected=counts.unexpected_id,
        )
    )  # fmt: skip
    assert result.sent == len(wire)
    assert counts.unexpected_id == len(good)
    assert gateway.gateway.can is not None and gateway.gateway.can.frames_in == len(wire)
    assert gateway.gateway.can.foreign_frames == len(good)
    assert counts.rejected == 0
    assert counts.decoded == len(good)
    assert_odometry_matches_truth(counts, good)


def test_link_down_then_up_recovers(
    transport: str, link: CanLink, gateway: GatewayReceiver, profile: Profile, ledger: Ledger
) -> None:
    """Down mid-run: health reports the outage and sends are refused; up: the same
    gateway recovers without a restart and decodes every frame sent afterwards."""
    source = FrameSource()
    before = source.take(40)
    first = send_paced(link, _wire(before), profile.nominal_rate_hz, group=2)
    assert gateway.wait_for(lambda c: c.decoded >= first.sent, profile.settle_timeout_s)
    assert gateway.health_status() == "ok"

    link.down()
    assert gateway.wait_for(lambda c: c.failures >= 1, CONNECT_TIMEOUT_S), "outage not seen"
    # While the interface is down the gateway retries with backoff; a socketcan socket
    # can even be reopened on a down interface and looks up until its next read fails,
    # so health is sampled until it reports the outage.
    assert gateway.wait_for(lambda _c: gateway.health_status() == "degraded", CONNECT_TIMEOUT_S)
    assert gateway.wait_for(lambda _c: not gateway.connected, CONNECT_TIMEOUT_S)
    # The last frame again: refused while down (and stale, so it would be counted if not).
    assert not link.send(before[-1].arbitration_id, before[-1].data)

    link.up()
    assert gateway.wait_for(lambda c: c.reconnects >= 1, CONNECT_TIMEOUT_S), "no reconnect"
    assert gateway.wait_connected(CONNECT_TIMEOUT_S)
    assert gateway.wait_for(lambda _c: link.ready(), CONNECT_TIMEOUT_S), "not ready after up"
    after = source.take(40)
    second = send_paced(link, _wire(after), profile.nominal_rate_hz, group=2)
    gateway.wait_for(lambda c: c.decoded >= first.sent + second.sent, profile.settle_timeout_s)
    gateway.flush()
    counts = gateway.counts
    ledger.record(LedgerEntry("link_down_up", transport, first.sent + second.sent, counts.decoded))
    assert (first.sent, second.sent) == (len(before), len(after))
    assert counts.rejected == 0
    assert counts.lost == 0
    assert counts.decoded == first.sent + second.sent
    assert_odometry_matches_truth(counts, before + after)
    # Health reported the outage and clears once frames flow again (after its hold).
    assert gateway.wait_for(lambda _c: gateway.health_status() == "ok", CONNECT_TIMEOUT_S)
    assert gateway.health.counts()["can_reconnects"] >= 1
    assert gateway.connected


def test_burst_zero_loss(
    transport: str, link: CanLink, gateway: GatewayReceiver, profile: Profile, ledger: Ledger
) -> None:
    """A burst at the profile's burst rate: every frame decoded, odometry equals truth."""
    frames = FrameSource().take(profile.burst_frames)
    result = send_paced(link, _wire(frames), profile.burst_rate_hz, group=2)
    gateway.wait_for(lambda c: c.decoded >= result.sent, profile.settle_timeout_s)
    gateway.flush()
    counts = gateway.counts
    entry = LedgerEntry("burst", transport, result.sent, counts.decoded, rate_hz=result.rate_hz)
    ledger.record(entry)
    assert result.sent == len(frames)
    assert counts.decoded == result.sent
    assert (counts.rejected, counts.lost) == (0, 0)
    entry.steer_one_sample_old = assert_odometry_matches_truth(counts, frames)
