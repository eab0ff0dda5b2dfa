"""The localizer's checkpoint: what it needs to resume after a restart (pure codec + bridge).

A :class:`Checkpoint` holds the filter's pose and covariance at a stamp, its status,
the map version it localised in and the controls held then. It is written by the node
(:mod:`services.localizer.checkpoint_file`, atomic replace) at a bounded rate and read
at start. This module does no I/O and reads no clock:

- :func:`encode` / :func:`decode`: ``b"NNCK"`` + u16 format version + u32 payload
  length + msgpack payload + u32 CRC-32 of the payload. A torn or corrupted file (short,
  wrong length, wrong CRC, wrong schema) raises :class:`CheckpointError`.
- :func:`bridge`: the pose and covariance at the first odometry sample after the
  restart. The vehicle may have moved while the localizer was down, with controls
  nobody recorded: the gap is predicted with the controls interpolated between the
  checkpoint's and the first new sample's, and their error is taken as a constant
  bias over the gap (not white noise): speed std ``speed_std + |dv| / 2 +
  accel_std * T / 2``, steering std ``steer_std + |dgamma| / 2 + steer_rate_std * T / 2``.
  So a standing vehicle resumes with a tight pose, one that drove on for seconds with
  a wide one.
"""

from __future__ import annotations

import math
import struct
import zlib
from dataclasses import dataclass

import msgpack
import numpy as np

from protocol.kinematics import motion_jacobians
from protocol.vehicle import VehicleGeometry
from services.runtime.params import DEG, Shown, param

MAGIC = b"NNCK"
FORMAT_VERSION = 1
_HEAD = struct.Struct("<4sHI")
_CRC = struct.Struct("<I")
NS_PER_S = 1_000_000_000
#: Substep of the gap prediction, s.
BRIDGE_STEP_S = 0.05


class CheckpointError(ValueError):
    """A checkpoint that cannot be used: torn, corrupted, another format or schema."""


@dataclass(frozen=True)
class Checkpoint:
    """The localizer's state at ``stamp_ns`` (sensor clock).

    Attributes:
        stamp_ns: time the pose refers to (the filter time).
        pose: (3,) ``[x_m, y_m, phi_rad]`` of the laser point; cov: (3, 3).
        status: the localizer's status then; status_reason: its evidence.
        map_version: version of the map localised in (0 if none).
        speed_mps: rear-axle speed held then; steer_rad: steering held then.
        written_ns: wall-clock time the node wrote it (the age check; 0 if unknown).
        vehicle_id: the vehicle it belongs to ("" if unknown).
    """

    stamp_ns: int
    pose: np.ndarray
    cov: np.ndarray
    status: str
    status_reason: str = ""
    map_version: int = 0
    speed_mps: float = 0.0
    steer_rad: float = 0.0
    written_ns: int = 0
    vehicle_id: str = ""

    @property
    def trusted(self) -> bool:
        """True when the localizer trusted this pose (tracking or dead reckoning)."""
        return self.status in ("tracking", "dead_reckoning")


def encode(ckpt: Checkpoint) -> bytes:
    """Bytes of a checkpoint (see the module docstring for the layout)."""
    payload = msgpack.packb({
        "stamp_ns": int(ckpt.stamp_ns),
        "pose": [float(v) for v in np.asarray(ckpt.pose, float).reshape(3)],
        "cov": [float(v) for v in np.asarray(ckpt.cov, float).reshape(9)],
        "status": str(ckpt.status),
        "status_reason": str(ckpt.status_reason),
        "map_version": int(ckpt.map_version),
        "speed_mps": float(ckpt.speed_mps),
        "steer_rad": float(ckpt.steer_rad),
        "written_ns": int(ckpt.written_ns),
        "vehicle_id": str(ckpt.vehicle_id),
    }, use_bin_type=True)
    return _HEAD.pack(MAGIC, FORMAT_VERSION, len(payload)) + payload + _CRC.pack(
        zlib.crc32(payload))


def decode(data: bytes) -> Checkpoint:
    """A checkpoint from bytes; raises :class:`CheckpointError` for anything else."""
    if len(data) < _HEAD.size + _CRC.size:
        raise CheckpointError(f"checkpoint is torn: {len(data)} bytes")
    magic, version, length = _HEAD.unpack_from(data)
    if magic != MAGIC:
        raise CheckpointError("not a natnav localizer checkpoint (bad magic)")
    if version != FORMAT_VERSION:
        raise CheckpointError(f"checkpoint format {version} is not {FORMAT_VERSION}")
    if len(data) != _HEAD.size + length + _CRC.size:
        raise CheckpointError(f"checkpoint is torn: {len(data)} bytes, header says "
                              f"{_HEAD.size + length + _CRC.size}")
    payload = data[_HEAD.size:_HEAD.size + length]
    (crc,) = _CRC.unpack_from(data, _HEAD.size + length)
    if zlib.crc32(payload) != crc:
        raise CheckpointError("checkpoint is corrupted (CRC mismatch)")
    try:
        d = msgpack.unpackb(payload, raw=False)
        pose = np.array(d["pose"], dtype=float).reshape(3)
        cov = np.array(d["cov"], dtype=float).reshape(3, 3)
        ckpt = Checkpoint(int(d["stamp_ns"]), pose, cov, str(d["status"]),
                          str(d.get("status_reason", "")), int(d.get("map_version", 0)),
                          float(d.get("speed_mps", 0.0)), float(d.get("steer_rad", 0.0)),
                          int(d.get("written_ns", 0)), str(d.get("vehicle_id", "")))
    except (KeyError, TypeError, ValueError, msgpack.UnpackException) as e:
        raise CheckpointError(f"checkpoint has a wrong schema: {e}") from e
    if not (np.all(np.isfinite(pose)) and np.all(np.isfinite(cov))):
        raise CheckpointError("checkpoint holds a non-finite pose or covariance")
    return ckpt


#: A rate in rad/s shown in deg/s.
DEG_PER_S = Shown("deg/s", math.degrees, math.radians)


@dataclass(frozen=True)
class GapNoise:
    """How much controls nobody saw (a restart gap, a stretch without odometry) may differ
    from the ones assumed (interpolated between the samples around the gap, or held).

    Attributes:
        speed_std_mps: floor of the speed error.
        accel_std_mps2: speed change the gap could hide, per second of gap.
        steer_std_rad: floor of the steering error.
        steer_rate_std_rps: steering change the gap could hide, per second of gap.
    """

    speed_std_mps: float = param(0.05, "m/s", "floor of the speed error over a gap (a "
                                 "restart, no odometry)", ge=0.0)
    accel_std_mps2: float = param(0.5, "m/s^2", "speed change a gap could hide, per second "
                                  "of it", ge=0.0)
    steer_std_rad: float = param(math.radians(1.0), "rad", "floor of the steering error over "
                                 "a gap", key="steer_std_deg", shown=DEG, ge=0.0)
    steer_rate_std_rps: float = param(math.radians(5.0), "rad/s", "steering change a gap "
                                      "could hide, per second of it",
                                      key="steer_rate_std_deg_s", shown=DEG_PER_S, ge=0.0)

    def blind_q(self, t0_s: float, t1_s: float, dv_mps: float = 0.0,
                dsteer_rad: float = 0.0) -> np.ndarray:
        """(2, 2) control covariance of one prediction step from ``t0_s`` to ``t1_s``
        (s into a stretch without odometry, since its start).

        The unseen control error is the bias of :func:`bridge` (std ``floor + |d| / 2 +
        rate * tau / 2`` after ``tau`` s, ``d`` the change of the control over the gap
        when the next sample is known, else 0), spread over the steps as white noise
        whose summed effect equals it: the step's variance is the growth of
        ``(std(tau) * tau) ** 2`` over the step divided by its length squared, so a
        straight drive ends with the bias's position variance whatever the steps.
        """
        dt = t1_s - t0_s
        if dt <= 0.0:
            return np.zeros((2, 2))

        def spread(floor: float, change: float, rate: float) -> float:
            def d(tau: float) -> float:
                tau = max(tau, 0.0)
                return (floor + 0.5 * abs(change)) * tau + 0.5 * rate * tau * tau
            return (d(t1_s) ** 2 - d(t0_s) ** 2) / (dt * dt)

        return np.diag([spread(self.speed_std_mps, dv_mps, self.accel_std_mps2),
                        spread(self.steer_std_rad, dsteer_rad, self.steer_rate_std_rps)])


def bridge(ckpt: Checkpoint, stamp_ns: int, speed_mps: float, steer_rad: float,
           geom: VehicleGeometry, noise: GapNoise | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(pose (3,), cov (3, 3))`` at ``stamp_ns``, the first odometry sample after a
    restart (axle speed ``speed_mps``, steering ``steer_rad``), from the checkpoint.

    The controls are interpolated linearly over the gap; their error is a constant
    bias (module docstring), so the covariance grows with the gap's length squared
    and with how much the controls changed.
    """
    n = noise or GapNoise()
    x = np.asarray(ckpt.pose, dtype=float).copy()
    P = np.asarray(ckpt.cov, dtype=float).copy()
    gap_s = max((stamp_ns - ckpt.stamp_ns) / NS_PER_S, 0.0)
    if gap_s <= 0.0:
        return x, P
    steps = max(1, math.ceil(gap_s / BRIDGE_STEP_S))
    dt = gap_s / steps
    v0, g0 = float(ckpt.speed_mps), float(ckpt.steer_rad)
    G_sum = np.zeros((3, 2))  # sensitivity of the final state to a constant control bias
    for k in range(steps):
        w = (k + 0.5) / steps
        v = v0 + w * (speed_mps - v0)
        g = g0 + w * (steer_rad - g0)
        x, F, G = motion_jacobians(x, v, g, dt, geom)
        P = F @ P @ F.T
        G_sum = F @ G_sum + G
    std_v = n.speed_std_mps + 0.5 * abs(speed_mps - v0) + 0.5 * n.accel_std_mps2 * gap_s
    std_g = n.steer_std_rad + 0.5 * abs(steer_rad - g0) + 0.5 * n.steer_rate_std_rps * gap_s
    P = P + G_sum @ np.diag([std_v**2, std_g**2]) @ G_sum.T
    return x, 0.5 * (P + P.T)
