"""Ground truth over Zenoh: :class:`~protocol.messages.GroundTruth` on the registry key."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from hw_sim.errors import TransportError
from hw_sim.transports.base import SinkStats
from protocol.messages import GroundTruth, encode
from protocol.streams import key_for


class ZenohTruthSink:
    """Publishes ground truth on ``natnav/<vehicle_id>/sensor/ground_truth``.

    Args:
        vehicle_id: key chunk of the vehicle.
        zenoh_config: JSON5 file or name for ``services.runtime.session.open_session``.
        connect, listen: endpoints (``tcp/127.0.0.1:PORT``).
    """

    def __init__(
        self,
        vehicle_id: str,
        *,
        zenoh_config: str | Path | None = None,
        connect: Sequence[str] = (),
        listen: Sequence[str] = (),
    ) -> None:
        from services.runtime.session import open_session

        self.key = key_for("ground_truth", vehicle_id)
        self.stats = SinkStats()
        try:
            self._session = open_session(zenoh_config, connect=connect, listen=listen)
        except Exception as e:  # SessionError or zenoh's own error on a bad endpoint
            raise TransportError(f"cannot open Zenoh session: {e}") from e
        self._pub = self._session.declare_publisher(self.key)

    def describe(self) -> str:
        """Banner text."""
        return f"zenoh {self.key}"

    def send(self, msg: GroundTruth) -> bool:
        """Publish one fix."""
        payload = encode(msg)
        self._pub.put(payload)
        self.stats.sent += 1
        self.stats.bytes_sent += len(payload)
        return True

    def close(self) -> None:
        """Undeclare the publisher and close the session."""
        try:
            self._pub.undeclare()
        finally:
            self._session.close()
