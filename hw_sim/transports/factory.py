"""Open sinks from their command-line / config names.

CAN: ``virtual[:CHANNEL]`` (python-can in-process bus, default channel ``hw_sim``),
``socketcan[:IFACE]`` (default ``vcan0``), ``slcan`` (hw_sim serves a Lawicel adapter
on a new pty), ``none``.
Laser: ``pty`` (serial pseudo-terminal), ``udp:PORT`` (datagrams to 127.0.0.1:PORT),
``none``.
"""

from __future__ import annotations

from hw_sim.errors import TransportError
from hw_sim.transports.base import ByteSink, CanSink

CAN_KINDS = ("virtual", "socketcan", "slcan", "none")
LASER_KINDS = ("pty", "udp", "none")


def open_can_sink(spec: str) -> CanSink | None:
    """Open the CAN sink named by ``spec`` (see module doc); None for ``none``.

    Raises:
        TransportError: unknown kind, or the bus could not be opened.
    """
    kind, _, arg = spec.partition(":")
    if kind == "none":
        return None
    if kind == "slcan":
        from hw_sim.transports.slcan import SlcanAdapter

        return SlcanAdapter()
    if kind in ("virtual", "socketcan"):
        from hw_sim.transports.can_bus import PythonCanSink

        return PythonCanSink(kind, arg or ("hw_sim" if kind == "virtual" else "vcan0"))
    raise TransportError(f"CAN sink {spec!r}: expected one of {', '.join(CAN_KINDS)}")


def open_laser_sink(spec: str, *, baud: int = 38400, sweep_to_send_s: float = 0.0
                    ) -> ByteSink | None:
    """Open the laser sink named by ``spec``; None for ``none``.

    Args:
        spec: see the module doc.
        baud: the serial line's baud the pty sink models, bit/s.
        sweep_to_send_s: the scanner's output delay, s.

    Raises:
        TransportError: unknown kind or bad port.
    """
    kind, _, arg = spec.partition(":")
    if kind == "none":
        return None
    if kind == "pty":
        from hw_sim.transports.laser_link import PtyLaserSink

        return PtyLaserSink(baud=baud, sweep_to_send_s=sweep_to_send_s)
    if kind == "udp":
        from hw_sim.transports.laser_link import UdpLaserSink

        try:
            port = int(arg)
        except ValueError:
            raise TransportError(f"laser sink {spec!r}: expected udp:PORT") from None
        return UdpLaserSink(port, sweep_to_send_s=sweep_to_send_s)
    raise TransportError(f"laser sink {spec!r}: expected pty, udp:PORT or none")
