"""The gateway side of the HIL suite: the real natnav gateway, in-process, without Zenoh.

:class:`GatewayReceiver` runs :class:`services.gateway.app.Gateway` (its python-can
``CanLink`` with kernel-style filters, reconnecting with backoff, and its ``CanIngest``
with the DBC parser and the vehicle profile) on the link's gateway-side channel, with
the laser disabled. It collects the odometry the gateway publishes and exposes the
gateway's own counters as :class:`ReceiverCounts`, the numbers the contract tests
hold every transport to.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from protocol.messages import Odometry
from services.gateway.app import DEFAULTS, Gateway
from services.runtime.config import flatten
from services.runtime.health import HealthState

#: Reconnect backoff of the gateway under test: first wait and cap, seconds.
RECONNECT_INITIAL_S = 0.02
RECONNECT_MAX_S = 0.5
#: Silence after which the gateway's health turns degraded, seconds: longer than any
#: pause between a test's last frame and its health check on a loaded machine.
SILENCE_S = 5.0


@dataclass(frozen=True)
class ReceiverCounts:
    """A snapshot of what the gateway saw.

    Attributes:
        decoded: frames that passed every check (``CanIngest.frames_ok``).
        checksum, counter, dlc: frames dropped for a bad checksum, a stale (repeated)
            counter, a wrong DLC.
        unexpected_id: frames that reached the gateway although their id is not the
            vehicle's (the filters should make this 0).
        lost: frames the gateway inferred lost on the bus from counter gaps.
        failures: link failures (open or read errors) so far.
        reconnects: times the link was reopened after a failure.
        odometry: the odometry messages published so far.
    """

    decoded: int = 0
    checksum: int = 0
    counter: int = 0
    dlc: int = 0
    unexpected_id: int = 0
    lost: int = 0
    failures: int = 0
    reconnects: int = 0
    odometry: tuple[Odometry, ...] = field(default_factory=tuple)

    @property
    def rejected(self) -> int:
        """Frames received and dropped by the checks (checksum, counter, DLC)."""
        return self.checksum + self.counter + self.dlc


def gateway_config(interface: str, channel: str) -> dict[str, object]:
    """The gateway config for a HIL link: CAN only, fast reconnects, 1 Mbit/s, 5 s silence."""
    cfg = flatten(DEFAULTS)
    cfg.update(
        {
            "can.interface": interface,
            "can.channel": channel,
            "can.bitrate": 1_000_000,
            "can.sleep_after_open_s": 0.0,
            "laser.enabled": False,
            "reconnect.initial_s": RECONNECT_INITIAL_S,
            "reconnect.max_s": RECONNECT_MAX_S,
            "health_period_s": 0.2,
            "can.silence_s": SILENCE_S,
        }
    )
    return cfg


class GatewayReceiver:
    """The real gateway's CAN path on one channel, started and stopped as a context.

    Args:
        interface: python-can interface (``socketcan``, ``slcan``).
        channel: ``vcan0``, or the slcan adapter's tty path.
    """

    def __init__(self, interface: str, channel: str) -> None:
        self._odometry: list[Odometry] = []
        self._lock = threading.Lock()
        self.health = HealthState("gateway", "hil", time.monotonic_ns())
        self.gateway = Gateway(
            gateway_config(interface, channel),
            publish_odometry=self._publish,
            publish_scan=lambda _scan: None,
            health=self.health,
        )
        assert self.gateway.can is not None and self.gateway.can_link is not None
        self._ingest = self.gateway.can
        self._link = self.gateway.can_link

    def _publish(self, msg: Odometry) -> None:
        with self._lock:
            self._odometry.append(msg)

    def __enter__(self) -> GatewayReceiver:
        self.gateway.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.gateway.stop()

    @property
    def connected(self) -> bool:
        """True while the gateway's CAN link is open."""
        return self._link.status.up

    @property
    def counts(self) -> ReceiverCounts:
        """The gateway's counters now."""
        drops = self._ingest.drops
        st = self._link.status
        with self._lock:
            odometry = tuple(self._odometry)
        return ReceiverCounts(
            decoded=self._ingest.frames_ok,
            checksum=drops.get("bad_checksum", 0),
            counter=drops.get("stale_counter", 0),
            dlc=drops.get("bad_dlc", 0),
            unexpected_id=sum(drops.get(r, 0) for r in ("unknown_id", "extended_id",
                                                          "remote_frame", "bad_frame")),
            lost=self._ingest.lost_frames,
            failures=st.failures,
            reconnects=st.reconnects,
            odometry=odometry,
        )

    def flush(self) -> None:
        """Publish an encoder sample the gateway still holds for its steering frame.

        The gateway pairs each encoder frame with the steering frame of its sample; when
        that one arrived later than the pairing window, the encoder sample waits for the
        next frame. At the end of a stream the test calls this (as the gateway does at
        shutdown) once every frame has been received.
        """
        for msg in self._ingest.flush().messages:
            self._publish(msg)

    def health_status(self) -> str:
        """The gateway's health status now (``ok`` or ``degraded``)."""
        return self.gateway.update_health()

    def wait_for(self, predicate: Callable[[ReceiverCounts], bool], timeout_s: float) -> bool:
        """Poll until ``predicate(counts)`` holds; False on timeout."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if predicate(self.counts):
                return True
            time.sleep(0.01)
        return predicate(self.counts)

    def wait_connected(self, timeout_s: float) -> bool:
        """Block until the CAN link is open; False on timeout."""
        return self.wait_for(lambda _c: self.connected, timeout_s)
