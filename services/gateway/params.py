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

TimestampMode = Literal["auto", "adapter", "interface", "host"]
CanClockMode = Literal["auto", "adapter", "counter", "host"]
LaserClockMode = Literal["auto", "sweep", "host"]
LaserTransport = Literal["serial", "udp"]
TimeBase = Literal["host", "device"]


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
        "auto", "", "what python-can's Message.timestamp is taken for: auto = adapter on "
        "slcan, interface on socketcan and the vendor drivers, host on virtual; adapter = "
        "the adapter's own clock (on slcan the gateway turns the Lawicel timestamp option "
        "on: Z1, milliseconds modulo one minute); interface = a kernel or hardware receive "
        "time on the host clock (socketcan: SO_TIMESTAMPNS), kept as hw_stamp_ns; host = "
        "nothing usable (python-can stamps with time.time())")
    clock: CanClockMode = param(
        "auto", "", "the frames' local clock, tracked against their host stamps (offset and "
        "skew on the lower envelope: late frames do not move it): auto = adapter when the "
        "adapter stamps, else counter; adapter = its timestamps; counter = the logger's "
        "sample clock (the rolling counter unwrapped into a sample number times "
        "sample_period_s; the two frames of a sample share it); host = the host stamps "
        "themselves (no dejittering)")
    sample_period_s: float = param(
        0.0, "s", "sample period of the counter clock; 0 = the vehicle profile's "
        "wheel_encoder.sample_period_s (0.025 s on the ute)", ge=0.0)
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
        0.01, "s", "deprecated and ignored: the WheelEncoder and SteeringLvdt frames of one "
        "logger sample are paired by their rolling counter (equal for the two frames of a "
        "sample), at any rate", ge=0.0)
    silence_s: float = param(1.0, "s", "health turns degraded when no CAN frame arrived for "
                             "this long; 0 = never", ge=0.0)
    kernel_filters: bool = param(
        False, "", "pass only the vehicle DBC's standard ids to the gateway (python-can "
        "can_filters: kernel filters on socketcan, software ones elsewhere); off, every "
        "frame the interface delivers is counted (unknown ids, extended and remote frames, "
        "bus load), so a flooded or misconfigured bus is seen; on, foreign frames never "
        "reach the gateway (less CPU on a busy shared bus, but they are not counted)")
    foreign_warn_fps: float = param(
        20.0, "frames/s", "health turns degraded and says so when frames not of the "
        "vehicle (unknown ids, extended, remote) come faster than this over a health "
        "period; 0 = never", ge=0.0)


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
    scan_rate_hz: float = param(
        0.0, "Hz", "nominal scan rate (telegram to telegram); 0 = the vehicle profile's "
        "(4.67 Hz on the ute). Checked against the first telegrams: when they come at another "
        "rate (the scanner is in another mode), the measured one is used", ge=0.0)
    sweep_to_send_s: float = param(
        0.0, "s", "time from the end of a sweep to the first byte of its telegram (the "
        "scanner's output latency)", ge=0.0)
    clock: LaserClockMode = param(
        "auto", "", "the scans' time: auto = the end of each sweep (the receive time of the "
        "telegram's last byte minus its bytes at the baud on serial and sweep_to_send_s), "
        "dejittered on the scanner's sweep line (numbered sweeps at the nominal period, offset "
        "and skew tracked), or for a UDP datagram in the stamped carriage the sender's stamp "
        "(tracked); sweep = the same, ignoring a datagram's stamp; host = the raw end-of-sweep "
        "estimate, not dejittered. Then the profile's laser.time_offset_s (laser-to-odometry "
        "offset) is added")
    stamp_offset_s: float = param(
        0.0, "s", "a further constant subtracted from every scan stamp", ge=0.0)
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
    time_base: TimeBase = param(
        "host", "", "the clock of every stamp published (header.stamp_ns; rx_stamp_ns is "
        "always the host receive time): host = the host clock, each sample's time estimated "
        "from its device's clock (tracked for offset and skew: a late arrival keeps its "
        "stamp), for a vehicle; device = the CAN device's clock (adapter timestamps or the "
        "sample counter) with its zero at the host time of the start, the laser's times "
        "mapped onto it, for a simulator paced faster or slower than real time (natnav demo "
        "--clock scaled:N)")
    can: CanParams = nested(CanParams, "can.", "the CAN link")
    laser: LaserParams = nested(LaserParams, "laser.", "the laser link")
    reconnect: ReconnectParams = nested(ReconnectParams, "reconnect.", "link reconnection")

    def __post_init__(self) -> None:
        if not (self.can.enabled or self.laser.enabled):
            raise GatewayConfigError("both can.enabled and laser.enabled are false")
