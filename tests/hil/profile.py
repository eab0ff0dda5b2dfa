"""Rates and lengths of the HIL scenarios, per transport and per machine.

The assertions never change (zero loss, every bad frame counted); only how hard and how
long the link is driven does. The ACFR ute sends two frames (encoder, steering) at
40 Hz: 80 frames/s is the nominal rate everywhere. The burst is the issue's full
1 Mbit/s bus load (about 8,000 frames/s for 10 s) where the machine can carry it, and
scaled down inside the QEMU guest, whose software CPU runs Python 15 to 45 times slower
than the host (see docs/hil.md for the measured rates).
"""

from __future__ import annotations

from dataclasses import dataclass

#: Frames per second the vehicle puts on the bus (2 frames at 40 Hz).
NOMINAL_RATE_HZ = 80.0
#: Full load of a 1 Mbit/s bus with 8-byte standard frames (~125 bits each with
#: stuffing), frames per second.
FULL_LOAD_RATE_HZ = 8000.0
#: Duration of the full-load burst in the issue, seconds.
FULL_LOAD_DURATION_S = 10.0


@dataclass(frozen=True)
class Profile:
    """How one run drives the link.

    Attributes:
        nominal_rate_hz: frames/s of the nominal-rate scenario.
        nominal_duration_s: its length, seconds.
        burst_rate_hz: frames/s of the burst scenario.
        burst_duration_s: its length, seconds.
        settle_timeout_s: how long a test waits for the last frame to arrive.
        trial_noise_m: run-to-run spread of the shortened trial's peak position error
            here (the late-sender test compares its peak with the clean run's within
            twice it), m; None where it was measured larger than the paper's 25 cm
            bound leaves room for (the QEMU guest, whose sender itself falls up to 1.5 s
            behind: clean peaks 4 to 25 cm), and only that bound applies.
    """

    nominal_rate_hz: float
    nominal_duration_s: float
    burst_rate_hz: float
    burst_duration_s: float
    settle_timeout_s: float
    trial_noise_m: float | None = None

    @property
    def nominal_frames(self) -> int:
        """Frames sent by the nominal-rate scenario."""
        return round(self.nominal_rate_hz * self.nominal_duration_s)

    @property
    def burst_frames(self) -> int:
        """Frames sent by the burst scenario."""
        return round(self.burst_rate_hz * self.burst_duration_s)


#: Real SocketCAN on a host kernel with vcan: the issue's figures.
NATIVE_SOCKETCAN = Profile(NOMINAL_RATE_HZ, 3.0, FULL_LOAD_RATE_HZ, FULL_LOAD_DURATION_S, 30.0,
                           trial_noise_m=0.009)
#: Real SocketCAN inside the QEMU guest (software CPU): same nominal rate, shorter, and
#: a burst at two thirds of the 600 frames/s the gateway sustains there with zero loss
#: (``natnav hil --rates``), so a loaded CI machine still has margin.
GUEST_SOCKETCAN = Profile(NOMINAL_RATE_HZ, 2.0, 400.0, 3.0, 60.0)
#: slcan over a pty on the host: python-can's slcan reads byte by byte, which caps it
#: (2,400 frames/s sustained through the gateway, ``natnav hil --rates --transport slcan``).
#: Its trial: clean peaks 1.98 to 2.87 cm over 5 runs (slcan adapter timestamps).
HOST_SLCAN = Profile(NOMINAL_RATE_HZ, 2.0, 2000.0, 2.0, 30.0, trial_noise_m=0.009)
#: slcan over a pty inside the guest.
GUEST_SLCAN = Profile(NOMINAL_RATE_HZ, 2.0, 100.0, 2.0, 60.0)


def profile_for(transport: str, in_guest: bool) -> Profile:
    """Return the profile of ``transport`` (``socketcan``/``slcan``) on this machine."""
    if transport == "socketcan":
        return GUEST_SOCKETCAN if in_guest else NATIVE_SOCKETCAN
    if transport == "slcan":
        return GUEST_SLCAN if in_guest else HOST_SLCAN
    raise ValueError(f"unknown HIL transport {transport!r}")
