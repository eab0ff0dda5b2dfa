"""Helpers shared by the recorder tests: message factories, protobuf decoding of
Foxglove channels from the schema bytes, and ``natnav`` subprocesses."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import time
from typing import Any

import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from protocol.messages import (
    LANDMARK_CORNER,
    LANDMARK_POINT,
    GroundTruth,
    Header,
    Health,
    Landmarks,
    LaserScan,
    MapReply,
    Odometry,
    Pose,
)
from protocol.paths import INSTALL_ROOT


def decode_protobuf(schema_name: str, schema_data: bytes, data: bytes) -> Any:
    """Decode ``data`` with the FileDescriptorSet ``schema_data`` (as a Foxglove app does)."""
    fds = descriptor_pb2.FileDescriptorSet.FromString(schema_data)
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))
    return cls.FromString(data)


def yaw_of(q: Any) -> float:
    """Yaw of a quaternion message with fields x, y, z, w, rad."""
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def pose(seq: int, stamp_ns: int | None = None) -> Pose:
    return Pose(Header(stamp_ns if stamp_ns is not None else 1_000_000_000 + seq * 25_000_000,
                       seq, "localizer"),
                10.0 + 0.1 * seq, -5.0 + 0.05 * seq, 0.01 * seq,
                np.diag([0.04, 0.09, 0.0025]), matched=3)


def scan(seq: int) -> LaserScan:
    ranges = np.linspace(2.0, 20.0, 361, dtype=np.float32)
    ranges[5] = np.nan
    return LaserScan(Header(1_000_000_000 + seq * 200_000_000, seq, "gateway"),
                     -math.pi / 2, math.pi / 360, 80.0, ranges, np.zeros(361, np.uint8))


def landmarks(seq: int) -> Landmarks:
    m = 3
    f4 = np.float32
    return Landmarks(
        Header(1_000_000_000 + seq * 200_000_000, seq, "extractor"), seq,
        np.array([1.0, 2.0, 3.0], f4), np.array([0.5, -0.5, 0.0], f4),
        np.ones(m, f4), np.zeros(m, f4), np.tile(np.eye(2, dtype=f4) * 0.01, (m, 1, 1)),
        np.ones(m, f4), np.ones(m, f4), np.zeros(m, np.int32), np.ones(m, np.int32),
        np.array([LANDMARK_CORNER, LANDMARK_POINT, LANDMARK_POINT], np.uint8))


def map_reply(version: int = 1) -> MapReply:
    m = 4
    return MapReply(Header(1_000_000_000, 0, "mapper"), version, np.arange(m, dtype=np.int64),
                    np.arange(m, dtype=float) * 3.0, np.zeros(m), np.tile(np.eye(2) * 0.01, (m, 1, 1)),
                    np.zeros(m, np.uint8), np.ones(m, np.int32))


def odometry(seq: int) -> Odometry:
    return Odometry(Header(1_000_000_000 + seq * 25_000_000, seq, "gateway"), 1.5, 0.02, seq)


def ground_truth(seq: int) -> GroundTruth:
    return GroundTruth(Header(1_000_000_000 + seq * 200_000_000, seq, "gps"), 1.0, 2.0, 0.1)


def health(service: str = "extractor") -> Health:
    return Health(Header(1_000_000_000, 0, service), service, "abc", rates_in={"scan": 5.0},
                  metrics={"processing_ms": float("nan")})


def natnav(args: list[str], **kwargs: Any) -> subprocess.Popen[str]:
    """Start ``natnav <args>`` as a subprocess of this test (stdout/stderr piped)."""
    env = {**os.environ, "PYTHONPATH": str(INSTALL_ROOT), "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen([sys.executable, "-m", "services.cli", *args], cwd=INSTALL_ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kwargs)


def wait_line(proc: subprocess.Popen[str], needle: str, timeout_s: float = 30.0) -> str:
    """Read ``proc``'s stdout until a line containing ``needle``; AssertionError on exit/timeout."""
    assert proc.stdout is not None
    deadline = time.monotonic() + timeout_s
    seen: list[str] = []
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            if proc.poll() is not None:
                err = proc.stderr.read() if proc.stderr else ""
                raise AssertionError(f"process exited {proc.returncode}: {seen} {err}")
            time.sleep(0.02)
            continue
        seen.append(line)
        if needle in line:
            return line
    raise AssertionError(f"no line with {needle!r} within {timeout_s} s: {seen}")


def run_to_end(proc: subprocess.Popen[str], timeout_s: float = 60.0) -> tuple[int, str, str]:
    """Wait for ``proc`` to exit on its own (killed after ``timeout_s``)."""
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
    return proc.returncode, out, err
