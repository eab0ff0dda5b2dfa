"""The gateway's wiring: config -> cores + links, inputs -> publications and health.

:class:`Gateway` owns one :class:`CanIngest` with its :class:`CanLink` and one
:class:`LaserIngest` with its serial or UDP link. It publishes through two callables and
records health in a :class:`services.runtime.health.HealthState`, so it runs the same
under a Zenoh :class:`~services.runtime.node.Node` (``node.py``) and in tests.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from protocol.can import Hysteresis
from protocol.messages import LaserScan, Odometry
from protocol.vehicle import DEFAULT_PROFILE, load_profile
from services.gateway.backoff import Backoff
from services.gateway.can_ingest import CanIngest
from services.gateway.ingest import IngestResult
from services.gateway.laser_ingest import LaserIngest
from services.gateway.links import (
    HW_TIMESTAMP_INTERFACES,
    CanFrame,
    CanLink,
    Link,
    SerialLink,
    UdpLink,
)
from services.runtime.health import ERROR_HOLD_PERIODS, HealthState

log = logging.getLogger("natnav.gateway")

#: Config keys of the gateway and their defaults (see deploy/gateway.example.toml).
DEFAULTS: dict[str, Any] = {
    "vehicle_profile": DEFAULT_PROFILE,
    "dbc": "",
    "can": {
        "enabled": True,
        "interface": "socketcan",
        "channel": "can0",
        "bitrate": 500000,
        "timestamps": "auto",
        "tty_baudrate": 115200,
        "sleep_after_open_s": 0.5,
        "valid_after": 3,
        "invalid_after": 2,
        "steer_max_age_s": 0.25,
        "pair_window_s": 0.01,
        "silence_s": 1.0,
    },
    "laser": {
        "enabled": True,
        "transport": "serial",
        "port": "/dev/ttyUSB0",
        "baud": 38400,
        "udp_host": "127.0.0.1",
        "udp_port": 2112,
        "scan_rate_hz": 0.0,
        "stamp_offset_s": 0.0,
        "silence_s": 2.0,
    },
    "reconnect": {
        "initial_s": 0.1,
        "max_s": 5.0,
        "factor": 2.0,
    },
}

TIMESTAMP_MODES = ("auto", "interface", "host")
LASER_TRANSPORTS = ("serial", "udp")


class GatewayConfigError(ValueError):
    """A gateway config value is out of its allowed set or range."""


def _choice(cfg: Mapping[str, Any], key: str, allowed: tuple[str, ...]) -> str:
    value = str(cfg[key])
    if value not in allowed:
        raise GatewayConfigError(f"gateway.{key}: {value!r} is not one of {allowed}")
    return value


def check_config(cfg: Mapping[str, Any]) -> None:
    """Check the values a Gateway needs before any device or session is opened.

    Raises:
        GatewayConfigError: a choice key is out of its set, or no link is enabled.
        VehicleProfileError: the vehicle profile cannot be loaded.
    """
    load_profile(str(cfg["vehicle_profile"]))
    _choice(cfg, "can.timestamps", TIMESTAMP_MODES)
    _choice(cfg, "laser.transport", LASER_TRANSPORTS)
    if not (cfg["can.enabled"] or cfg["laser.enabled"]):
        raise GatewayConfigError("gateway: both can.enabled and laser.enabled are false")
    for key in ("reconnect.initial_s", "reconnect.max_s", "can.steer_max_age_s"):
        if not float(cfg[key]) > 0:
            raise GatewayConfigError(f"gateway.{key}: must be > 0, got {cfg[key]}")
    if not float(cfg["can.pair_window_s"]) >= 0:
        raise GatewayConfigError(f"gateway.can.pair_window_s: must be >= 0, got {cfg['can.pair_window_s']}")


def hw_timestamps_for(interface: str, mode: str) -> bool:
    """Whether ``Message.timestamp`` of ``interface`` is an interface (kernel/hardware) time.

    ``mode``: ``interface`` (trust it), ``host`` (never), ``auto`` (trust it for
    interfaces that stamp in the kernel or the adapter: socketcan and the vendor
    drivers in :data:`HW_TIMESTAMP_INTERFACES`; slcan and virtual stamp in Python).
    """
    if mode == "auto":
        return interface in HW_TIMESTAMP_INTERFACES
    return mode == "interface"


class Gateway:
    """CAN and laser ingest with their links, publishing through callables.

    Args:
        cfg: the gateway config (keys of :data:`DEFAULTS`, dotted).
        publish_odometry: called with each odometry message (from the CAN thread);
            it counts the out-rate (a runtime ``Publisher.put`` does).
        publish_scan: called with each scan (from the laser thread).
        health: where counts, drops, errors and status go.
        source: ``header.source`` of the messages.
    """

    def __init__(
        self,
        cfg: Mapping[str, Any],
        *,
        publish_odometry: Callable[[Odometry], None],
        publish_scan: Callable[[LaserScan], None],
        health: HealthState,
        source: str = "gateway",
    ) -> None:
        self.cfg = cfg
        self.health = health
        self.publish_odometry = publish_odometry
        self.publish_scan = publish_scan
        self.health_period_s = float(cfg.get("health_period_s", 1.0))
        profile = load_profile(str(cfg["vehicle_profile"]))
        dbc = str(cfg["dbc"]) or None
        self.links: list[Link] = []
        self.can: CanIngest | None = None
        self.can_link: CanLink | None = None
        self.laser: LaserIngest | None = None
        self.laser_link: SerialLink | UdpLink | None = None
        self._laser_lock = threading.Lock()
        self._last_outage_ns = 0
        self._errors_seen: dict[str, tuple[int, int]] = {}
        self._up_seen: dict[str, bool] = {}
        self._silent_seen: dict[str, bool] = {}

        if cfg["can.enabled"]:
            self.can = CanIngest(
                profile,
                dbc_path=Path(dbc) if dbc else None,
                hysteresis=Hysteresis(int(cfg["can.valid_after"]), int(cfg["can.invalid_after"])),
                steer_max_age_ns=int(float(cfg["can.steer_max_age_s"]) * 1e9),
                pair_window_ns=int(float(cfg["can.pair_window_s"]) * 1e9),
                source=source,
            )
            interface = str(cfg["can.interface"])
            mode = _choice(cfg, "can.timestamps", TIMESTAMP_MODES)
            bus_kwargs: dict[str, Any] = {}
            if interface == "slcan":
                bus_kwargs = {"tty_baudrate": int(cfg["can.tty_baudrate"]),
                              "sleep_after_open": float(cfg["can.sleep_after_open_s"])}
            self.can_link = CanLink(
                interface=interface,
                channel=str(cfg["can.channel"]),
                bitrate=int(cfg["can.bitrate"]),
                can_filters=self.can.can_filters(),
                on_frame=self.on_can_frame,
                backoff=self._backoff(),
                hw_timestamps=hw_timestamps_for(interface, mode),
                bus_kwargs=bus_kwargs,
            )
            self.links.append(self.can_link)

        if cfg["laser.enabled"]:
            rate = float(cfg["laser.scan_rate_hz"])
            self.laser = LaserIngest(
                profile.laser,
                scan_rate_hz=rate if rate > 0 else None,
                stamp_offset_ns=int(float(cfg["laser.stamp_offset_s"]) * 1e9),
                source=source,
            )
            transport = _choice(cfg, "laser.transport", LASER_TRANSPORTS)
            if transport == "serial":
                self.laser_link = SerialLink(
                    port=str(cfg["laser.port"]),
                    baud=int(cfg["laser.baud"]),
                    on_chunk=self.on_laser_chunk,
                    on_down=self.on_laser_down,
                    backoff=self._backoff(),
                )
            else:
                self.laser_link = UdpLink(
                    host=str(cfg["laser.udp_host"]),
                    port=int(cfg["laser.udp_port"]),
                    on_datagram=self.on_laser_datagram,
                    backoff=self._backoff(),
                )
            self.links.append(self.laser_link)
        if not self.links:
            raise GatewayConfigError("gateway: both can.enabled and laser.enabled are false")

    def _backoff(self) -> Backoff:
        c = self.cfg
        return Backoff(float(c["reconnect.initial_s"]), float(c["reconnect.max_s"]),
                       float(c["reconnect.factor"]))

    # ------------------------------------------------------------ lifecycle

    def start(self) -> None:
        """Start every link's thread."""
        for link in self.links:
            link.start()

    def stop(self) -> None:
        """Stop every link and close its device."""
        for link in self.links:
            link.stop()

    # ------------------------------------------------------------ inputs (link threads)

    def _drops(self, result: IngestResult[Any]) -> None:
        for reason, n in result.drops.items():
            self.health.drop(reason, n, result.last_error)

    def on_can_frame(self, frame: CanFrame) -> None:
        """Feed one CAN frame; publish the odometry it completes."""
        assert self.can is not None
        self.health.message_in("can")
        r = self.can.feed(frame.arbitration_id, frame.data, frame.hw_stamp_ns, frame.rx_stamp_ns,
                          is_extended_id=frame.is_extended_id,
                          is_remote_frame=frame.is_remote_frame)
        self._drops(r)
        for msg in r.messages:
            self.publish_odometry(msg)

    def _publish_scans(self, r: IngestResult[LaserScan]) -> None:
        self._drops(r)
        for msg in r.messages:
            self.publish_scan(msg)

    def on_laser_chunk(self, chunk: bytes, rx_stamp_ns: int) -> None:
        """Feed one chunk of the serial stream; publish the scans it completes."""
        assert self.laser is not None
        with self._laser_lock:
            r = self.laser.feed(chunk, rx_stamp_ns)
        self.health.message_in("laser", len(r.messages))
        self._publish_scans(r)

    def on_laser_datagram(self, datagram: bytes, rx_stamp_ns: int) -> None:
        """Feed one UDP datagram; publish its scan."""
        assert self.laser is not None
        with self._laser_lock:
            r = self.laser.feed_datagram(datagram, rx_stamp_ns)
        self.health.message_in("laser")
        self._publish_scans(r)

    def on_laser_down(self) -> None:
        """The serial port failed: a partial telegram is lost (counted ``truncated``)."""
        assert self.laser is not None
        with self._laser_lock:
            r = self.laser.reset()
        self._drops(r)

    # ------------------------------------------------------------ health (any thread)

    def update_health(self, now_ns: int | None = None) -> str:
        """Copy link and core counters into health and set the status; return it.

        ``degraded`` while an enabled link is down or silent for longer than its
        ``silence_s``, and for :data:`ERROR_HOLD_PERIODS` health periods after such an
        outage ended; otherwise the health rules decide (drops -> degraded).
        """
        now = time.time_ns() if now_ns is None else now_ns
        h = self.health
        problems: list[str] = []
        if self.can is not None and self.can_link is not None:
            st, link = self.can_link.status, self.can_link
            self._set_counts("can", {
                "frames_in": self.can.frames_in, "frames_ok": self.can.frames_ok,
                "odometry_out": self.can.odometry_out, "reconnects": st.reconnects,
                "link_failures": st.failures, "error_frames": link.error_frames,
                "bus_off": link.bus_off, "bad_lines": link.bad_lines,
                "callback_errors": st.callback_errors,
            })
            problems += self._link_problems(st, float(self.cfg["can.silence_s"]), now)
            h.metric("can_valid", 1.0 if self.can.valid() else 0.0)
        if self.laser is not None and self.laser_link is not None:
            st = self.laser_link.status
            ps = self.laser.parser.stats
            self._set_counts("laser", {
                "bytes_in": ps.bytes_in, "garbage_bytes": ps.garbage_bytes,
                "telegrams": self.laser.telegrams_in, "scans_out": self.laser.scans_out,
                "other_telegrams": ps.other_telegrams, "reconnects": st.reconnects,
                "link_failures": st.failures, "callback_errors": st.callback_errors,
            })
            problems += self._link_problems(st, float(self.cfg["laser.silence_s"]), now)
        self._report_link_errors()
        if problems:
            self._last_outage_ns = now
        hold_ns = int(ERROR_HOLD_PERIODS * self.health_period_s * 1e9)
        if problems or (self._last_outage_ns and now - self._last_outage_ns < hold_ns):
            h.set_status("degraded")
            status = "degraded"
        else:
            h.set_status(None)
            status = "ok"
        h.metric("links_down", float(sum(not link.status.up for link in self.links)))
        return status

    def _set_counts(self, prefix: str, values: Mapping[str, int]) -> None:
        current = self.health.counts()
        for name, value in values.items():
            key = f"{prefix}_{name}"
            delta = value - current.get(key, 0)
            if delta > 0:
                self.health.count(key, delta)

    def _link_problems(self, st: Any, silence_s: float, now_ns: int) -> list[str]:
        name = st.name
        self.health.metric(f"{name}_up", 1.0 if st.up else 0.0)
        silent = st.silent_for_s(now_ns)
        self.health.metric(f"{name}_silent_s", silent if silent != float("inf") else float("nan"))
        if not st.up:
            return [f"{name} link down: {st.last_error}"]
        quiet = silence_s > 0 and silent > silence_s
        if quiet != self._silent_seen.get(name, False):
            if quiet:
                log.warning("%s link open but silent for %.1f s", name, silent)
            else:
                log.info("%s data flowing again", name)
            self._silent_seen[name] = quiet
        if quiet:
            return [f"{name}: no data for {silent:.1f} s"]
        return []

    def _report_link_errors(self) -> None:
        """Record each new link failure or callback error as the health's last error, and
        log each link going down or coming up."""
        for link in self.links:
            st = link.status
            seen = (st.failures, st.callback_errors)
            before = self._errors_seen.get(st.name, (0, 0))
            if seen != before and st.last_error:
                self.health.error(f"{st.name}: {st.last_error}")
                if st.failures != before[0] and not st.up \
                        and not self._up_seen.get(st.name, False):
                    log.warning("%s: cannot open %s (attempt %d): %s", st.name,
                                self._describe(link), st.failures, st.last_error)
            self._errors_seen[st.name] = seen
            was_up = self._up_seen.get(st.name)
            if was_up is not None and was_up != st.up:
                if st.up:
                    log.info("%s link up again (reconnect %d)", st.name, st.reconnects)
                else:
                    log.warning("%s link down: %s (retrying with backoff)", st.name, st.last_error)
            elif was_up is None and st.up:
                log.info("%s link up: %s", st.name, self._describe(link))
            self._up_seen[st.name] = st.up

    @staticmethod
    def _describe(link: Link) -> str:
        if isinstance(link, CanLink):
            return f"{link.interface} {link.channel}"
        if isinstance(link, SerialLink):
            return f"serial {link.port} @ {link.baud} baud"
        if isinstance(link, UdpLink):
            return f"udp {link.host}:{link.port}"
        return link.status.name
