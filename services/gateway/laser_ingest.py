"""Laser ingest core: SICK LMS2xx telegrams in, :class:`~protocol.messages.LaserScan` out.

Pure: bytes and receive stamps are arguments. Two entry points:

- :meth:`LaserIngest.feed` for a byte stream (serial port): chunks of any size go
  through :class:`protocol.lms.LmsStreamParser`, which finds telegrams among garbage,
  partial telegrams and bad CRCs and counts each kind of error;
- :meth:`LaserIngest.feed_datagram` for UDP: one telegram per datagram, bare or in the
  stamped carriage that adds the sender's clock (:mod:`protocol.lms`).

**Layout from the telegram.** The value count gives the LMS2xx layout (180 degrees at
1 or 0.5 degree, 100 degrees at 1, 0.5 or 0.25 degree; :data:`protocol.lms.LAYOUTS`) and
the count word the unit (cm or mm); the vehicle profile gives the mount: its
``angle_min_deg`` is the bearing, in the LASER frame (x forward, y left, CCW), of the
scanner's 0 degree direction (its first beam in the 180 degree layouts; the ACFR ute:
-90 degrees, so beam ``j`` of 361 is at ``j * 0.5 - 90`` degrees). The profile's masked
beams (the ones that see the vehicle) are masked by bearing in every layout. Invalid
beams are NaN in ``ranges_m`` with intensity 0: raw range fields at or above the
profile's ``range_code_min_cm`` (LMS status codes such as 8191 = no return), masked
beams, and ranges shorter than ``range_min_m``.

**Time** (on the gateway's output clock, :class:`~services.gateway.clock.Timebase`):

- ``sweep`` (serial, and datagrams without a stamp): the end of each sweep from the
  receive time of the telegram's last byte, minus its bytes at the baud and the
  sweep-to-send delay, dejittered on the scanner's sweep line
  (:class:`~services.gateway.laser_time.SweepClock`);
- ``sender`` (stamped datagrams): the sender's stamp, tracked against the receive
  times (:class:`~services.gateway.clock.ClockTracker`), minus the sweep-to-send delay;
- ``host``: the raw estimate of ``sweep``, not dejittered.

Then the vehicle's laser-to-odometry offset (``time_offset_ns``, from the profile) is
added. ``rx_stamp_ns`` is the host receive time of the telegram's last byte.

Drop reasons: ``bad_crc`` (a measured-values telegram whose CRC does not match; a
truncated telegram followed by the next one also ends here, the parser cannot tell the
two apart), ``bad_framing`` (a good CRC around an impossible body; a datagram that is no
telegram), ``truncated`` (a partial
telegram discarded by :meth:`LaserIngest.reset`, e.g. when the port closed mid-telegram),
``beam_count`` (a value count that no LMS2xx layout has), ``partial_scan`` (interlaced
mode, not supported). Each drop's text says what was seen (``last_error``).

A 0x02 byte in noise that begins no telegram (an impossible header, or a bad CRC behind
a header that is not a measured-values one) is garbage, not a dropped telegram: the
parser counts it in ``false_stx`` (health ``laser_false_stx``) and its bytes in
``garbage_bytes``.
"""

from __future__ import annotations

import math

import numpy as np

from protocol.errors import CrcError, ProtocolError
from protocol.lms import (
    LAYOUTS,
    UNIT_MM,
    LmsLayout,
    LmsStreamParser,
    LmsTelegram,
    decode_stamped_datagram,
    layout_of,
)
from protocol.messages import Header, LaserScan
from protocol.vehicle import LaserConfig
from services.gateway.clock import ClockTracker, Timebase
from services.gateway.ingest import IngestResult
from services.gateway.laser_time import SweepClock

#: Parser stats field -> drop reason.
_STAT_REASONS = (("crc_errors", "bad_crc"), ("framing_errors", "bad_framing"))
#: Drop reasons this core reports.
DROP_REASONS = ("bad_crc", "bad_framing", "truncated", "beam_count", "partial_scan")
#: Time of the scans (see the module doc).
LASER_CLOCKS = ("auto", "sweep", "host")
_KNOWN_COUNTS = ", ".join(str(n) for n in sorted(LAYOUTS))


class LaserIngest:
    """Turns LMS telegrams into laser scans.

    Args:
        laser: the laser of the vehicle profile (mount, codes, masked beams).
        scan_rate_hz: nominal scan rate, Hz; None = the profile's ``scan_rate_hz``
            (checked against the stream: a wrong one is measured instead).
        stamp_offset_ns: a further constant subtracted from every stamp, ns, >= 0.
        baud: serial line rate, bit/s (0: the bytes take no time, e.g. UDP).
        sweep_to_send_ns: end of a sweep to the first byte of its telegram, ns.
        time_offset_ns: added to every stamp: the vehicle's laser-to-odometry offset.
        clock: ``auto`` (``sweep``, or the sender's stamp when a datagram has one),
            ``sweep`` or ``host`` (see the module doc).
        timebase: the gateway's output clock (default a host-mode one).
        source: ``header.source`` of the messages.

    Attributes:
        telegrams_in: measured-values telegrams decoded so far.
        scans_out: scans produced.
        drops: reason -> cumulative count.
        parser: the stream parser (its ``stats`` has byte counts, e.g. garbage).
        sweeps: the sweep clock; sender: the tracker of stamped datagrams.
        layouts: value count -> scans produced in that layout.
    """

    def __init__(
        self,
        laser: LaserConfig,
        *,
        scan_rate_hz: float | None = None,
        stamp_offset_ns: int = 0,
        baud: int = 0,
        sweep_to_send_ns: int = 0,
        time_offset_ns: int = 0,
        clock: str = "auto",
        timebase: Timebase | None = None,
        source: str = "gateway",
    ) -> None:
        rate = laser.scan_rate_hz if scan_rate_hz is None else scan_rate_hz
        if not rate > 0:
            raise ValueError(f"scan_rate_hz must be > 0, got {rate}")
        if stamp_offset_ns < 0:
            raise ValueError(f"stamp_offset_ns must be >= 0, got {stamp_offset_ns}")
        if clock not in LASER_CLOCKS:
            raise ValueError(f"clock {clock!r}: expected one of {LASER_CLOCKS}")
        self.laser = laser
        self.stamp_offset_ns = stamp_offset_ns
        self.time_offset_ns = time_offset_ns
        self.sweep_to_send_ns = sweep_to_send_ns
        self.clock = clock
        self.timebase = timebase or Timebase()
        self.source = source
        self.sweeps = SweepClock(int(round(1e9 / rate)), baud, sweep_to_send_ns)
        self.sender = ClockTracker()
        self.parser = LmsStreamParser()
        self.telegrams_in = 0
        self.scans_out = 0
        self.drops: dict[str, int] = dict.fromkeys(DROP_REASONS, 0)
        self.layouts: dict[int, int] = {}
        self._gap = False
        inc = laser.angle_increment_rad
        masked = laser.angle_min_rad + inc * np.asarray(sorted(laser.masked_beams), dtype=float)
        self._masked_bearings = (masked - 0.5 * inc, masked + 0.5 * inc)
        self._mask_cache: dict[int, np.ndarray] = {}

    @property
    def scan_rate_hz(self) -> float:
        """The scan rate written into each scan: the sweep clock's period, Hz."""
        return 1e9 / self.sweeps.period_ns

    # ------------------------------------------------------------------ inputs

    def feed(self, chunk: bytes | bytearray | memoryview, rx_stamp_ns: int) -> IngestResult[LaserScan]:
        """Consume one chunk of the serial byte stream.

        Args:
            chunk: bytes as read from the port (any size, any alignment).
            rx_stamp_ns: host time the chunk was read, ns (the receive time of every
                telegram it completes).

        Returns:
            The scans completed by the chunk and the errors the parser counted in it.
            Never raises for any byte content.
        """
        out: IngestResult[LaserScan] = IngestResult()
        stats = self.parser.stats
        before = [getattr(stats, f) for f, _ in _STAT_REASONS]
        found = self.parser.feed_ends(chunk)
        errors = 0
        for (f, reason), n0 in zip(_STAT_REASONS, before, strict=True):
            n = getattr(stats, f) - n0
            if n:
                errors += n
                self._drop(out, reason, f"{n} telegram(s) dropped: {reason}", n)
        if errors:
            self._gap = True  # telegrams were lost: number the sweeps from the time
        for tel, size, _tail in found:
            # Every telegram of the chunk is dated by the read. One that ended earlier in
            # the chunk was received earlier on a real line (by the bytes after it at the
            # baud), but not when a late sender wrote a burst (a pty, a USB adapter's
            # buffer): dated early, it would pull the sweep line down; dated late, the
            # line's lower envelope ignores it.
            self._telegram(out, tel, size, rx_stamp_ns, None)
        return out

    def feed_datagram(
        self, datagram: bytes | bytearray | memoryview, rx_stamp_ns: int
    ) -> IngestResult[LaserScan]:
        """Decode one UDP datagram (one telegram, bare or stamped); never raises for bad
        bytes."""
        out: IngestResult[LaserScan] = IngestResult()
        try:
            tel, send_ns = decode_stamped_datagram(datagram)
        except ProtocolError as e:
            self._drop(out, "bad_crc" if isinstance(e, CrcError) else "bad_framing", str(e))
            self._gap = True
            return out
        self._telegram(out, tel, len(datagram), rx_stamp_ns, send_ns)
        return out

    def reset(self) -> IngestResult[LaserScan]:
        """Forget a partial telegram (after the link closed); counted as ``truncated``."""
        out: IngestResult[LaserScan] = IngestResult()
        pending = self.parser.pending_bytes
        self.parser.reset()
        self.sweeps.reset()
        if pending:
            self._drop(out, "truncated", f"partial telegram of {pending} bytes discarded")
        return out

    # ------------------------------------------------------------------ internals

    def _drop(self, out: IngestResult[LaserScan], reason: str, error: str, n: int = 1) -> None:
        self.drops[reason] = self.drops.get(reason, 0) + n
        out.drop(reason, error, n)

    def _telegram(self, out: IngestResult[LaserScan], tel: LmsTelegram, size: int,
                  rx_end_ns: int, send_ns: int | None) -> None:
        self.telegrams_in += 1
        n = len(tel.words)
        if tel.partial_scan:
            self._drop(out, "partial_scan", "interlaced (partial-scan) telegrams are not supported")
            return
        layout = layout_of(n)
        if layout is None:
            self._drop(out, "beam_count", f"telegram of {n} values: no LMS2xx layout has that "
                                          f"count ({_KNOWN_COUNTS})")
            return
        stamp_ns = self._stamp(size, rx_end_ns, send_ns)
        out.messages.append(self.scan(tel, stamp_ns, rx_end_ns, layout))
        self.scans_out += 1
        self.layouts[n] = self.layouts.get(n, 0) + 1

    def _stamp(self, size: int, rx_end_ns: int, send_ns: int | None) -> int:
        """The scan's stamp on the output clock (see the module doc)."""
        obs = self.timebase.from_host(rx_end_ns)
        gap, self._gap = self._gap, False
        if send_ns is not None and self.clock == "auto":
            stamp = self.sender.update(send_ns, obs) - self.sweep_to_send_ns
        elif self.clock == "host":
            stamp = obs - self.sweeps.transmit_ns(size) - self.sweep_to_send_ns
        else:
            stamp = self.sweeps.stamp(obs, size, gap=gap).stamp_ns
        return max(0, stamp - self.stamp_offset_ns + self.time_offset_ns)

    def _mask(self, layout: LmsLayout) -> np.ndarray:
        """(values,) bool: beams of ``layout`` whose bearing a masked profile beam covers."""
        cached = self._mask_cache.get(layout.values)
        if cached is not None:
            return cached
        b = self._bearings(layout)
        lo, hi = self._masked_bearings
        inside = (b[:, None] >= lo[None, :] - 1e-9) & (b[:, None] <= hi[None, :] + 1e-9)
        m = np.asarray(inside.any(axis=1), dtype=bool)
        self._mask_cache[layout.values] = m
        return m

    def _bearings(self, layout: LmsLayout) -> np.ndarray:
        a0 = self.laser.angle_min_rad + math.radians(layout.start_deg)
        return a0 + math.radians(layout.resolution_deg) * np.arange(layout.values)

    def scan(self, tel: LmsTelegram, stamp_ns: int, rx_stamp_ns: int,
             layout: LmsLayout | None = None) -> LaserScan:
        """Build the scan of one telegram.

        Args:
            tel: a measured-values telegram of a known layout.
            stamp_ns: the scan's stamp (output clock), ns.
            rx_stamp_ns: host receive time of the telegram's last byte, ns.
            layout: its layout (default: from its value count).
        """
        lay = layout or layout_of(len(tel.words))
        if lay is None:
            raise ValueError(f"no LMS2xx layout has {len(tel.words)} values")
        laser = self.laser
        raw = tel.range_raw(laser.range_bits)
        unit_m = 0.001 if tel.unit == UNIT_MM else 0.01
        ranges_m = (raw * unit_m).astype(np.float32)
        invalid = (raw >= laser.range_code_min_cm) | self._mask(lay) | (ranges_m < laser.range_min_m)
        ranges_m[invalid] = np.nan
        intensity = tel.intensity(laser.range_bits)
        intensity[invalid] = 0
        return LaserScan(
            Header(stamp_ns=stamp_ns, seq=0, source=self.source, valid=True),
            angle_min_rad=laser.angle_min_rad + math.radians(lay.start_deg),
            angle_increment_rad=math.radians(lay.resolution_deg),
            range_max_m=laser.range_code_min_cm * unit_m,
            ranges_m=ranges_m,
            intensity=intensity,
            scan_rate_hz=self.scan_rate_hz,
            rx_stamp_ns=rx_stamp_ns,
            hw_stamp_ns=None,
        )
