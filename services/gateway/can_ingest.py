"""CAN ingest core: vehicle frames in, :class:`~protocol.messages.Odometry` out. Pure.

Each received frame goes through :class:`protocol.can.CanParser` (DBC id, DLC,
CRC-8 checksum, rolling counter, validity with hysteresis). Every good ``WheelEncoder``
frame gives one :class:`Odometry` (so odometry comes at the encoder frame rate, 40 Hz
on the ACFR ute) with the steering of the same logger sample.

**Pairing by counter.** The logger sends the two frames of a sample back to back, in
either order, with the same rolling counter value (protocol/can/vehicle.dbc). An
encoder frame is paired with the steering frame of its counter: at once when that came
first, else when it comes. When a frame of a later sample comes first (the steering
of this one was lost), the encoder goes out with the latest steering (one sample old,
counted ``steer_unpaired``). No timing is involved, so the pairing holds at any rate.
No odometry is emitted before the first steering value.

**Time.** Each frame has a local time on the clock of its source:

- ``adapter``: the logger's sample clock numbered by the interface's own clock: an
  slcan adapter's millisecond timestamps (unwrapped from their one-minute wrap) count
  the sample periods between frames, whole counter periods included, so a loss of any
  length is numbered right; the local time is the adapter's time of the first frame plus
  the sample number times the nominal sample period. (The adapter's milliseconds themselves are not the local time: they
  truncate, by 0-1 ms depending on where the frame fell in the adapter's tick, and on a
  logger whose samples keep one phase to that tick (the ACFR logger and hw_sim: 25 ms,
  whole milliseconds) the truncation is a constant no estimator can see, up to 1 ms.)
- ``counter``: the logger's sample clock, the encoder counter unwrapped into a sample
  number times the nominal sample period (both frames of a sample share it), numbered
  from the counter's 0 (the logger's first sample: the first frames missed are counted);
- ``host``: the best host stamp itself (kernel or receive time; no dejittering).

The local times go through the gateway's :class:`~services.gateway.clock.Timebase`
(the CAN bus is its reference stream) against the best host stamp of each frame, so a
frame that arrives late keeps the stamp of when it was sampled. Raw counts become m/s
and rad through the vehicle profile.

``header.valid`` is True only while both frames are valid under the parser's
hysteresis and the steering value is at most ``steer_max_age_ns`` older than the
encoder frame.

Drop reasons (one count per dropped frame): ``unknown_id`` (a standard id not in the
DBC), ``extended_id`` (a 29-bit id: the vehicle has none), ``remote_frame``,
``bad_dlc``, ``bad_checksum``, ``stale_counter`` (the rolling counter repeated: an old
frame), ``bad_frame`` (one cantools cannot decode). A counter that skipped ahead means
frames were lost on the bus before an intact one: the frame is used, the gap is
reported as ``lost_frames`` (one per missing frame), and the parser's hysteresis counts
it as a bad frame. A frame already dropped (checksum, DLC) is not lost a second time:
a single corrupted frame is one ``bad_checksum``, not also one ``lost_frames``.

**Foreign traffic.** Frames not of the vehicle (``unknown_id``, ``extended_id``,
``remote_frame``) are counted in :attr:`CanIngest.foreign_frames`, by id in
:attr:`CanIngest.foreign_ids` (the first :data:`MAX_FOREIGN_IDS` ids seen), so a
flooded or misconfigured bus is visible; the gateway warns above a configured rate.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from pathlib import Path

from protocol.can import CanParser, Hysteresis, ParsedFrame
from protocol.can.dbc import CHECKSUM_SIGNAL, COUNTER_SIGNAL
from protocol.errors import (
    ChecksumError,
    CounterError,
    DlcError,
    ProtocolError,
    UnknownFrameError,
)
from protocol.messages import Header, Odometry
from protocol.vehicle import VehicleProfile
from services.gateway.clock import Timebase, WrappingClock
from services.gateway.ingest import IngestResult, best_stamp_ns

#: DBC name of the wheel encoder frame.
ENCODER_FRAME = "WheelEncoder"
#: DBC name of the steering LVDT frame.
STEERING_FRAME = "SteeringLvdt"
#: Default largest age of the steering value behind a valid odometry message, ns
#: (10 frame periods at 40 Hz).
STEER_MAX_AGE_NS = 250_000_000
#: Drop reasons this core reports, in the order of the checks.
DROP_REASONS = ("bad_frame", "unknown_id", "extended_id", "remote_frame", "bad_dlc",
                "bad_checksum", "stale_counter")
#: Drop reasons of frames that are not the vehicle's (foreign traffic).
FOREIGN_REASONS = ("unknown_id", "extended_id", "remote_frame")
#: Foreign ids tallied one by one (the rest only in the total).
MAX_FOREIGN_IDS = 64
#: Local clocks of the CAN frames (see the module doc).
CAN_CLOCKS = ("adapter", "counter", "host")
#: The slcan adapter's timestamps wrap at one minute, ns.
ADAPTER_WRAP_NS = 60_000_000_000
#: Encoder frames at the regular period, after a silence, late by half a counter period,
#: that show whole counter periods of samples were lost (``counter`` clock).
BEHIND_FRAMES = 3

_REASON_OF: tuple[tuple[type[ProtocolError], str], ...] = (
    (UnknownFrameError, "unknown_id"),
    (DlcError, "bad_dlc"),
    (ChecksumError, "bad_checksum"),
)


@dataclass(frozen=True)
class _Steering:
    raw_counts: int
    steer_rad: float
    stamp_ns: int
    counter: int


@dataclass(frozen=True)
class _Encoder:
    ticks: int
    speed_raw: int
    stamp_ns: int
    hw_stamp_ns: int | None
    rx_stamp_ns: int
    counter: int


class CanIngest:
    """Turns the vehicle's CAN frames into odometry messages.

    Args:
        profile: vehicle profile (calibration of raw counts, sample period).
        dbc_path: DBC file; default the ACFR ute's ``protocol/can/vehicle.dbc``.
        hysteresis: frame validity hysteresis (default :class:`Hysteresis()`).
        steer_max_age_ns: largest steering age for a valid odometry message, ns.
        clock: local clock of the frames, one of :data:`CAN_CLOCKS`.
        sample_period_ns: the logger's sample period for the ``counter`` clock, ns
            (default the profile's ``sample_period_s``).
        timebase: the gateway's output clock (default a fresh host-mode one).
        source: ``header.source`` of the messages.

    Attributes:
        frames_in: frames fed so far.
        frames_ok: frames that passed every check.
        odometry_out: odometry messages produced.
        lost_frames: frames missing on the bus, from counter gaps.
        steer_unpaired: odometry sent with the previous sample's steering.
        foreign_frames: frames not of the vehicle (unknown id, extended id, remote).
        foreign_ids: ``(id, extended)`` -> frames, for the first MAX_FOREIGN_IDS ids.
        renumbered: whole counter periods of samples found missing (``counter`` clock).
        clock_fallbacks: 1 once an ``adapter`` clock fell back to ``counter`` (frames
            without an adapter time: the adapter has no timestamp option).
        drops: reason -> cumulative count of dropped frames.
    """

    def __init__(
        self,
        profile: VehicleProfile,
        *,
        dbc_path: str | Path | None = None,
        hysteresis: Hysteresis | None = None,
        steer_max_age_ns: int = STEER_MAX_AGE_NS,
        clock: str = "host",
        sample_period_ns: int | None = None,
        timebase: Timebase | None = None,
        source: str = "gateway",
    ) -> None:
        if steer_max_age_ns <= 0:
            raise ValueError(f"steer_max_age_ns must be > 0, got {steer_max_age_ns}")
        if clock not in CAN_CLOCKS:
            raise ValueError(f"clock {clock!r}: expected one of {CAN_CLOCKS}")
        period = (int(round(profile.sample_period_s * 1e9)) if sample_period_ns is None
                  else sample_period_ns)
        if period <= 0:
            raise ValueError(f"sample_period_ns must be > 0, got {period}")
        self.profile = profile
        self.clock = clock
        self.sample_period_ns = period
        self.timebase = timebase or Timebase()
        self.parser = CanParser(dbc_path, counter_hysteresis=hysteresis)
        for name in (ENCODER_FRAME, STEERING_FRAME):
            if name not in self.parser.frame_names():
                raise ValueError(f"the DBC has no {name} frame")
        self.steer_max_age_ns = steer_max_age_ns
        self.source = source
        self._ticks_mask = (1 << profile.ticks_bits) - 1
        self._specs = {self.parser.frame(n).frame_id: self.parser.frame(n)
                       for n in self.parser.frame_names()}
        self._modulo = self.parser.frame(ENCODER_FRAME).counter_modulo
        self._last_counter: dict[str, int] = {}
        self._adapter = WrappingClock(ADAPTER_WRAP_NS)
        self._sample: tuple[int, int, int] | None = None  # (counter, sample number, obs)
        self._adapter_sample: tuple[int, int, int] | None = None  # (counter, number, adapter)
        self._adapter_zero_ns = 0  # adapter time of the first frame (sample number 0)
        self._behind: deque[bool] = deque(maxlen=BEHIND_FRAMES)
        self._gap_cycles = 0  # whole counter periods the last silence could hold
        self._last_encoder_obs_ns: int | None = None
        self.renumbered = 0
        self.clock_fallbacks = 0
        self.lost_frames = 0
        self.steer_unpaired = 0
        self._steering: _Steering | None = None
        self._steering_used = False
        self._pending: _Encoder | None = None
        self.frames_in = 0
        self.frames_ok = 0
        self.odometry_out = 0
        self.drops: dict[str, int] = dict.fromkeys(DROP_REASONS, 0)
        self.foreign_frames = 0
        self.foreign_ids: dict[tuple[int, bool], int] = {}
        self._dropped_since_good: dict[str, int] = {}

    def frame_ids(self) -> list[int]:
        """Sorted arbitration ids of the vehicle's frames (for kernel filters)."""
        return sorted(self.parser.frame_ids())

    def can_filters(self) -> list[dict[str, int | bool]]:
        """python-can ``can_filters`` passing exactly the vehicle's standard-id frames."""
        return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in self.frame_ids()]

    def valid(self) -> bool:
        """True while both frames are valid under the hysteresis rule."""
        return self.parser.is_valid(ENCODER_FRAME) and self.parser.is_valid(STEERING_FRAME)

    def feed(
        self,
        arbitration_id: int,
        data: bytes | bytearray,
        hw_stamp_ns: int | None,
        rx_stamp_ns: int,
        *,
        device_ns: int | None = None,
        is_extended_id: bool = False,
        is_remote_frame: bool = False,
    ) -> IngestResult[Odometry]:
        """Process one received frame.

        Args:
            arbitration_id: CAN id.
            data: payload, 0..64 bytes.
            hw_stamp_ns: kernel or interface receive time on the host clock, ns, or None.
            rx_stamp_ns: host receive time, ns.
            device_ns: the interface's own time of the frame (slcan adapter clock,
                modulo its wrap), ns, or None; used by the ``adapter`` clock.
            is_extended_id: a 29-bit id frame (never one of the vehicle's).
            is_remote_frame: a remote frame (carries no data).

        Returns:
            zero or one :class:`Odometry` (sometimes two: a waiting encoder sample and
            this one), and the drop (if any) with its error text. Never raises for any
            frame content.
        """
        self.frames_in += 1
        out: IngestResult[Odometry] = IngestResult()
        if is_extended_id or is_remote_frame:
            if is_extended_id:
                self._foreign(out, "extended_id", arbitration_id, True,
                              f"extended-id frame 0x{arbitration_id:08X}")
            else:
                self._foreign(out, "remote_frame", arbitration_id, False,
                              f"remote frame 0x{arbitration_id:X}")
            return out
        if arbitration_id not in self._specs:
            self._foreign(out, "unknown_id", arbitration_id, False,
                          f"frame 0x{arbitration_id:03X} is not in the vehicle DBC")
            return out
        obs_ns = best_stamp_ns(hw_stamp_ns, rx_stamp_ns)
        name = self._specs[arbitration_id].name
        try:
            frame = self.parser.parse(arbitration_id, data, obs_ns)
        except CounterError as e:
            skipped = self._skipped_frame(arbitration_id, data)
            if skipped is None:
                self._drop(out, "stale_counter", str(e))
                return out
            frame, gap = skipped
            # frames of this id already dropped (checksum, DLC) are in the gap: not lost
            lost = max(0, gap - self._dropped_since_good.get(name, 0))
            if lost:
                self.lost_frames += lost
                out.drop("lost_frames", f"{e}: {lost} frame(s) lost before this one", lost)
        except ProtocolError as e:
            reason = next((r for cls, r in _REASON_OF if isinstance(e, cls)), "bad_frame")
            self._drop(out, reason, str(e))
            if reason in ("bad_dlc", "bad_checksum"):
                self._dropped_since_good[name] = self._dropped_since_good.get(name, 0) + 1
            return out
        self._dropped_since_good[frame.name] = 0
        self._last_counter[frame.name] = frame.counter
        self.frames_ok += 1
        stamp_ns, device_stamp_ns = self._stamp(frame, obs_ns, device_ns)
        if hw_stamp_ns is None:
            hw_stamp_ns = device_stamp_ns
        if frame.name == STEERING_FRAME:
            self._on_steering(out, frame, stamp_ns)
        elif frame.name == ENCODER_FRAME:
            enc = _Encoder(
                ticks=frame.values["encoder_ticks"] & self._ticks_mask,
                speed_raw=frame.values["speed_raw_counts"],
                stamp_ns=stamp_ns, hw_stamp_ns=hw_stamp_ns, rx_stamp_ns=rx_stamp_ns,
                counter=frame.counter)
            self._on_encoder(out, enc)
        return out

    def flush(self) -> IngestResult[Odometry]:
        """Emit a waiting encoder sample with the latest steering (e.g. at shutdown)."""
        out: IngestResult[Odometry] = IngestResult()
        if self._pending is not None:
            self._emit(out, self._pending, paired=False)
            self._pending = None
        return out

    # ------------------------------------------------------------------ pairing
    def _on_steering(self, out: IngestResult[Odometry], frame: ParsedFrame, stamp_ns: int) -> None:
        pending = self._pending
        if pending is not None and pending.counter != frame.counter:
            # a later sample's steering: the waiting encoder's own steering was lost
            self._pending = None
            self._emit(out, pending, paired=False)
        raw = frame.values["steer_raw_counts"]
        self._steering = _Steering(raw, self.profile.steer_rad(raw), stamp_ns, frame.counter)
        self._steering_used = False
        if pending is not None and pending.counter == frame.counter:
            self._pending = None
            self._emit(out, pending, paired=True)

    def _on_encoder(self, out: IngestResult[Odometry], enc: _Encoder) -> None:
        if self._pending is not None:  # its steering never came: use the latest
            self._emit(out, self._pending, paired=False)
            self._pending = None
        st = self._steering
        if st is not None and not self._steering_used and st.counter == enc.counter:
            self._emit(out, enc, paired=True)
        else:
            self._pending = enc

    def _emit(self, out: IngestResult[Odometry], enc: _Encoder, *, paired: bool) -> None:
        steering = self._steering
        if steering is None:
            return  # no steering value yet: nothing to publish
        if paired:
            self._steering_used = True
        else:
            self.steer_unpaired += 1
        fresh = abs(enc.stamp_ns - steering.stamp_ns) <= self.steer_max_age_ns
        out.messages.append(Odometry(
            Header(stamp_ns=enc.stamp_ns, seq=0, source=self.source,
                   valid=self.valid() and fresh),
            wheel_speed_mps=self.profile.wheel_speed_mps(enc.speed_raw),
            steer_rad=steering.steer_rad,
            encoder_ticks=enc.ticks,
            speed_raw_counts=enc.speed_raw,
            steer_raw_counts=steering.raw_counts,
            rx_stamp_ns=enc.rx_stamp_ns,
            hw_stamp_ns=enc.hw_stamp_ns,
        ))
        self.odometry_out += 1

    # ------------------------------------------------------------------ time
    def _stamp(self, frame: ParsedFrame, obs_ns: int, device_ns: int | None
               ) -> tuple[int, int | None]:
        """(stamp on the output clock, the device's own stamp on it or None)."""
        if self.clock == "adapter" and device_ns is None:
            # the adapter does not stamp (no Lawicel timestamp option): the sample
            # counter is the device clock from now on
            self.clock = "counter"
            self.clock_fallbacks += 1
        if self.clock == "adapter" and device_ns is not None:
            stamp = self.timebase.from_reference(
                self._adapter_sample_time(frame, self._adapter.unwrap(device_ns)), obs_ns)
            return stamp, stamp
        if self.clock == "counter":
            return self.timebase.from_reference(self._sample_time(frame, obs_ns), obs_ns), None
        return self.timebase.from_reference(obs_ns, obs_ns), None

    def _sample_time(self, frame: ParsedFrame, obs_ns: int) -> int:
        """Local time of a frame on the ``counter`` clock: its sample number times the
        sample period.

        The sample number follows the rolling counter (both frames of a sample share
        it; a skip of m counts m samples). Losses of a whole counter period are invisible
        in it, but not in the arrivals: nothing came for longer than the counter's
        advance explains. After such a silence, when the next :data:`BEHIND_FRAMES`
        encoder frames come at the regular period and more than half a counter period
        late on the line, the number moves on by the whole periods missed (at most those
        the silence can hold). A sender that paused and then sends what fell due at once
        (a burst) lost nothing, and neither did one that falls behind without a silence
        (a loaded simulator): neither is renumbered.
        """
        c = frame.counter
        if self._sample is None:
            # a logger's rolling counter is 0 at its first sample (protocol.can's packer,
            # hw_sim's): the first frame received is sample ``c``, whichever came before
            # it was missed, so the ``device`` time base keeps the device's zero (the
            # simulator's, where its truth is stamped from). Whole counter periods missed
            # are not seen; on the ``host`` time base the offset is the line's.
            self._sample = (c, c, obs_ns)
            return c * self.sample_period_ns
        c0, k0, t0 = self._sample
        d = (c - c0) % self._modulo
        k = k0 + d
        rate = 1.0 + self.timebase.reference.skew
        cycle_ns = self._modulo * self.sample_period_ns * rate
        silence_ns = obs_ns - t0 - d * self.sample_period_ns * rate
        if silence_ns > cycle_ns / 2:
            self._gap_cycles = round(silence_ns / cycle_ns)
            self._behind.clear()
        if frame.name == ENCODER_FRAME:
            k += self._periods_missed(k, obs_ns)
            self._last_encoder_obs_ns = obs_ns
        self._sample = (c, k, obs_ns)
        return k * self.sample_period_ns

    def _adapter_sample_time(self, frame: ParsedFrame, adapter_ns: int) -> int:
        """Local time of a frame on the ``adapter`` clock: its sample number times the
        sample period, the number advanced by the rolling counter's step plus the whole
        counter periods the adapter's clock saw pass (``adapter_ns``: unwrapped)."""
        c = frame.counter
        if self._adapter_sample is None:
            self._adapter_sample = (c, 0, adapter_ns)
            self._adapter_zero_ns = adapter_ns
            return adapter_ns
        c0, k0, a0 = self._adapter_sample
        d = (c - c0) % self._modulo
        samples = (adapter_ns - a0) / self.sample_period_ns
        k = k0 + d + self._modulo * round((samples - d) / self._modulo)
        self._adapter_sample = (c, k, adapter_ns)
        # on the adapter's clock from its first frame on: the ``device`` time base keeps
        # the device's zero (a simulator's start, where its other streams are stamped from)
        return self._adapter_zero_ns + k * self.sample_period_ns

    def _periods_missed(self, k: int, obs_ns: int) -> int:
        f = self.timebase.reference.fit
        last = self._last_encoder_obs_ns
        if f is None or self._gap_cycles == 0 or last is None:
            return 0
        period = self.sample_period_ns * (1.0 + f.skew)
        interval = obs_ns - last
        if interval > 1.25 * period:
            return 0  # the frame after the silence itself: not a judge of the rate
        late = obs_ns - f.at(k * self.sample_period_ns)
        cycle = self._modulo * period
        if interval < 0.75 * period or late <= cycle / 2:
            # a burst (the sender catching up) or back on the line: nothing was lost
            self._gap_cycles = 0
            self._behind.clear()
            return 0
        self._behind.append(True)
        if len(self._behind) < BEHIND_FRAMES:
            return 0
        m = min(self._gap_cycles, round(late / cycle))
        self._behind.clear()
        self._gap_cycles = 0
        if m <= 0:
            return 0
        self.renumbered += 1
        return self._modulo * m

    # ------------------------------------------------------------------ drops
    def _skipped_frame(
        self, arbitration_id: int, data: bytes | bytearray
    ) -> tuple[ParsedFrame, int] | None:
        """After a CounterError: the frame and the number of frames lost before it when
        its counter skipped ahead; None when it repeated (a stale frame).

        The parser checked DLC and checksum before the counter, so a frame whose
        counter skipped is intact: frames were lost on the bus before it.
        """
        spec = self._specs[arbitration_id]
        try:
            raw = spec.message.decode(bytes(data), decode_choices=False, scaling=False)
        except Exception:  # noqa: BLE001 - cannot happen after a good DLC and checksum
            return None
        counter = int(raw[COUNTER_SIGNAL])
        last = self._last_counter.get(spec.name)
        if last is None or counter == last:
            return None
        lost = (counter - last - 1) % spec.counter_modulo
        values = {k: int(v) for k, v in raw.items() if k not in (COUNTER_SIGNAL, CHECKSUM_SIGNAL)}
        return ParsedFrame(spec.name, values, counter), lost

    def _foreign(self, out: IngestResult[Odometry], reason: str, arbitration_id: int,
                 extended: bool, error: str) -> None:
        self.foreign_frames += 1
        key = (arbitration_id, extended)
        if key in self.foreign_ids or len(self.foreign_ids) < MAX_FOREIGN_IDS:
            self.foreign_ids[key] = self.foreign_ids.get(key, 0) + 1
        self._drop(out, reason, error)

    def top_foreign_ids(self, n: int = 3) -> str:
        """The ``n`` most frequent foreign ids, e.g. ``0x123 x900, 0x1ABCDEF0 (ext) x40``."""
        top = sorted(self.foreign_ids.items(), key=lambda kv: -kv[1])[:n]
        return ", ".join(f"0x{i:X}{' (ext)' if ext else ''} x{c}" for (i, ext), c in top)

    def _drop(self, out: IngestResult[Odometry], reason: str, error: str) -> None:
        self.drops[reason] = self.drops.get(reason, 0) + 1
        out.drop(reason, error)
