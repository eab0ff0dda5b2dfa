"""Laser ingest core: SICK LMS2xx telegrams in, :class:`~protocol.messages.LaserScan` out.

Pure: bytes and receive stamps are arguments. Two entry points:

- :meth:`LaserIngest.feed` for a byte stream (serial port): chunks of any size go
  through :class:`protocol.lms.LmsStreamParser`, which finds telegrams among garbage,
  partial telegrams and bad CRCs and counts each kind of error;
- :meth:`LaserIngest.feed_datagram` for UDP: one telegram per datagram.

Each measured-values telegram becomes one scan in the LASER frame (x forward, y left,
bearing CCW from x): beam ``j`` has bearing ``angle_min + j * angle_increment`` from the
vehicle profile (the ACFR ute: ``j * 0.5 deg - 90 deg``). Invalid beams are NaN in
``ranges_m`` with intensity 0: raw range fields at or above the profile's
``range_code_min_cm`` (LMS status codes such as 8191 = no return), masked beams (the
ones that see the vehicle), and ranges shorter than ``range_min_m``.

Drop reasons: ``bad_crc`` (CRC mismatch; a truncated telegram followed by the next one
also ends here, the parser cannot tell the two apart), ``bad_framing`` (impossible
header or body), ``oversize`` (LEN beyond the LMS limit), ``truncated`` (a partial
telegram discarded by :meth:`LaserIngest.reset`, e.g. when the port closed mid-telegram),
``beam_count`` (a telegram whose value count is not the profile's), ``partial_scan``
(interlaced mode, not supported).
"""

from __future__ import annotations

import numpy as np

from protocol.errors import CrcError, ProtocolError
from protocol.lms import UNIT_MM, LmsStreamParser, LmsTelegram, decode_datagram
from protocol.messages import Header, LaserScan
from protocol.vehicle import LaserConfig
from services.gateway.ingest import IngestResult

#: Parser stats field -> drop reason.
_STAT_REASONS = (("crc_errors", "bad_crc"), ("framing_errors", "bad_framing"),
                 ("oversize", "oversize"))
#: Drop reasons this core reports.
DROP_REASONS = ("bad_crc", "bad_framing", "oversize", "truncated", "beam_count",
                "partial_scan")


class LaserIngest:
    """Turns LMS telegrams into laser scans.

    Args:
        laser: the laser of the vehicle profile (beams, angles, codes, mask).
        scan_rate_hz: nominal scan rate written into each scan, Hz; None = the
            profile's ``scan_rate_hz``.
        stamp_offset_ns: subtracted from the receive time to form ``header.stamp_ns``
            (transmission and scan time of the telegram), ns, >= 0.
        source: ``header.source`` of the messages.

    Attributes:
        telegrams_in: measured-values telegrams decoded so far.
        scans_out: scans produced.
        drops: reason -> cumulative count.
        parser: the stream parser (its ``stats`` has byte counts, e.g. garbage).
    """

    def __init__(
        self,
        laser: LaserConfig,
        *,
        scan_rate_hz: float | None = None,
        stamp_offset_ns: int = 0,
        source: str = "gateway",
    ) -> None:
        rate = laser.scan_rate_hz if scan_rate_hz is None else scan_rate_hz
        if not rate > 0:
            raise ValueError(f"scan_rate_hz must be > 0, got {rate}")
        if stamp_offset_ns < 0:
            raise ValueError(f"stamp_offset_ns must be >= 0, got {stamp_offset_ns}")
        self.laser = laser
        self.scan_rate_hz = float(rate)
        self.stamp_offset_ns = stamp_offset_ns
        self.source = source
        self.parser = LmsStreamParser()
        self.telegrams_in = 0
        self.scans_out = 0
        self.drops: dict[str, int] = dict.fromkeys(DROP_REASONS, 0)
        mask = np.zeros(laser.beams, dtype=bool)
        mask[list(laser.masked_beams)] = True
        self._masked = mask

    # ------------------------------------------------------------------ inputs

    def feed(self, chunk: bytes | bytearray | memoryview, rx_stamp_ns: int) -> IngestResult[LaserScan]:
        """Consume one chunk of the serial byte stream.

        Args:
            chunk: bytes as read from the port (any size, any alignment).
            rx_stamp_ns: host time the chunk was read, ns; telegrams completed by this
                chunk get it as their receive time.

        Returns:
            The scans completed by the chunk and the errors the parser counted in it.
            Never raises for any byte content.
        """
        out: IngestResult[LaserScan] = IngestResult()
        stats = self.parser.stats
        before = [getattr(stats, f) for f, _ in _STAT_REASONS]
        telegrams = self.parser.feed(chunk)
        for (f, reason), n0 in zip(_STAT_REASONS, before, strict=True):
            n = getattr(stats, f) - n0
            if n:
                self._drop(out, reason, f"{n} telegram(s) dropped: {reason}", n)
        for tel in telegrams:
            self._telegram(out, tel, rx_stamp_ns)
        return out

    def feed_datagram(
        self, datagram: bytes | bytearray | memoryview, rx_stamp_ns: int
    ) -> IngestResult[LaserScan]:
        """Decode one UDP datagram (exactly one telegram); never raises for bad bytes."""
        out: IngestResult[LaserScan] = IngestResult()
        try:
            tel = decode_datagram(datagram)
        except ProtocolError as e:
            self._drop(out, "bad_crc" if isinstance(e, CrcError) else "bad_framing", str(e))
            return out
        self._telegram(out, tel, rx_stamp_ns)
        return out

    def reset(self) -> IngestResult[LaserScan]:
        """Forget a partial telegram (after the link closed); counted as ``truncated``."""
        out: IngestResult[LaserScan] = IngestResult()
        pending = self.parser.pending_bytes
        self.parser.reset()
        if pending:
            self._drop(out, "truncated", f"partial telegram of {pending} bytes discarded")
        return out

    # ------------------------------------------------------------------ internals

    def _drop(self, out: IngestResult[LaserScan], reason: str, error: str, n: int = 1) -> None:
        self.drops[reason] = self.drops.get(reason, 0) + n
        out.drop(reason, error, n)

    def _telegram(self, out: IngestResult[LaserScan], tel: LmsTelegram, rx_stamp_ns: int) -> None:
        self.telegrams_in += 1
        n = len(tel.words)
        if tel.partial_scan:
            self._drop(out, "partial_scan", "interlaced (partial-scan) telegrams are not supported")
            return
        if n != self.laser.beams:
            self._drop(out, "beam_count", f"telegram of {n} values, profile has {self.laser.beams}")
            return
        out.messages.append(self.scan(tel, rx_stamp_ns))
        self.scans_out += 1

    def scan(self, tel: LmsTelegram, rx_stamp_ns: int) -> LaserScan:
        """Build the scan of one telegram with the profile's beam count.

        Args:
            tel: a measured-values telegram with ``laser.beams`` values.
            rx_stamp_ns: host receive time of the telegram's last byte, ns.
        """
        laser = self.laser
        raw = tel.range_raw(laser.range_bits)
        unit_m = 0.001 if tel.unit == UNIT_MM else 0.01
        ranges_m = (raw * unit_m).astype(np.float32)
        invalid = (raw >= laser.range_code_min_cm) | self._masked | (ranges_m < laser.range_min_m)
        ranges_m[invalid] = np.nan
        intensity = tel.intensity(laser.range_bits)
        intensity[invalid] = 0
        stamp_ns = max(0, rx_stamp_ns - self.stamp_offset_ns)
        return LaserScan(
            Header(stamp_ns=stamp_ns, seq=0, source=self.source, valid=True),
            angle_min_rad=laser.angle_min_rad,
            angle_increment_rad=laser.angle_increment_rad,
            range_max_m=laser.range_code_min_cm * unit_m,
            ranges_m=ranges_m,
            intensity=intensity,
            scan_rate_hz=self.scan_rate_hz,
            rx_stamp_ns=rx_stamp_ns,
            hw_stamp_ns=None,
        )
