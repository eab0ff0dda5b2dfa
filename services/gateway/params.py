"""Parameters of the gateway, declared once (``natnav gateway --help``, docs/gateway.md and
``deploy/gateway.example.toml`` are generated from these dataclasses).

Keys are dotted: ``can.channel`` is the field ``channel`` of :class:`CanParams`, the key
``channel`` of the ``[gateway.can]`` table of a config file.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from protocol.errors import BadValueError
from services.runtime.params import nested, param, vehicle_profile_param

TimestampMode = Literal["auto", "interface", "host"]
LaserTransport = Literal["serial", "udp"]


class GatewayConfigError(BadValueError):
    """A gateway config value is out of its allowed set or range."""


@dataclass(frozen=True)
class CanParams:
    """The CAN link (odometry: wheel encoder and steering LVDT frames)."""

    enabled: bool = param(True, "", "read odometry from CAN")
    interface: str = param(
        "socketcan", "", "python-can interface: socketcan (Linux kernel CAN, also vcan), "
        "slcan (serial-line CAN adapter, or a pty served by hw_sim), virtual (python-can's "
        "in-process bus, tests only: it does not cross process boundaries)")
    channel: str = param(
        "can0", "", "channel: the network interface for socketcan (can0, vcan0), the tty "
        "path for slcan (/dev/ttyACM0, a pty symlink), the bus name for virtual")
    bitrate: int = param(
        500000, "bit/s", "bus bit rate; slcan sets it on the adapter (10k..1M), socketcan "
        "ignores it (set with `ip link set can0 type can bitrate 500000`)", gt=0)
    timestamps: TimestampMode = param(
        "auto", "", "what python-can's Message.timestamp is taken for: auto = the interface "
        "time on socketcan (kernel receive time, SO_TIMESTAMPNS) and the vendor drivers, host "
        "time on slcan and virtual (python-can stamps those when it parses the frame); "
        "interface = always the hardware stamp (hw_stamp_ns); host = never (hw_stamp_ns "
        "none, header.stamp_ns the host receive time)")
    tty_baudrate: int = param(115200, "bit/s", "slcan only: baud rate of the serial line to "
                              "the adapter", gt=0)
    sleep_after_open_s: float = param(
        0.5, "s", "slcan only: wait after opening the tty before configuring the adapter "
        "(some adapters reset on open; a pty needs 0)", ge=0.0)
    valid_after: int = param(3, "frames", "good frames in a row before a frame becomes valid "
                             "(hysteresis); odometry carries header.valid = false until then",
                             ge=1)
    invalid_after: int = param(2, "frames", "bad frames (checksum, DLC, counter) in a row "
                               "before a frame becomes invalid", ge=1)
    steer_max_age_s: float = param(0.25, "s", "largest age of the steering value behind a "
                                   "valid odometry message (0.25 s = 10 frames)", gt=0.0)
    pair_window_s: float = param(
        0.01, "s", "largest time between the WheelEncoder and SteeringLvdt frames of one "
        "logger sample (either order); an encoder frame whose steering never comes goes out "
        "with the latest steering at the next encoder frame. Keep it under half the frame "
        "period (25 ms on the ute)", ge=0.0)
    silence_s: float = param(1.0, "s", "health turns degraded when no CAN frame arrived for "
                             "this long; 0 = never", ge=0.0)


@dataclass(frozen=True)
class LaserParams:
    """The laser link (SICK LMS2xx telegrams over serial or UDP)."""

    enabled: bool = param(True, "", "read scans from the SICK LMS")
    transport: LaserTransport = param(
        "serial", "", "serial (RS-232/RS-422 or a pty; telegrams found in the byte stream) "
        "or udp (one telegram per datagram)")
    port: str = param("/dev/ttyUSB0", "", "serial: device path or pyserial URL")
    baud: int = param(38400, "bit/s", "serial: baud rate (LMS2xx: 9600, 19200, 38400, "
                      "500000)", gt=0)
    udp_host: str = param("127.0.0.1", "", "udp: address to bind (loopback unless the laser "
                          "is on another host)")
    udp_port: int = param(2112, "", "udp: port to bind", ge=0, le=65535)
    scan_rate_hz: float = param(0.0, "Hz", "nominal scan rate written into each scan; 0 = "
                                "the vehicle profile's (4.67 Hz on the ute)", ge=0.0)
    stamp_offset_s: float = param(
        0.0, "s", "subtracted from the host receive time to give header.stamp_ns "
        "(transmission plus scan time of a telegram, e.g. 0.19 s for 732 bytes at 38400 "
        "baud; 0 when the sender stamps at the end of the scan)")
    silence_s: float = param(2.0, "s", "health turns degraded when no laser data arrived for "
                             "this long; 0 = never", ge=0.0)


@dataclass(frozen=True)
class ReconnectParams:
    """Backoff of a failed link: ``initial_s * factor^k`` for the k-th failure in a row, at
    most ``max_s``; back to ``initial_s`` once data flows again."""

    initial_s: float = param(0.1, "s", "delay before reopening a failed link (CAN bus, "
                             "serial port, UDP socket) the first time", gt=0.0)
    max_s: float = param(5.0, "s", "longest delay between two reopening attempts", gt=0.0)
    factor: float = param(2.0, "", "growth of the delay per failure in a row", ge=1.0)


@dataclass(frozen=True)
class GatewayParams:
    """Every key of ``natnav gateway`` (besides the runtime's common ones)."""

    vehicle_profile: str = vehicle_profile_param(
        "it gives the raw-count calibration (speed, steering) and the laser layout (beams, "
        "angles, codes, masked beams)")
    dbc: str = param("", "path", "DBC file of the vehicle's CAN frames; empty = the shipped "
                     "protocol/can/vehicle.dbc")
    can: CanParams = nested(CanParams, "can.", "the CAN link")
    laser: LaserParams = nested(LaserParams, "laser.", "the laser link")
    reconnect: ReconnectParams = nested(ReconnectParams, "reconnect.", "link reconnection")

    def __post_init__(self) -> None:
        if not (self.can.enabled or self.laser.enabled):
            raise GatewayConfigError("both can.enabled and laser.enabled are false")
