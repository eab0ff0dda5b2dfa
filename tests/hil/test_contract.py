"""The HIL contract: one suite, every CAN transport (real SocketCAN vcan0, slcan on a pty).

Frames are packed with :mod:`protocol.can` on the bus side, received through python-can
on the gateway side by :class:`tests.hil.receiver.Receiver` and parsed with the DBC.
Counts are taken at both ends and written to the ledger. Rates and lengths come from
:mod:`tests.hil.profile` (scaled for the QEMU guest); the assertions do not change.
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from protocol.can import CanParser
from tests.hil.frames import Frame, FrameSource, send_paced
from tests.hil.ledger import Ledger, LedgerEntry
from tests.hil.links import CanLink
from tests.hil.profile import Profile
from tests.hil.receiver import Receiver

pytestmark = pytest.mark.hil

#: How long a (re)connection may take before the test fails, seconds.
CONNECT_TIMEOUT_S = 30.0


@pytest.fixture
def receiver(link: CanLink) -> Iterator[Receiver]:
    """A running receive loop on the link's gateway side, connected and ready."""
    with Receiver(link.open_bus, CanParser()) as rx:
        assert rx.wait_connected(CONNECT_TIMEOUT_S), "receiver never connected"
        assert _wait_ready(link, rx), "link never became ready"
        yield rx
    assert rx.error is None, f"receive loop died: {rx.error!r}"


def _wait_ready(link: CanLink, rx: Receiver) -> bool:
    return rx.wait_for(lambda _counts: link.ready(), CONNECT_TIMEOUT_S)


def _wire(frames: list[Frame]) -> list[tuple[int, bytes]]:
    return [(f.arbitration_id, f.data) for f in frames]


def _decoded_values(rx: Receiver) -> list[tuple[str, dict[str, int]]]:
    return [(p.name, p.values) for p in rx.counts.frames]


def _truth(frames: list[Frame]) -> list[tuple[str, dict[str, int]]]:
    return [(f.name, f.values) for f in frames]


def test_nominal_rate_zero_loss(
    transport: str, link: CanLink, receiver: Receiver, profile: Profile, ledger: Ledger
) -> None:
    """At the vehicle's rate every frame sent is decoded, in order, with its values."""
    frames = FrameSource().take(profile.nominal_frames)
    result = send_paced(link, _wire(frames), profile.nominal_rate_hz)
    receiver.wait_for(lambda c: c.decoded >= result.sent, profile.settle_timeout_s)
    ledger.record(
        LedgerEntry(
            "nominal", transport, result.sent, receiver.counts.decoded, rate_hz=result.rate_hz
        )
    )
    assert result.refused == 0
    assert result.sent == len(frames)
    assert receiver.counts.decoded == result.sent
    assert receiver.counts.rejected == 0
    assert _decoded_values(receiver) == _truth(frames)


def test_bad_frames_counted_and_dropped(
    transport: str, link: CanLink, receiver: Receiver, profile: Profile, ledger: Ledger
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
            wire.append((f.arbitration_id, bytes(bad)))
            wire.append((f.arbitration_id, f.data))
        elif kind == "dlc":
            wire.append((f.arbitration_id, f.data[:7]))
            wire.append((f.arbitration_id, f.data))
        elif kind == "counter":
            # A repeated frame: same counter as the one before it, i.e. stale.
            wire.append((f.arbitration_id, f.data))
            wire.append((f.arbitration_id, f.data))
        else:
            wire.append((f.arbitration_id, f.data))
            continue
        injected[kind] += 1
    result = send_paced(link, wire, profile.nominal_rate_hz * 4)
    n_bad = sum(injected.values())
    receiver.wait_for(lambda c: c.decoded + c.rejected >= result.sent, profile.settle_timeout_s)
    counts = receiver.counts
    ledger.record(
        LedgerEntry(
            "bad_frames",
            transport,
            len(good),
            counts.decoded,
            bad_frames_sent=n_bad,
            bad_frames_rejected=counts.rejected,
        )
    )
    assert result.sent == len(wire)
    assert (counts.checksum, counts.counter, counts.dlc) == (
        injected["checksum"],
        injected["counter"],
        injected["dlc"],
    )
    assert counts.decoded == len(good)
    assert _decoded_values(receiver) == _truth(good)


def test_unknown_ids_ignored_by_filters(
    transport: str, link: CanLink, receiver: Receiver, profile: Profile, ledger: Ledger
) -> None:
    """Frames with ids outside the DBC never reach the gateway side's parser."""
    good = FrameSource().take(40)
    foreign_ids = (0x000, 0x111, 0x121, 0x210, 0x7FF)
    wire: list[tuple[int, bytes]] = []
    for k, f in enumerate(good):
        wire.append((foreign_ids[k % len(foreign_ids)], bytes(range(8))))
        wire.append((f.arbitration_id, f.data))
    result = send_paced(link, wire, profile.nominal_rate_hz * 4)
    receiver.wait_for(lambda c: c.decoded >= len(good), profile.settle_timeout_s)
    counts = receiver.counts
    ledger.record(
        LedgerEntry(
            "unknown_ids",
            transport,
            len(good),
            counts.decoded,
            bad_frames_sent=len(good),
            bad_frames_rejected=len(good) - counts.unexpected_id,
        )
    )
    assert result.sent == len(wire)
    assert counts.unexpected_id == 0
    assert counts.rejected == 0
    assert counts.decoded == len(good)
    assert _decoded_values(receiver) == _truth(good)


def test_link_down_then_up_recovers(
    transport: str, link: CanLink, receiver: Receiver, profile: Profile, ledger: Ledger
) -> None:
    """Down mid-run: the outage is seen, sends are refused; up: the same loop recovers
    without a restart and decodes every frame sent afterwards."""
    source = FrameSource()
    before = source.take(40)
    first = send_paced(link, _wire(before), profile.nominal_rate_hz)
    assert receiver.wait_for(lambda c: c.decoded >= first.sent, profile.settle_timeout_s)

    link.down()
    assert receiver.wait_for(lambda c: c.outages >= 1, CONNECT_TIMEOUT_S), "outage not seen"
    assert not receiver.connected
    # The last frame again: refused while down (and stale, so it would be counted if not).
    assert not link.send(before[-1].arbitration_id, before[-1].data)

    link.up()
    assert receiver.wait_for(lambda c: c.reconnects >= 1, CONNECT_TIMEOUT_S), "no reconnect"
    assert _wait_ready(link, receiver), "link not ready after up"
    after = source.take(40)
    second = send_paced(link, _wire(after), profile.nominal_rate_hz)
    receiver.wait_for(lambda c: c.decoded >= first.sent + second.sent, profile.settle_timeout_s)
    counts = receiver.counts
    ledger.record(LedgerEntry("link_down_up", transport, first.sent + second.sent, counts.decoded))
    assert (first.sent, second.sent) == (len(before), len(after))
    assert counts.outages == 1
    assert counts.reconnects == 1
    assert counts.rejected == 0
    assert counts.decoded == first.sent + second.sent
    assert _decoded_values(receiver) == _truth(before + after)


def test_burst_zero_loss(
    transport: str, link: CanLink, receiver: Receiver, profile: Profile, ledger: Ledger
) -> None:
    """A burst at the profile's burst rate: every frame decoded, in order."""
    frames = FrameSource().take(profile.burst_frames)
    result = send_paced(link, _wire(frames), profile.burst_rate_hz)
    receiver.wait_for(lambda c: c.decoded >= result.sent, profile.settle_timeout_s)
    counts = receiver.counts
    ledger.record(
        LedgerEntry("burst", transport, result.sent, counts.decoded, rate_hz=result.rate_hz)
    )
    assert result.sent == len(frames)
    assert counts.decoded == result.sent
    assert counts.rejected == 0
    assert _decoded_values(receiver) == _truth(frames)
