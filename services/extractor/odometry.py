"""Dead reckoning of the laser frame between scans from wheel odometry (pure).

The laser point moves with the vehicle kinematics of :mod:`protocol.kinematics` (the
paper's Eq. 2): the encoder wheel speed (either rear wheel) is turned into the
rear-axle speed, and each interval between samples is one exact arc with the previous
sample's speed and steer held (zero-order hold). Time is an argument (ns stamps);
nothing reads the clock.
"""

from __future__ import annotations

import math
from bisect import bisect_left
from collections import deque

from protocol.kinematics import axle_speed_mps, laser_arc_step
from protocol.vehicle import VehicleGeometry, default_geometry

#: a gap between odometry samples longer than this is not integrated (s).
MAX_GAP_S = 0.5
#: history kept for interpolation at scan stamps (samples; 40 Hz -> 10 s).
HISTORY = 400


class OdometryIntegrator:
    """Pose of the laser frame in an arbitrary odometry frame, from (stamp, speed, steer)."""

    def __init__(self, geometry: VehicleGeometry | None = None) -> None:
        """``geometry``: the vehicle's (default: :func:`protocol.vehicle.default_geometry`)."""
        self._g = geometry or default_geometry()
        self._t: deque[int] = deque(maxlen=HISTORY)
        self._pose: deque[tuple[float, float, float]] = deque(maxlen=HISTORY)
        self._last: tuple[int, float, float] | None = None  # stamp_ns, ve, steer
        self.gaps = 0

    def add(self, stamp_ns: int, wheel_speed_mps: float, steer_rad: float) -> bool:
        """Add one sample; False (and not used) if out of order or not finite."""
        if not (math.isfinite(wheel_speed_mps) and math.isfinite(steer_rad)):
            return False
        if self._last is None:
            self._t.append(stamp_ns)
            self._pose.append((0.0, 0.0, 0.0))
            self._last = (stamp_ns, wheel_speed_mps, steer_rad)
            return True
        t0, ve, steer = self._last
        if stamp_ns <= t0:
            return False
        dt = (stamp_ns - t0) * 1e-9
        x, y, phi = self._pose[-1]
        if dt <= MAX_GAP_S:
            vc = axle_speed_mps(ve, steer, self._g)
            x, y, phi = laser_arc_step((x, y, phi), vc, steer, dt, self._g)
        else:
            self.gaps += 1
        self._t.append(stamp_ns)
        self._pose.append((x, y, phi))
        self._last = (stamp_ns, wheel_speed_mps, steer_rad)
        return True

    def pose_at(self, stamp_ns: int) -> tuple[float, float, float] | None:
        """Laser pose at ``stamp_ns`` (linear interpolation; held after the last sample
        for up to MAX_GAP_S); None when there is no odometry covering that time."""
        if not self._t:
            return None
        t = self._t
        if stamp_ns <= t[0]:
            return self._pose[0] if stamp_ns == t[0] else None
        if stamp_ns >= t[-1]:
            return self._pose[-1] if (stamp_ns - t[-1]) * 1e-9 <= MAX_GAP_S else None
        i = bisect_left(t, stamp_ns)
        t0, t1 = t[i - 1], t[i]
        w = (stamp_ns - t0) / (t1 - t0)
        p0, p1 = self._pose[i - 1], self._pose[i]
        return (p0[0] + w * (p1[0] - p0[0]), p0[1] + w * (p1[1] - p0[1]), p0[2] + w * (p1[2] - p0[2]))

