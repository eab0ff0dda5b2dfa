"""The fault campaign ([5/8] item 7): hw_sim's link faults, the judge of bench/faults.py,
and its short form on the live demo stack."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from hw_sim.faults import FaultPlan, FaultyByteSink, FaultyCanSink
from hw_sim.transports.base import SinkStats
from protocol.paths import INSTALL_ROOT
from services.scoring.metrics import Track, Truth


def _bench() -> ModuleType:
    # bench/faults.py imports bench/_boot.py first, the preamble of a bench run as a script
    # (sys.path, one BLAS thread): this process has its path already, and its environment
    # (which later tests' subprocesses inherit) stays as it is
    boot = ModuleType("_boot")
    boot.REPO_ROOT = INSTALL_ROOT  # type: ignore[attr-defined]
    sys.modules.setdefault("_boot", boot)
    spec = importlib.util.spec_from_file_location("bench_faults", INSTALL_ROOT / "bench" / "faults.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["bench_faults"] = mod
    spec.loader.exec_module(mod)
    return mod


class _Can:
    def __init__(self) -> None:
        self.stats = SinkStats()
        self.frames: list[tuple[int, bool, int | None]] = []

    def send(self, arbitration_id: int, data: bytes, t_ns: int | None = None,
             extended: bool = False) -> bool:
        self.frames.append((arbitration_id, extended, t_ns))
        return True

    def describe(self) -> str:
        return "test"

    def close(self) -> None:
        pass


class _Bytes:
    def __init__(self) -> None:
        self.stats = SinkStats()
        self.chunks: list[bytes] = []

    def send(self, data: bytes, t_ns: int | None = None) -> bool:
        self.chunks.append(data)
        return True

    def delay_ns(self, n_bytes: int) -> int:
        return 0

    def describe(self) -> str:
        return "test"

    def close(self) -> None:
        pass


def test_the_fault_plan_parses_and_refuses_nonsense() -> None:
    plan = FaultPlan.parse("laser-cut@18+2,can-foreign@28+5:2000,laser-garbage@34+2")
    assert [f.kind for f in plan.faults] == ["laser-cut", "can-foreign", "laser-garbage"]
    assert plan.faults[1].rate == 2000 and plan.faults[2].rate == 5000  # the default
    assert FaultPlan.parse(plan.text()) == plan
    for bad in ("laser-cut@18", "cut@1+2", "laser-cut@-1+2", "can-cut@1+0", "can-cut@x+1"):
        with pytest.raises(ValueError, match="fault"):
            FaultPlan.parse(bad)


def test_the_can_faults_cut_and_flood_at_their_rate() -> None:
    real = _Can()
    sink = FaultyCanSink(real, FaultPlan.parse("can-cut@1+0.5,can-foreign@2+1:2000"))
    period_ns = 12_500_000  # the vehicle's 80 frames/s
    sent = [sink.send(0x110, bytes(8), t_ns=k * period_ns) for k in range(320)]  # 4 s
    own = [f for f in real.frames if f[0] in (0x110,)]
    assert len(own) == 320 - 40 and sent.count(False) == 40  # 0.5 s x 80 frames/s cut
    foreign = [f for f in real.frames if f[0] != 0x110]
    assert abs(len(foreign) - 2000) <= 1 and sink.faults.foreign_frames == len(foreign)
    assert sum(ext for _, ext, _ in foreign) == len(foreign) // 5  # one in five extended
    assert all(2e9 <= (t or 0) <= 3e9 + period_ns for _, _, t in foreign)


def test_the_laser_faults_cut_and_add_garbage() -> None:
    real = _Bytes()
    sink = FaultyByteSink(real, FaultPlan.parse("laser-cut@1+1,laser-garbage@3+1:4000"))
    tel = b"\x02" + bytes(20)
    sent = [sink.send(tel, t_ns=k * 200_000_000) for k in range(25)]  # 5 Hz, 5 s
    assert sent.count(False) == 5
    junk = [c for c in real.chunks if c != tel]
    assert abs(sum(map(len, junk)) - 4000) <= 2 and sink.faults.garbage_bytes == sum(map(len, junk))
    assert real.chunks.count(tel) == 20


def _track(t_s: np.ndarray, err_m: np.ndarray, status: list[str], std_m: float) -> tuple[Track, Truth]:
    n = len(t_s)
    stamps = (t_s * 1e9).astype(np.int64)
    truth_xy = np.stack([t_s * 3.0, np.zeros(n)], axis=1)
    pose = np.stack([truth_xy[:, 0] + err_m, truth_xy[:, 1], np.zeros(n)], axis=1)
    cov = np.tile(np.diag([std_m**2, std_m**2, 1e-4]), (n, 1, 1))
    track = Track(stamp_ns=stamps, pose=pose, cov=cov, status=np.array(status),
                  updated=np.ones(n, bool), nis=np.zeros(n), matched=np.zeros(n, np.int64))
    return track, Truth(stamps, truth_xy, np.zeros(n), np.zeros(n))


def test_the_judge_times_recovery_and_bounds_the_error() -> None:
    bench = _bench()
    faults = (bench.Fault("laser-cut", 5.0, 2.0), bench.Fault("can-cut", 12.0, 2.0))
    t = np.arange(0.0, 20.0, 0.05)
    status = ["tracking"] * len(t)
    err = np.full(len(t), 0.01)
    for k, s in enumerate(t):
        if 5.0 <= s < 8.0:
            status[k] = "dead_reckoning"  # back 1 s after the first cut ended
        if 12.0 <= s < 17.5:
            status[k] = "lost"  # 3.5 s after the second: too late
        if 16.0 <= s:
            err[k] = 0.5  # and 10 sigma off
    track, truth = _track(t, err, status, 0.05)
    seen = bench.Observed(fired={0: 5.0, 1: 12.0})
    seen.health = [(6.0, "gateway", "i", "degraded: laser: no data for 1.0 s", {}, {}),
                   (13.0, "gateway", "i", "degraded: can: no data for 1.0 s", {}, {})]
    rows = bench.judge(faults, seen, track, truth, 0, 20.0)
    assert rows[0]["ok"] and rows[0]["recover_s"] == pytest.approx(1.0, abs=0.06)
    assert rows[0]["worst_sigma"] == pytest.approx(0.2, abs=0.01)
    assert "laser: no data" in rows[0]["health"]
    assert not rows[1]["ok"] and "tracking after 3.5 s" in rows[1]["why"]
    assert "10.0 sigma" in rows[1]["why"]
    table = bench.format_table(rows)
    assert "laser-cut 2 s" in table and "NO:" in table


def test_the_short_campaign_on_the_live_stack(tmp_path: Path) -> None:
    """The CI form: foreign traffic, the corrupted map, a laser cut, a gateway kill,
    each judged by the campaign's full rule (the issue's numbers, not tolerances of
    ours): tracking again within 3 s of the fault's end, no pose from then to the next
    fault more than 3 sigma off the truth, and the fault seen in health (or, for the
    map, in the mapper's own line; the mapper is not restarted on the bad map). The
    gateway kill stops odometry and scans for about a second: the localizer must grow
    its covariance over the motion it did not see (it claimed tracking 3.2 m off)."""
    bench = _bench()
    rows, meta = bench.campaign(True, tmp_path / "faults", sys.stderr)
    print(bench.format_table(rows))
    by = {r["fault"]: r for r in rows}
    assert len(rows) == 4 and all("never fired" not in r.get("why", "") for r in rows)
    for r in rows:
        assert r.get("health"), f"{r['fault']}: not in health"
    assert "foreign CAN traffic" in by["can-foreign 2 s at 2000/s"]["health"]
    assert "not a natnav map file" in by["mapper restarted on a corrupted map"]["health"]
    assert "laser: no data" in by["laser-cut 2 s"]["health"]
    assert "gateway: token lost" in by["SIGKILL gateway"]["health"]
    for r in rows:
        assert r["ok"], r
        assert r["recover_s"] <= bench.RECOVER_S and r["worst_sigma"] <= bench.MAX_SIGMA
        assert r["poses_after"] > 0
