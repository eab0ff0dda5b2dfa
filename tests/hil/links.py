"""The transports of the HIL contract suite, behind one small interface.

A :class:`CanLink` is one CAN bus as the tests see it: a *bus side* that puts frames on
the wire (``send``), the python-can interface and channel the gateway opens on the
other side (``gateway_side``), and the cable (``down``/``up``).

- :class:`SocketcanLink`: real SocketCAN on ``vcan0``; both sides are python-can
  ``socketcan`` buses (the bus side is hw_sim's ``PythonCanSink``); ``down``/``up``
  run ``ip link set vcan0 down|up``; filters are kernel filters (``CAN_RAW_FILTER``).
- :class:`SlcanLink`: python-can's ``slcan`` interface on a pseudo-terminal served by
  hw_sim's Lawicel adapter (``hw_sim.transports.slcan``); ``down``/``up`` unplug and
  replug the adapter; filters are python-can's (the adapter passes everything).

The bus side is hw_sim's own sinks in both cases, so the suite drives exactly what
``natnav sim`` and the demo put on the wire.
"""

from __future__ import annotations

import subprocess
from pathlib import Path
from typing import Protocol

from hw_sim.transports.can_bus import PythonCanSink
from hw_sim.transports.slcan import SlcanAdapter
from services.hil.native import VCAN_NAME, vcan_present

#: How long hw_sim's slcan adapter waits for the reader to drain the pty before it drops
#: a frame, seconds (long: a loaded CI machine can stall the reader for a while).
SLCAN_WRITE_TIMEOUT_S = 2.0


class CanLink(Protocol):
    """One CAN bus with a bus side, a gateway side and a cable."""

    name: str

    def send(self, arbitration_id: int, data: bytes, t_ns: int | None = None) -> bool:
        """Put one frame on the bus; return False when the link refused it (down)."""
        ...

    def gateway_side(self) -> tuple[str, str]:
        """The python-can ``(interface, channel)`` the gateway opens for this link."""
        ...

    def ready(self) -> bool:
        """True when a frame sent now reaches an open gateway-side bus."""
        ...

    def down(self) -> None:
        """Take the link down (interface down, adapter unplugged)."""
        ...

    def up(self) -> None:
        """Bring the link back."""
        ...

    def close(self) -> None:
        """Free the link's resources and leave it up."""
        ...


def _ip_link(name: str, state: str) -> None:
    subprocess.run(["ip", "link", "set", name, state], check=True, capture_output=True)


class SocketcanLink:
    """Real SocketCAN: a sender socket and receiver sockets on one vcan interface."""

    name = "socketcan"

    def __init__(self, channel: str = VCAN_NAME) -> None:
        if not vcan_present(channel):
            raise RuntimeError(
                f"transport socketcan requested but {channel} does not exist "
                "(modprobe vcan; ip link add dev vcan0 type vcan; ip link set up vcan0)"
            )
        self.channel = channel
        _ip_link(channel, "up")
        self._tx = PythonCanSink("socketcan", channel)

    def send(self, arbitration_id: int, data: bytes, t_ns: int | None = None) -> bool:
        return self._tx.send(arbitration_id, data)  # a SocketCAN frame carries no device time

    def gateway_side(self) -> tuple[str, str]:
        return "socketcan", self.channel

    def ready(self) -> bool:
        return Path(f"/sys/class/net/{self.channel}/operstate").read_text().strip() != "down"

    def down(self) -> None:
        _ip_link(self.channel, "down")

    def up(self) -> None:
        _ip_link(self.channel, "up")

    def close(self) -> None:
        self._tx.close()
        _ip_link(self.channel, "up")


class SlcanLink:
    """python-can ``slcan`` on a pty; the bus side is hw_sim's simulated Lawicel adapter.

    The gateway side opens a stable symlink (like ``/dev/serial/by-id/...``) to the
    adapter's pty; ``down`` unplugs the adapter (the pty goes away, the reader gets an
    I/O error) and ``up`` plugs a new one in behind the same symlink.
    """

    name = "slcan"

    def __init__(self, folder: Path) -> None:
        self.path = folder / "ttyCAN0"
        self._adapter: SlcanAdapter | None = None
        self.up()

    def send(self, arbitration_id: int, data: bytes, t_ns: int | None = None) -> bool:
        """Send one frame; ``t_ns`` (simulated time) is the adapter's timestamp."""
        return self._adapter is not None and self._adapter.send(arbitration_id, data, t_ns=t_ns)

    def gateway_side(self) -> tuple[str, str]:
        return "slcan", str(self.path)

    def ready(self) -> bool:
        return self._adapter is not None and self._adapter.is_open

    def down(self) -> None:
        # The symlink goes first: once the adapter's pty is closed its /dev/pts number
        # may be reused at once by another process, which the gateway must never open.
        self.path.unlink(missing_ok=True)
        if self._adapter is not None:
            self._adapter.close()
            self._adapter = None

    def up(self) -> None:
        self.down()
        self._adapter = SlcanAdapter(write_timeout_s=SLCAN_WRITE_TIMEOUT_S)
        tmp = self.path.with_name(self.path.name + ".new")
        tmp.unlink(missing_ok=True)
        tmp.symlink_to(self._adapter.channel)
        tmp.replace(self.path)

    def close(self) -> None:
        self.down()


def open_link(name: str, folder: Path) -> CanLink:
    """Open the link for transport ``name`` (``socketcan`` or ``slcan``)."""
    if name == "socketcan":
        return SocketcanLink()
    if name == "slcan":
        return SlcanLink(folder)
    raise ValueError(f"unknown HIL transport {name!r} (socketcan, slcan)")
