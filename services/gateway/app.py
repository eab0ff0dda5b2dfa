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
from protocol.errors import BadValueError
from protocol.messages import LaserScan, Odometry
from protocol.vehicle import load_profile
from services.gateway.backoff import Backoff
from services.gateway.can_ingest import CanIngest
from services.gateway.clock import ClockTracker, Timebase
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
from services.gateway.params import GatewayConfigError, GatewayParams
from services.runtime.config import Config
from services.runtime.health import ERROR_HOLD_PERIODS, HealthState
from services.runtime.params import build, defaults

log = logging.getLogger("natnav.gateway")

#: Config keys of the gateway and their defaults (dotted), from :class:`GatewayParams`.
DEFAULTS: dict[str, Any] = defaults(GatewayParams)

#: Interfaces whose adapter has the Lawicel timestamp option (``Z1``).
ADAPTER_TIMESTAMP_INTERFACES = frozenset({"slcan"})
#: Laser bytes without a single telegram that make the laser "stalled" (two 361-value
#: telegrams' worth: the stream is not an LMS at this baud).
MIN_STALL_BYTES = 1500

__all__ = ["DEFAULTS", "Gateway", "GatewayConfigError", "GatewayParams", "can_clock_for",
           "check_config", "gateway_params", "hw_timestamps_for", "timestamps_for"]


def gateway_params(cfg: Mapping[str, Any] | GatewayParams) -> GatewayParams:
    """The gateway's parameters from a config mapping (its dotted keys), checked.

    Raises:
        GatewayConfigError: a value out of its type, set or range (naming the key).
    """
    if isinstance(cfg, GatewayParams):
        return cfg
    sources = {k: cfg.source(k) for k in cfg} if isinstance(cfg, Config) else None
    try:
        params: GatewayParams = build(GatewayParams, cfg, sources=sources)
    except GatewayConfigError:
        raise
    except BadValueError as e:
        raise GatewayConfigError(e.what, key=e.key, where=e.where) from e
    return params


def check_config(cfg: Mapping[str, Any] | GatewayParams) -> GatewayParams:
    """Check the values a Gateway needs before any device or session is opened.

    Raises:
        GatewayConfigError: a value out of its type, set or range, or no link enabled.
        VehicleProfileError: the vehicle profile cannot be loaded.
    """
    params = gateway_params(cfg)
    load_profile(params.vehicle_profile)
    return params


def timestamps_for(interface: str, mode: str) -> str:
    """What ``Message.timestamp`` of ``interface`` is taken for (one of
    :data:`~services.gateway.links.TIMESTAMP_KINDS`).

    ``auto``: ``adapter`` on slcan (the gateway turns the Lawicel timestamps on),
    ``interface`` on socketcan and the vendor drivers of :data:`HW_TIMESTAMP_INTERFACES`
    (kernel or hardware receive time), ``host`` otherwise (python-can's ``time.time()``).
    """
    if mode != "auto":
        return mode
    if interface in ADAPTER_TIMESTAMP_INTERFACES:
        return "adapter"
    return "interface" if interface in HW_TIMESTAMP_INTERFACES else "host"


def hw_timestamps_for(interface: str, mode: str) -> bool:
    """Whether ``Message.timestamp`` of ``interface`` is a kernel/hardware time on the
    host clock (:func:`timestamps_for` is ``interface``)."""
    return timestamps_for(interface, mode) == "interface"


def can_clock_for(timestamps: str, mode: str) -> str:
    """The CAN frames' local clock (:data:`~services.gateway.can_ingest.CAN_CLOCKS`):
    ``auto`` is the adapter's clock when the adapter stamps, else the sample counter."""
    if mode != "auto":
        return mode
    return "adapter" if timestamps == "adapter" else "counter"


class Gateway:
    """CAN and laser ingest with their links, publishing through callables.

    Args:
        cfg: the gateway's parameters, or a config mapping of its keys (dotted, as
            :data:`DEFAULTS`; missing keys take their defaults; ``health_period_s`` is
            read from it when present).
        publish_odometry: called with each odometry message (from the CAN thread);
            it counts the out-rate (a runtime ``Publisher.put`` does).
        publish_scan: called with each scan (from the laser thread).
        health: where counts, drops, errors and status go.
        source: ``header.source`` of the messages.
    """

    def __init__(
        self,
        cfg: Mapping[str, Any] | GatewayParams,
        *,
        publish_odometry: Callable[[Odometry], None],
        publish_scan: Callable[[LaserScan], None],
        health: HealthState,
        source: str = "gateway",
    ) -> None:
        self.params = p = gateway_params(cfg)
        self.health = health
        self.publish_odometry = publish_odometry
        self.publish_scan = publish_scan
        self.health_period_s = float(cfg.get("health_period_s", 1.0)) \
            if isinstance(cfg, Mapping) else 1.0
        profile = load_profile(p.vehicle_profile)
        dbc = p.dbc or None
        self.links: list[Link] = []
        self.can: CanIngest | None = None
        self.can_link: CanLink | None = None
        self.laser: LaserIngest | None = None
        self.laser_link: SerialLink | UdpLink | None = None
        self._laser_lock = threading.Lock()
        self._last_outage_ns = 0
        self._errors_seen: dict[str, tuple[int, int]] = {}
        self._laser_drop_detail: dict[str, str] = {}
        self._stall_logged = False
        self._up_seen: dict[str, bool] = {}
        self._silent_seen: dict[str, bool] = {}
        self._load_seen: tuple[int, int, int] | None = None
        self._foreign_over = False

        self.timebase = Timebase(p.time_base)
        if p.can.enabled:
            interface = p.can.interface
            timestamps = timestamps_for(interface, p.can.timestamps)
            period_s = p.can.sample_period_s
            self.can = CanIngest(
                profile,
                dbc_path=Path(dbc) if dbc else None,
                hysteresis=Hysteresis(p.can.valid_after, p.can.invalid_after),
                steer_max_age_ns=int(p.can.steer_max_age_s * 1e9),
                clock=can_clock_for(timestamps, p.can.clock),
                sample_period_ns=int(round(period_s * 1e9)) if period_s > 0 else None,
                timebase=self.timebase,
                source=source,
            )
            bus_kwargs: dict[str, Any] = {}
            if interface == "slcan":
                bus_kwargs = {"tty_baudrate": p.can.tty_baudrate,
                              "sleep_after_open": p.can.sleep_after_open_s}
            self.can_link = CanLink(
                interface=interface,
                channel=p.can.channel,
                bitrate=p.can.bitrate,
                can_filters=self.can.can_filters() if p.can.kernel_filters else [],
                on_frame=self.on_can_frame,
                backoff=self._backoff(),
                timestamps=timestamps,
                bus_kwargs=bus_kwargs,
            )
            self.links.append(self.can_link)

        if p.laser.enabled:
            rate = p.laser.scan_rate_hz
            self.laser = LaserIngest(
                profile.laser,
                scan_rate_hz=rate if rate > 0 else None,
                stamp_offset_ns=int(p.laser.stamp_offset_s * 1e9),
                baud=p.laser.baud if p.laser.transport == "serial" else 0,
                sweep_to_send_ns=int(round(p.laser.sweep_to_send_s * 1e9)),
                time_offset_ns=profile.laser.time_offset_ns,
                clock=p.laser.clock,
                timebase=self.timebase,
                source=source,
            )
            if p.laser.transport == "serial":
                self.laser_link = SerialLink(
                    port=p.laser.port,
                    baud=p.laser.baud,
                    on_chunk=self.on_laser_chunk,
                    on_down=self.on_laser_down,
                    backoff=self._backoff(),
                )
            else:
                self.laser_link = UdpLink(
                    host=p.laser.udp_host,
                    port=p.laser.udp_port,
                    on_datagram=self.on_laser_datagram,
                    backoff=self._backoff(),
                )
            self.links.append(self.laser_link)

    def _backoff(self) -> Backoff:
        r = self.params.reconnect
        return Backoff(r.initial_s, r.max_s, r.factor)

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
                          device_ns=frame.device_ns, is_extended_id=frame.is_extended_id,
                          is_remote_frame=frame.is_remote_frame)
        self._drops(r)
        for msg in r.messages:
            self.publish_odometry(msg)

    def _publish_scans(self, r: IngestResult[LaserScan]) -> None:
        self._drops(r)
        if r.drops and r.last_error:
            for reason in r.drops:
                self._laser_drop_detail[reason] = r.last_error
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
                "overlong_lines": link.overlong_lines, "foreign_frames": self.can.foreign_frames,
                "callback_errors": st.callback_errors,
            })
            problems += self._link_problems(st, self.params.can.silence_s, now)
            problems += self._bus_load(now)
            h.metric("can_valid", 1.0 if self.can.valid() else 0.0)
            self._set_counts("can", {"steer_unpaired": self.can.steer_unpaired,
                                     "renumbered": self.can.renumbered})
            self._time_health("can", self.timebase.reference)
        if self.laser is not None and self.laser_link is not None:
            st = self.laser_link.status
            ps = self.laser.parser.stats
            self._set_counts("laser", {
                "bytes_in": ps.bytes_in, "garbage_bytes": ps.garbage_bytes,
                "telegrams": self.laser.telegrams_in, "scans_out": self.laser.scans_out,
                "other_telegrams": ps.other_telegrams, "false_stx": ps.false_stx,
                "reconnects": st.reconnects,
                "link_failures": st.failures, "callback_errors": st.callback_errors,
            })
            problems += self._link_problems(st, self.params.laser.silence_s, now)
            sw = self.laser.sweeps
            self._set_counts("laser", {"renumbered": sw.renumbered,
                                       "period_changes": sw.period_changes})
            h.metric("laser_period_hz", self.laser.scan_rate_hz)
            tracker = self.laser.sender if self.laser.sender.stats.samples else sw.tracker
            self._time_health("laser", tracker)
            stall = self.laser_stall()
            if stall:
                h.error(stall)
                if not self._stall_logged:
                    log.warning("%s", stall)
                    self._stall_logged = True
        self._report_link_errors()
        if problems:
            self._last_outage_ns = now
            stall_text = self.laser_stall()  # the stall's own line stays first
            h.note("; ".join([stall_text, *problems] if stall_text else problems))
        hold_ns = int(ERROR_HOLD_PERIODS * self.health_period_s * 1e9)
        if problems or (self._last_outage_ns and now - self._last_outage_ns < hold_ns):
            h.set_status("degraded")
            status = "degraded"
        else:
            h.set_status(None)
            status = "ok"
        h.metric("links_down", float(sum(not link.status.up for link in self.links)))
        return status

    def _bus_load(self, now_ns: int) -> list[str]:
        """Bus load (every frame the interface delivered, error frames included) and
        foreign traffic over the last health period, frames/s; a problem line when
        foreign frames came faster than ``can.foreign_warn_fps``."""
        assert self.can is not None and self.can_link is not None
        frames = self.can.frames_in + self.can_link.error_frames
        foreign = self.can.foreign_frames
        last = self._load_seen
        self._load_seen = (now_ns, frames, foreign)
        if last is None or now_ns <= last[0]:
            return []
        dt = (now_ns - last[0]) / 1e9
        load, foreign_fps = (frames - last[1]) / dt, (foreign - last[2]) / dt
        self.health.metric("can_bus_fps", load)
        self.health.metric("can_foreign_fps", foreign_fps)
        limit = self.params.can.foreign_warn_fps
        over = limit > 0 and foreign_fps > limit
        if over != self._foreign_over:
            self._foreign_over = over
            if over:
                log.warning("foreign CAN traffic: %.0f frames/s (> can.foreign_warn_fps %g; "
                            "top ids %s)", foreign_fps, limit, self.can.top_foreign_ids())
            else:
                log.info("foreign CAN traffic back under %g frames/s", limit)
        if not over:
            return []
        return [f"foreign CAN traffic {foreign_fps:.0f} frames/s > {limit:g} "
                f"(top ids {self.can.top_foreign_ids()})"]

    def laser_stall(self) -> str:
        """One line saying why no scan came out although laser telegrams came in ("" when
        scans do come out, or nothing came in yet), e.g. ``gateway dropped 375 laser
        telegrams: beam_count (telegram of 250 values: no LMS2xx layout has that count
        ...)``: the most frequent drop reason, with what the last such drop saw."""
        laser = self.laser
        if laser is None or laser.scans_out > 0:
            return ""
        dropped = {r: n for r, n in laser.drops.items() if n > 0}
        if not dropped:
            ps = laser.parser.stats
            if ps.bytes_in >= MIN_STALL_BYTES and ps.telegrams == 0:
                return (f"gateway read {ps.bytes_in} laser bytes but found no LMS telegram in "
                        f"them ({ps.garbage_bytes} garbage bytes): check laser.baud and the port")
            return ""
        reason = max(dropped, key=lambda r: dropped[r])
        n = sum(dropped.values())
        detail = self._laser_drop_detail.get(reason, "")
        return f"gateway dropped {n} laser telegrams: {reason}" + (f" ({detail})" if detail else "")

    def _time_health(self, name: str, tracker: ClockTracker) -> None:
        """The stream's time: latency of its arrivals beyond the fastest one (p50) and
        their spread (p90 - p10), ms; the skew of its device clock, ppm; late arrivals."""
        latency_ns, jitter_ns = tracker.latency_ns()
        self.health.metric(f"{name}_latency_ms", latency_ns / 1e6)
        self.health.metric(f"{name}_jitter_ms", jitter_ns / 1e6)
        self.health.metric(f"{name}_skew_ppm", tracker.skew * 1e6)
        self._set_counts(name, {"late": tracker.stats.late, "clock_resets": tracker.stats.resets})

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
