"""Dead reckoning of the laser frame between scans from wheel odometry (pure).

The laser point moves with the ute kinematics of the data README (and the paper's
Eq. 2): with the encoder wheel speed ve (rear left, H from the centreline), the
rear-axle speed is vc = ve / (1 - tan(g) H / L); in the vehicle frame the laser point
moves forward at vc (1 - b tan(g) / L) and left at vc a tan(g) / L, and phi' = vc tan(g) / L.
Samples are integrated with the previous sample's speed and steer held (zero-order
hold), translating along the midpoint heading (second order). Time is an argument (ns stamps); nothing reads the clock.
"""

from __future__ import annotations

import math
from bisect import bisect_left
from collections import deque
from dataclasses import dataclass

#: a gap between odometry samples longer than this is not integrated (s).
MAX_GAP_S = 0.5
#: history kept for interpolation at scan stamps (samples; 40 Hz -> 10 s).
HISTORY = 400


@dataclass(frozen=True, slots=True)
class Geometry:
    """Ackermann geometry: wheelbase L, encoder offset H, laser a ahead / b left (m)."""

    wheelbase_m: float = 2.83
    encoder_offset_m: float = 0.76
    laser_a_m: float = 3.78
    laser_b_m: float = 0.50


#: The ACFR car-park ute (data README).
ACFR_UTE = Geometry()


class OdometryIntegrator:
    """Pose of the laser frame in an arbitrary odometry frame, from (stamp, speed, steer)."""

    def __init__(self, geometry: Geometry = ACFR_UTE) -> None:
        self._g = geometry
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
            g = self._g
            tg = math.tan(steer)
            vc = ve / (1.0 - tg * g.encoder_offset_m / g.wheelbase_m)
            fwd = vc * (1.0 - g.laser_b_m * tg / g.wheelbase_m)
            left = vc * g.laser_a_m * tg / g.wheelbase_m
            dphi = vc * tg / g.wheelbase_m * dt
            c, s = math.cos(phi + 0.5 * dphi), math.sin(phi + 0.5 * dphi)  # midpoint heading
            x += (c * fwd - s * left) * dt
            y += (s * fwd + c * left) * dt
            phi += dphi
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


def relative(p_prev: tuple[float, float, float], p_now: tuple[float, float, float]) -> tuple[float, float, float]:
    """(dx_m, dy_m, dphi_rad): pose ``p_now`` expressed in the frame of ``p_prev``."""
    dx, dy = p_now[0] - p_prev[0], p_now[1] - p_prev[1]
    c, s = math.cos(p_prev[2]), math.sin(p_prev[2])
    return (c * dx + s * dy, -s * dx + c * dy, p_now[2] - p_prev[2])
