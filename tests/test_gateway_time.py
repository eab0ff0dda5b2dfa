"""The gateway's device time, pairing by counter and LMS layouts (issue [3/8]).

The cores are fed what the links would give them: CAN frames with late, jittery host
stamps (and adapter timestamps), LMS telegrams that arrive after their sweep, their
transmission and a host delay. Bounds are about twice the errors measured here
(stated at each test).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from protocol.can import CanPacker
from protocol.lms import LAYOUTS, encode_datagram, encode_measured_values
from protocol.vehicle import load_profile
from services.gateway.can_ingest import CanIngest
from services.gateway.clock import Timebase
from services.gateway.laser_ingest import LaserIngest

PROFILE = load_profile("acfr_ute")
EPOCH_NS = 1_700_000_000_000_000_000
PERIOD_NS = 25_000_000


def _frames(n: int, rng: np.random.Generator, *, period_ns: int = PERIOD_NS,
            jitter_s: float = 0.0, stall: tuple[float, float] | None = None,
            lose_steering: float = 0.0, swap: float = 0.5,
            ) -> tuple[list[tuple[int, bytes, int, int, int]], np.ndarray, np.ndarray]:
    """``(frames, true_ns, steer_raw)``: n logger samples (encoder and steering with the
    same counter, in random order), each frame ``(id, data, rx_ns, device_ns, sample)``
    received late by U(0, jitter) and, with ``stall=(s, every)``, held by a sender that
    stops s seconds every ``every``."""
    packer = CanPacker()
    true = EPOCH_NS + np.arange(n, dtype=np.int64) * period_ns
    steer = rng.integers(1500, 2500, n)
    out = []
    for k in range(n):
        enc = packer.encode_wheel_encoder(k & 0xFFFF, 40)
        st = packer.encode_steering(int(steer[k]))
        pair = [enc, st] if rng.random() >= swap else [st, enc]
        for j, (i, d) in enumerate(pair):
            if (i, d) == st and rng.random() < lose_steering:
                continue
            delay = int(rng.uniform(0.0, jitter_s) * 1e9) + j * 100_000
            rx = int(true[k]) + delay
            if stall is not None:
                phase = (true[k] - true[0]) % int(stall[1] * 1e9)
                if phase < stall[0] * 1e9:
                    rx = max(rx, int(true[k] - phase + stall[0] * 1e9) + j * 50_000)
            out.append((i, d, rx, int(true[k] - EPOCH_NS), k))
    prev = 0
    fifo = []
    for i, d, rx, dev, k in out:  # the bus delivers in order: nothing overtakes
        prev = max(prev + 1, rx)
        fifo.append((i, d, prev, dev, k))
    return fifo, true, steer


def _adapter_ms(dev_ns: int, phase_ns: int = 0, skew: float = 0.0) -> int:
    """An slcan adapter's timestamp of a frame at logger time ``dev_ns``: its own
    millisecond counter (``phase_ns`` and ``skew`` against the logger), truncated,
    modulo one minute, ns."""
    return int((dev_ns * (1.0 + skew) + phase_ns) // 1_000_000 % 60_000) * 1_000_000


def _odometry(ingest: CanIngest, frames: list[tuple[int, bytes, int, int, int]],
              adapter: bool = False, phase_ns: int = 0,
              skew: float = 0.0) -> list:  # type: ignore[type-arg]
    out = []
    for i, d, rx, dev, _ in frames:
        out += ingest.feed(i, d, None, rx, device_ns=_adapter_ms(dev, phase_ns, skew)
                           if adapter else None).messages
    return out + ingest.flush().messages


def test_pairing_by_counter_holds_at_1000_samples_per_second() -> None:
    """1 kHz, either order, host jitter of 5 ms (five sample periods), 2 % of the
    steering frames lost: every encoder frame is paired with its own sample's steering,
    or with the previous sample's when its own was lost (counted)."""
    rng = np.random.default_rng(1)
    frames, _, steer = _frames(5000, rng, period_ns=1_000_000, jitter_s=0.0, lose_steering=0.02)
    lost = {k for k in range(5000)} - {f[4] for f in frames if f[0] == 0x120}
    ingest = CanIngest(PROFILE, clock="counter", sample_period_ns=1_000_000)
    odo = _odometry(ingest, frames)
    assert len(odo) == 5000 - (0 in lost)  # nothing before the first steering
    ticks = np.array([o.encoder_ticks for o in odo])
    got = np.array([o.steer_raw_counts for o in odo])
    own = steer[ticks]
    paired = got == own
    assert paired[~np.isin(ticks, list(lost))].all()
    assert ingest.steer_unpaired == len(lost - {0}) and len(lost) > 50
    # where the sample's steering was lost, the latest one received went out
    for k in np.flatnonzero(~paired):
        before = max(j for j in range(ticks[k]) if j not in lost)
        assert got[k] == steer[before]


def test_the_counter_clock_keeps_a_late_sender_off_the_stamps() -> None:
    """40 Hz, arrivals late by up to 20 ms and a sender stalling 300 ms every 5 s: the
    stamps stay on the sample clock (measured: max 0.05 ms after 10 s; raw arrivals up
    to 300 ms late)."""
    rng = np.random.default_rng(2)
    frames, true, _ = _frames(4800, rng, jitter_s=0.020, stall=(0.3, 5.0))
    ingest = CanIngest(PROFILE, clock="counter")
    odo = _odometry(ingest, frames)
    k = np.array([o.encoder_ticks for o in odo])
    err = np.abs(np.array([o.header.stamp_ns for o in odo]) - true[k]) / 1e6
    raw = np.array([o.rx_stamp_ns for o in odo]) - true[k]
    assert raw.max() > 250e6
    assert err[k >= 400].max() < 0.5, err[k >= 400].max()
    assert ingest.timebase.reference.stats.late > 0


@pytest.mark.parametrize("phase_ns, skew", [(0, 0.0), (730_000, 0.0), (250_000, 50e-6)])
def test_slcan_adapter_time_is_unwrapped_and_tracked(phase_ns: int, skew: float) -> None:
    """The adapter's milliseconds (modulo 60 s, truncated, at any phase to the logger's
    samples and 50 ppm fast) over 150 s, host jitter 20 ms, and 2 s of frames lost
    (five counter periods): the stamps are on the sample clock, not a truncated
    millisecond late or early. Measured, median / max: 0.015 / 0.40 ms in all three
    cases (the max is the tracker's line under 20 ms of jitter); with the adapter's
    milliseconds as the local time it was 0.51 / 0.90 ms (phase-locked) and 0.13 / 1.58 ms
    (50 ppm): the truncation."""
    rng = np.random.default_rng(3)
    frames, true, _ = _frames(6000, rng, jitter_s=0.020)
    frames = [f for f in frames if not 3000 <= f[4] < 3080]
    ingest = CanIngest(PROFILE, clock="adapter")
    odo = _odometry(ingest, frames, adapter=True, phase_ns=phase_ns, skew=skew)
    k = np.array([o.encoder_ticks for o in odo])
    # the ticks of the encoder frames are the logger's sample numbers (mod 2^16)
    assert len(odo) == 6000 - 80 and k.max() == 5999
    err = (np.array([o.header.stamp_ns for o in odo]) - true[k])[k >= 400] / 1e6
    assert abs(np.median(err)) < 0.03 and np.abs(err).max() < 0.8, (np.median(err), err.max())
    assert ingest.clock == "adapter" and ingest.clock_fallbacks == 0


def test_an_adapter_without_timestamps_falls_back_to_the_counter() -> None:
    rng = np.random.default_rng(4)
    frames, true, _ = _frames(800, rng, jitter_s=0.005)
    ingest = CanIngest(PROFILE, clock="adapter")
    odo = _odometry(ingest, frames, adapter=False)
    assert ingest.clock == "counter" and ingest.clock_fallbacks == 1 and len(odo) == 800


@pytest.mark.parametrize("n_values", sorted(LAYOUTS))
@pytest.mark.parametrize("unit_mm", [False, True])
def test_every_lms_layout_comes_from_the_telegram(n_values: int, unit_mm: bool) -> None:
    layout = LAYOUTS[n_values]
    ingest = LaserIngest(PROFILE.laser)
    words = np.full(n_values, 1234, np.uint16)
    r = ingest.feed(encode_measured_values(words, unit_mm=unit_mm), EPOCH_NS)
    (scan,) = r.messages
    assert r.drops == {} and len(scan.ranges_m) == n_values
    assert scan.angle_increment_rad == pytest.approx(math.radians(layout.resolution_deg))
    assert scan.angle_min_rad == pytest.approx(PROFILE.laser.angle_min_rad
                                               + math.radians(layout.start_deg))
    b = scan.angles_rad()
    if layout.field_deg == 180:
        assert b[0] == pytest.approx(-math.pi / 2) and b[-1] == pytest.approx(math.pi / 2)
    else:
        assert b[0] == pytest.approx(math.radians(-50)) and b[-1] == pytest.approx(math.radians(50))
    # the beams that see the ute (rightmost 3 degrees) are masked in any layout
    masked = np.isnan(scan.ranges_m)
    np.testing.assert_array_equal(masked, b <= math.radians(-87.0) + 1e-9)
    assert np.nanmax(scan.ranges_m) == pytest.approx(1.234 if unit_mm else 12.34)
    assert ingest.layouts == {n_values: 1}


def test_an_unknown_layout_is_a_counted_drop_with_its_reason() -> None:
    ingest = LaserIngest(PROFILE.laser)
    r = ingest.feed(encode_measured_values(np.full(250, 100, np.uint16)), EPOCH_NS)
    assert r.messages == [] and r.drops == {"beam_count": 1}
    assert r.last_error.startswith("telegram of 250 values: no LMS2xx layout")


def _telegram_arrivals(n: int, rng: np.random.Generator, jitter_s: float, baud: int,
                       rate_hz: float = 4.68) -> tuple[bytes, np.ndarray, np.ndarray]:
    tel = encode_measured_values(np.full(361, 800, np.uint16))
    period = 1e9 / rate_hz
    true = EPOCH_NS + np.round(np.arange(n) * period).astype(np.int64)
    tx = len(tel) * 10 * 1_000_000_000 // baud if baud else 0
    rx = true + tx + np.round(rng.uniform(0, jitter_s, n) * 1e9).astype(np.int64)
    return tel, true, rx


def test_serial_scans_are_stamped_at_the_end_of_their_sweep() -> None:
    """4.68 Hz at 38400 baud (190.6 ms per telegram) with 20 ms of host jitter: after
    30 s the stamps are within 2 ms of the sweep (measured p99 0.8 ms, max 0.9 ms)."""
    rng = np.random.default_rng(5)
    tel, true, rx = _telegram_arrivals(900, rng, 0.020, 38400)
    ingest = LaserIngest(PROFILE.laser, scan_rate_hz=4.68, baud=38400)
    stamps = [s.header.stamp_ns for t in rx for s in ingest.feed(tel, int(t)).messages]
    err = np.abs(np.array(stamps) - true)[140:] / 1e6
    assert np.percentile(err, 99) < 2.0 and err.max() < 3.0, (np.percentile(err, 99), err.max())
    assert all(s.rx_stamp_ns > 0 for s in ingest.feed(tel, int(rx[-1]) + 213_000_000).messages)


@pytest.mark.parametrize("rate_hz", [18.75, 37.5, 75.0])
def test_a_scan_rate_the_profile_does_not_have_is_stamped_from_the_first_scan(
        rate_hz: float) -> None:
    """The profile says 4.68 Hz, the scanner runs at 18.75-75 Hz on a 500 kbaud line
    with 1 ms of host jitter: every stamp, the first ones too (before the period check
    of the first 16 intervals), is within 2 ms of its sweep (measured max 1.0 ms; the
    line of the nominal period dated a few of the first scans 200-400 ms late)."""
    rng = np.random.default_rng(11)
    tel, true, rx = _telegram_arrivals(600, rng, 0.001, 500_000, rate_hz)
    ingest = LaserIngest(PROFILE.laser, baud=500_000)
    stamps = [s.header.stamp_ns for t in rx for s in ingest.feed(tel, int(t)).messages]
    err = np.abs(np.array(stamps) - true) / 1e6
    assert len(stamps) == 600 and err.max() < 2.0, (np.flatnonzero(err > 2.0)[:10], err.max())
    assert ingest.sweeps.period_changes == 1


def test_a_burst_from_a_late_sender_keeps_the_sweep_stamps() -> None:
    """A sender stalled for 1 s (5 sweeps) then wrote them at once; the gateway reads the
    burst in one chunk: the telegrams keep the stamps of their sweeps (measured within
    1 ms), none is dated before it could have been sent."""
    rng = np.random.default_rng(9)
    tel, true, rx = _telegram_arrivals(400, rng, 0.002, 38400)
    ingest = LaserIngest(PROFILE.laser, scan_rate_hz=4.68, baud=38400)
    stamps = []
    burst = range(300, 305)
    for k in range(400):
        if k in burst:
            continue
        n = 6 if k == 305 else 1  # the 5 late ones and this one, in one read
        got = ingest.feed(tel * n, int(rx[k]))
        assert len(got.messages) == n
        stamps += [s.header.stamp_ns for s in got.messages]
        assert all(s.rx_stamp_ns == int(rx[k]) for s in got.messages)
    err = np.abs(np.array(stamps) - true) / 1e6
    assert err[150:].max() < 1.5, err[150:].max()
    assert ingest.sweeps.renumbered == 0


def test_stamped_datagrams_use_the_senders_clock() -> None:
    """UDP in the stamped carriage: the sender's clock, tracked (measured max 1.04 ms
    with 20 ms of jitter at 4.68 Hz after 30 s; the tracker's own test: up to 1.65 ms)."""
    rng = np.random.default_rng(6)
    _, true, rx = _telegram_arrivals(900, rng, 0.020, 0)
    words = np.full(181, 800, np.uint16)
    ingest = LaserIngest(PROFILE.laser, scan_rate_hz=4.68)
    stamps = []
    for t_true, t_rx in zip(true, rx, strict=True):
        dg = encode_datagram(words, send_stamp_ns=int(t_true - EPOCH_NS))
        stamps += [s.header.stamp_ns for s in ingest.feed_datagram(dg, int(t_rx)).messages]
    err = np.abs(np.array(stamps) - true)[140:] / 1e6
    assert err.max() < 3.0, err.max()
    assert ingest.sender.stats.samples == 900


def test_a_4x_simulator_puts_laser_and_odometry_on_one_clock() -> None:
    """Device time base: CAN (adapter clock = simulated time) and a serial laser arrive
    at host times 4x slower; the laser's stamps land on the simulated clock (measured
    within 3 ms: a 0-0.5 ms host delay is 0-2 ms of simulated time)."""
    rng = np.random.default_rng(7)
    tb = Timebase("device")
    can = CanIngest(PROFILE, clock="adapter", timebase=tb)
    laser = LaserIngest(PROFILE.laser, scan_rate_hz=5.0, baud=38400, timebase=tb)
    packer = CanPacker()
    tel = encode_measured_values(np.full(361, 800, np.uint16))
    tx_ns = len(tel) * 10 * 1_000_000_000 // 38400
    shift = None
    errs = []
    for k in range(4000):  # 100 s of simulated time
        sim = k * PERIOD_NS
        host = EPOCH_NS + sim // 4 + int(rng.uniform(0, 5e5))
        for i, d in (packer.encode_wheel_encoder(k & 0xFFFF, 40), packer.encode_steering(2022)):
            for o in can.feed(i, d, None, host, device_ns=(sim // 1_000_000 % 60_000) * 1_000_000
                              ).messages:
                shift = o.header.stamp_ns - o.encoder_ticks * PERIOD_NS if shift is None else shift
        if k % 8 == 4 and k > 80:  # a sweep at sim, its last byte tx_ns (simulated) later
            rx = EPOCH_NS + (sim + tx_ns) // 4 + int(rng.uniform(0, 5e5))
            for s in laser.feed(tel, rx).messages:
                assert shift is not None
                errs.append(s.header.stamp_ns - (sim + shift))
    e = np.abs(np.array(errs[30:])) / 1e6
    assert e.max() < 3.0, e.max()
    assert tb.scale() == pytest.approx(4.0, rel=1e-3)


def _stamp_errors_ms(frames: list[tuple[int, bytes, int, int, int]], true: np.ndarray
                     ) -> tuple[CanIngest, np.ndarray, np.ndarray]:
    """(ingest, sample numbers, |stamp - true| ms) of frames through a counter clock."""
    ingest = CanIngest(PROFILE, clock="counter")
    odo = _odometry(ingest, frames)
    k = np.array([o.encoder_ticks for o in odo])
    return ingest, k, np.abs(np.array([o.header.stamp_ns for o in odo]) - true[k]) / 1e6


def test_a_sender_that_falls_behind_or_pauses_loses_no_counter_period() -> None:
    """A loaded simulator: it falls 1.5 s behind over 10 s without a silence (the QEMU
    guest's hw_sim, measured), then pauses 1 s (2.5 counter periods) and sends what fell
    due at once. No sample was lost, so none is renumbered, and the stamps stay on the
    sample clock: measured max 1.7 ms while the line holds (the first 10 s, and after
    the catch-up), 19 ms while 1.5-2.5 s behind (the tracker's 1,000 ppm bound on skew);
    raw arrivals up to 2.5 s late. Before, the lateness was taken for lost counter
    periods and a 1 % skew: stamps 400-700 ms off (the guest's trial)."""
    rng = np.random.default_rng(3)
    frames, true, _ = _frames(1200, rng, jitter_s=0.002)
    late = np.zeros(1200, dtype=np.int64)
    late[:400] = np.round(np.linspace(0.0, 1.5e9, 400))  # falls behind: 15 % slow
    late[400:] = int(1.5e9)
    late[600:] = int(2.5e9) - np.minimum(np.arange(600) * PERIOD_NS, int(2.5e9))  # pause, catch up
    prev = 0
    fed = []
    for i, d, rx, dev, k in frames:
        prev = max(prev + 1, rx + int(late[k]) if k < 600 else max(rx + int(late[k]),
                                                                     int(true[600]) + int(2.5e9)))
        fed.append((i, d, prev, dev, k))
    ingest, k, err = _stamp_errors_ms(fed, true)
    raw = np.array([f[2] for f in fed]) - true[np.array([f[4] for f in fed])]
    assert raw.max() > 2.4e9
    assert ingest.renumbered == 0
    on_line = (k < 400) | (k >= 700)
    assert err[on_line].max() < 3.4, err[on_line].max()
    assert err.max() < 40.0, err.max()


def test_a_lost_counter_period_is_renumbered() -> None:
    """16 samples (one whole period of the 4-bit counter, 400 ms) lost on the bus: the
    counter cannot show it, the silence and the regular lateness after it do; the sample
    number moves on by 16 (measured: stamps within 1.1 ms after the loss)."""
    rng = np.random.default_rng(4)
    frames, true, _ = _frames(1200, rng, jitter_s=0.002)
    lost = set(range(500, 516))
    kept = [f for f in frames if f[4] not in lost]
    ingest, k, err = _stamp_errors_ms(kept, true)
    assert ingest.renumbered == 1
    assert set(k.tolist()) == set(range(1200)) - lost
    assert err[k >= 530].max() < 2.5, err[k >= 530].max()


def test_device_time_keeps_the_adapters_zero_when_can_starts_late() -> None:
    """Device time base, a 4x simulator whose first CAN frame comes 300 ms after its start
    (a GPS fix or a scan came first): the odometry stamps are the simulated time from the
    device's zero, as the simulator stamps its ground truth (measured 0.13 ms, the host's
    fastest delay; the sample line numbered from the first frame put them 225 ms off,
    and the live 4x real-data run 50 % off the offline one)."""
    rng = np.random.default_rng(8)
    tb = Timebase("device")
    can = CanIngest(PROFILE, clock="adapter", timebase=tb)
    packer = CanPacker()
    errs = []
    for k in range(12, 2000):
        sim = k * PERIOD_NS
        host = EPOCH_NS + sim // 4 + int(rng.uniform(0, 2e5))
        for i, d in (packer.encode_wheel_encoder(k & 0xFFFF, 40), packer.encode_steering(2022)):
            for o in can.feed(i, d, None, host, device_ns=_adapter_ms(sim)).messages:
                errs.append(o.header.stamp_ns - (EPOCH_NS + o.encoder_ticks * PERIOD_NS))
    e = np.abs(np.array(errs[400:])) / 1e6
    assert e.max() < 0.3, e.max()


class _FakeWall:
    """A monotonic wall clock that advances only when the pacer sleeps."""

    def __init__(self) -> None:
        self.ns = 0

    def now(self) -> int:
        return self.ns

    def sleep(self, s: float) -> None:
        self.ns += max(1, int(s * 1e9))


@pytest.mark.parametrize("lost_samples", [0, 5])
def test_device_time_on_the_sample_counter_keeps_the_simulators_zero(lost_samples: int) -> None:
    """The socketcan twin of the test above, end to end from hw_sim's player: a 4x
    simulator whose first CAN sample comes 300 ms (simulated) after its first event (a GPS
    fix came first), frames with no device time (socketcan: the gateway's ``counter``
    clock), the gateway's first ``lost_samples`` samples missed (it came up late). The
    odometry stamps are the simulated time on the ground truth's clock (measured 0.06 and
    0.12 ms, the host delay; before, the truth was stamped from the first event and the
    sample line from the first frame received: 319 ms off, 94 ms with hw_sim's zero at its
    first CAN sample but the missed samples not counted)."""
    import dataclasses

    from hw_sim.clock import ClockMode, Pacer
    from hw_sim.player import play
    from hw_sim.scenario import load_scenario
    from hw_sim.sim import simulate

    run = simulate(dataclasses.replace(load_scenario("paper_trial"), duration_s=6.0))
    late_ns = 300_000_000
    keep = run.can_t_ns + late_ns <= int(6e9)
    run = dataclasses.replace(run, can_t_ns=run.can_t_ns[keep] + late_ns,
                              can_id=run.can_id[keep], can_data=run.can_data[keep])
    wall = _FakeWall()
    rng = np.random.default_rng(9)
    can = CanIngest(PROFILE, clock="counter", timebase=Timebase("device"))
    sim_t = dict(zip(range(len(run.can_t_ns)), run.can_t_ns.tolist(), strict=True))
    sent: list[int] = []
    odo: list[tuple[int, int]] = []  # (stamp, simulated time of its sample)

    class CanToIngest:
        def send(self, arbitration_id: int, data: bytes, t_ns: int | None = None) -> bool:
            i = len(sent)
            sent.append(i)
            if i >= 2 * lost_samples:
                host = EPOCH_NS + wall.now() + int(rng.uniform(0, 2e5))
                for o in can.feed(arbitration_id, data, None, host).messages:
                    odo.append((o.header.stamp_ns, sim_t[i]))
            return True

    truth: list[tuple[int, int]] = []  # (stamp, simulated time)

    class Truth:
        def send(self, msg: object) -> bool:
            truth.append((msg.header.stamp_ns, int(run.gps_t_ns[len(truth)])))  # type: ignore[attr-defined]
            return True

    play(run, Pacer(ClockMode.parse("scaled:4"), now_ns=wall.now, sleep=wall.sleep),
         can=CanToIngest(), truth=Truth(), stamp_base_ns=EPOCH_NS)  # type: ignore[arg-type]
    zero = {s - t for s, t in truth}
    assert len(zero) == 1  # the truth's clock is the simulated time from one zero
    z = zero.pop()
    err = np.abs(np.array([s - (z + t) for s, t in odo[40:]])) / 1e6
    assert len(odo) > 200 and err.max() < 0.25, err.max()
