"""Fault campaign on the demo stack ([5/8] item 7): one localization run of the paper's
trial (hw_sim + router + gateway, extractor, map service, localizer, each its own
process over Zenoh, as ``natnav demo``) with, in turn:

- SIGKILL of each service once (gateway, extractor, mapper, localizer, and the Zenoh
  router every session connects through; the launcher restarts each after 0.3 s);
- the laser link and the CAN link cut for 2 s each (hw_sim sends nothing on them);
- 5 s of foreign CAN traffic at 2,000 frames/s (ids outside the DBC, standard and
  extended) besides the vehicle's;
- garbage on the laser line (random bytes between the telegrams);
- the mapper restarted on a corrupted map file (it must refuse with one line, status 2,
  and not be restarted; the bench then restores the file and starts it again).

After each fault it checks: the pose is back to ``tracking`` within 3 s of the fault's
end (a killed service: the moment it holds its liveliness token again); no pose from
then until the next fault is more than 3 sigma off the truth (position, 2 dof:
sqrt(e' P^-1 e) <= 3; the simulator's noise-free pose); and the fault shows in health
(or, for the corrupted map, in the mapper's own line). It prints the table (fault,
down, time to recover, worst error and sigma-distance after recovery, what health
said) and exits 1 when a check fails.

Usage::

    .venv/bin/python bench/faults.py [--short] [--json] [--out DIR]

``--short`` (the CI form, tests/test_faults.py): 2 s of foreign traffic, the
corrupted map, a laser cut, a gateway kill, in a 26 s run.
"""

from __future__ import annotations

import _boot  # noqa: F401  (bench/_boot.py: one BLAS thread, the checkout first on sys.path)

import argparse
import contextlib
import json
import math
import os
import shutil
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
import zenoh

from protocol.errors import ProtocolError
from protocol.messages import Health, decode
from protocol.streams import key_for
from services.demo import stack
from services.demo.collect import Collector
from services.demo.run import Demo, DemoOptions, ServiceBadInput
from services.runtime.launch import Launcher
from services.scoring.metrics import Track, Truth

#: Recovery bound: tracking again this long after a fault ended, s.
RECOVER_S = 3.0
#: Largest Mahalanobis distance of a position after recovery (3 sigma, 2 dof).
MAX_SIGMA = 3.0
#: Health evidence is looked for until this long after a fault ended, s.
EVIDENCE_S = 4.0


@dataclass(frozen=True)
class Fault:
    """One scheduled fault: ``kind`` at ``t_s`` of simulated time for ``duration_s``."""

    kind: str  # kill | laser-cut | can-cut | can-foreign | laser-garbage | bad-map
    t_s: float
    duration_s: float = 0.0
    target: str = ""
    rate: float = 0.0

    @property
    def name(self) -> str:
        if self.kind == "kill":
            return f"SIGKILL {self.target}"
        if self.kind == "bad-map":
            return "mapper restarted on a corrupted map"
        extra = f" at {self.rate:g}/s" if self.rate else ""
        return f"{self.kind} {self.duration_s:g} s{extra}"


FULL = (
    Fault("kill", 3.0, target="router"),
    Fault("kill", 6.0, target="gateway"),
    Fault("kill", 11.0, target="extractor"),
    Fault("kill", 14.0, target="mapper"),
    Fault("laser-cut", 17.0, 2.0),
    Fault("can-cut", 22.0, 2.0),
    Fault("can-foreign", 26.5, 5.0, rate=2000.0),
    Fault("laser-garbage", 33.0, 2.0, rate=3000.0),
    Fault("kill", 37.0, target="localizer"),
    Fault("bad-map", 44.5),
)
SHORT = (
    Fault("can-foreign", 5.0, 2.0, rate=2000.0),
    Fault("bad-map", 9.0),
    Fault("laser-cut", 13.0, 2.0),
    Fault("kill", 19.0, target="gateway"),
)
DURATION_S = {"full": 50.0, "short": 26.0}
LINK_KINDS = ("laser-cut", "can-cut", "can-foreign", "laser-garbage")


@dataclass
class Observed:
    """What the bench saw while the run went (times in simulated seconds)."""

    fired: dict[int, float] = field(default_factory=dict)  # fault index -> t fired
    back: dict[int, float] = field(default_factory=dict)  # kill: token back at
    lines: dict[int, str] = field(default_factory=dict)  # bad-map: the mapper's line
    health: list[tuple[float, str, str, str, dict[str, int], dict[str, int]]] = \
        field(default_factory=list)  # (t, service, instance, status+error, drops, counts)
    alive: list[tuple[float, frozenset[str]]] = field(default_factory=list)


class FaultDemo(Demo):
    """The demo's localization run, with the campaign's faults fired on schedule."""

    def __init__(self, opts: DemoOptions, faults: tuple[Fault, ...], map_path: Path,
                 log: IO[str] | None = None) -> None:
        super().__init__(opts, log=log if log is not None else sys.stderr)
        self.faults = faults
        self.map_path = map_path
        self.good_map = map_path.with_suffix(".good")
        shutil.copyfile(map_path, self.good_map)
        self.seen = Observed()
        self._base_ns: int | None = None
        self._col: Collector | None = None
        self._health_lock = threading.Lock()
        from hw_sim.scenario import load_scenario

        self._gps_hz = float(load_scenario(opts.scenario).gps.rate_hz)

    # ------------------------------------------------------------------ the run
    def campaign(self) -> tuple[Track, Truth]:
        """Run the localization phase with the faults; the track and the exact truth."""
        self.out.mkdir(parents=True, exist_ok=True)
        self.logs.mkdir(parents=True, exist_ok=True)
        from services.runtime.session import open_session
        from services.runtime.shutdown import shutdown_signals

        with shutdown_signals(lambda s: self.stop.set(), on_second=self._hurry):
            try:
                router = stack.router_launcher(self.endpoint, self.opts.vehicle_id, self.logs,
                                               self._launcher_out)
                self._launchers.append(router)
                router.start()
                with open_session("client", connect=[self.endpoint]) as session, \
                        Collector(session, self.opts.vehicle_id) as col:
                    self._col = col
                    # every health message, not the collector's latest per service: a
                    # degraded state shorter than the supervision loop's stalls counts
                    sub = session.declare_subscriber(
                        key_for("health", self.opts.vehicle_id), self._on_health)
                    loc = self._phase("localization", col, self._sim_options(mapping=False),
                                      self.map_path, self._start_pose(mapping=False))
                    sub.undeclare()
                    return loc.data.track, self._exact_truth(loc.data)
            finally:
                self._stop_all()

    def _sim_options(self, *, mapping: bool) -> stack.SimOptions:
        from dataclasses import replace

        plan = ",".join(f"{f.kind}@{f.t_s:g}+{f.duration_s:g}" + (f":{f.rate:g}" if f.rate else "")
                        for f in self.faults if f.kind in LINK_KINDS)
        return replace(super()._sim_options(mapping=mapping), faults=plan or None)

    # ------------------------------------------------------------------ supervision
    def _sim_now(self) -> float | None:
        """Simulated time now, s (from the first ground-truth fix: stamped base + t)."""
        col = self._col
        if col is None:
            return None
        if self._base_ns is None:
            data = col.snapshot()
            if not len(data.truth):
                return None
            seq = int(data.truth_seq[0])
            self._base_ns = int(data.truth.stamp_ns[0]) - int(round(seq * 1e9 / self._gps_hz))
        return (time.time_ns() - self._base_ns) / 1e9

    def _poll(self, launchers: list[Launcher]) -> None:
        try:
            super()._poll(launchers)
        except ServiceBadInput:
            for la in launchers:
                bad = la.bad_input()
                if bad is None:
                    continue
                if bad.name != "mapper" or not self._expecting_bad_map():
                    raise
                i = next(k for k, f in enumerate(self.faults) if f.kind == "bad-map")
                self.seen.lines[i] = bad.error
                self.say(f"campaign: mapper refused the corrupted map: {bad.error}")
                shutil.copyfile(self.good_map, self.map_path)  # the operator mends it ...
                bad.error = ""
                bad.state = "backoff"  # ... and starts the mapper again
                bad.next_start = time.monotonic()
        self._tick(launchers)

    def _expecting_bad_map(self) -> bool:
        return any(f.kind == "bad-map" and i in self.seen.fired and i not in self.seen.lines
                   for i, f in enumerate(self.faults))

    def _tick(self, launchers: list[Launcher]) -> None:
        now = self._sim_now()
        col = self._col
        if now is None or col is None:
            return
        alive = frozenset(col.alive_services())
        if not self.seen.alive or self.seen.alive[-1][1] != alive:
            self.seen.alive.append((now, alive))
        for i, f in enumerate(self.faults):
            if i in self.seen.fired or now < f.t_s:
                if f.kind == "kill" and i in self.seen.fired and i not in self.seen.back \
                        and f.target in alive and now > self.seen.fired[i] + 0.2:
                    self.seen.back[i] = now
                continue
            self.seen.fired[i] = now
            self._fire(f, launchers)

    def _on_health(self, sample: zenoh.Sample) -> None:
        """Record one health message at the simulated time it arrived."""
        if sample.kind != zenoh.SampleKind.PUT:
            return
        try:
            h = decode(sample.payload.to_bytes(), Health)
        except ProtocolError:
            return
        now = self._sim_now() if self._base_ns is not None else None
        if now is None or not isinstance(h, Health):
            return
        with self._health_lock:
            self.seen.health.append((now, h.service, h.instance, f"{h.status}: {h.last_error}",
                                     dict(h.drops), dict(h.counts)))

    def _fire(self, f: Fault, launchers: list[Launcher]) -> None:
        if f.kind in LINK_KINDS:
            self.say(f"campaign: {f.name} (hw_sim)")
            return
        target = "mapper" if f.kind == "bad-map" else f.target
        proc = next((p for la in launchers for p in la.processes
                     if p.name == target and p.popen is not None), None)
        if proc is None or proc.popen is None:
            self.say(f"campaign: no {target} process to act on")
            return
        if f.kind == "bad-map":
            data = self.good_map.read_bytes()
            self.map_path.write_bytes(data[: len(data) // 2])  # torn: half the file
        self.say(f"campaign: {f.name} (pid {proc.popen.pid})")
        os.kill(proc.popen.pid, signal.SIGKILL)


# ---------------------------------------------------------------------------- judging


def _sigma_distance(track: Track, truth: Truth) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per pose: position error to the truth at its stamp (m), its Mahalanobis distance
    (2 dof), and whether the truth covers it."""
    t = truth.stamp_ns.astype(float)
    ok = (track.stamp_ns >= t[0]) & (track.stamp_ns <= t[-1])
    ex = track.pose[:, 0] - np.interp(track.stamp_ns, t, truth.xy_m[:, 0])
    ey = track.pose[:, 1] - np.interp(track.stamp_ns, t, truth.xy_m[:, 1])
    e = np.stack([ex, ey], axis=1)
    cov = track.cov[:, :2, :2]
    d = np.full(len(e), np.inf)
    for k in range(len(e)):
        with contextlib.suppress(np.linalg.LinAlgError):
            d[k] = math.sqrt(float(e[k] @ np.linalg.solve(cov[k], e[k])))
    return np.hypot(ex, ey), d, ok


def _evidence(f: Fault, i: int, seen: Observed, t0: float, t1: float) -> str:
    """What health (or the mapper's line) said about fault ``f`` within [t0, t1]."""
    if f.kind == "bad-map":
        return seen.lines.get(i, "")
    window = [h for h in seen.health if t0 <= h[0] <= t1]
    if f.kind == "kill":
        before = {h[2] for h in seen.health if h[1] == f.target and h[0] < t0}
        new = [h for h in window if h[1] == f.target and h[2] not in before]
        gone = any(f.target not in a for t, a in seen.alive if t0 <= t <= t1)
        if new:
            return (f"{f.target}: token {'lost, ' if gone else ''}new instance {new[0][2]} "
                    f"({new[0][3].split(':')[0]})")
        if gone:
            return f"{f.target}: liveliness token lost" + (", back" if i in seen.back else "")
        return ""
    words = {"laser-cut": "laser: no data", "can-cut": "can: no data",
             "can-foreign": "foreign CAN traffic"}
    if f.kind in words:
        hit = next((h for h in window if h[1] == "gateway" and words[f.kind] in h[3]), None)
        return f"gateway {hit[3][:90]}" if hit else ""
    # laser garbage: the gateway's false-STX and garbage counts grow, no telegram lost
    gw = [h for h in seen.health if h[1] == "gateway"]
    pre = [h for h in gw if h[0] < t0]
    post = [h for h in gw if h[0] <= t1]
    if not pre or not post:
        return ""
    d_stx = post[-1][5].get("laser_false_stx", 0) - pre[-1][5].get("laser_false_stx", 0)
    d_bytes = post[-1][5].get("laser_garbage_bytes", 0) - pre[-1][5].get("laser_garbage_bytes", 0)
    lost = sum(post[-1][4].get(r, 0) - pre[-1][4].get(r, 0) for r in ("bad_crc", "bad_framing"))
    return (f"gateway laser_garbage_bytes +{d_bytes}, laser_false_stx +{d_stx}, "
            f"telegrams lost {lost}") if d_bytes > 0 else ""


def judge(faults: tuple[Fault, ...], seen: Observed, track: Track, truth: Truth,
          base_ns: int, end_s: float) -> list[dict[str, Any]]:
    """One row per fault (see the module doc)."""
    t_pose = (track.stamp_ns - base_ns) / 1e9
    err_m, dist, covered = _sigma_distance(track, truth)
    tracking = np.array([s == "tracking" for s in track.status])
    rows = []
    for i, f in enumerate(faults):
        fired = seen.fired.get(i)
        row: dict[str, Any] = {"fault": f.name, "t_s": f.t_s}
        if fired is None:
            rows.append({**row, "ok": False, "why": "never fired"})
            continue
        if f.kind == "kill":
            end = seen.back.get(i, math.inf)
        elif f.kind == "bad-map":
            end = fired
        else:
            end = f.t_s + f.duration_s
        nxt = min([g.t_s for g in faults if g.t_s > f.t_s] + [end_s])
        row["down_s"] = round(end - fired, 2) if math.isfinite(end) else None
        after = (t_pose >= end) & tracking & covered
        if not after.any():
            rows.append({**row, "ok": False, "why": "never tracking again",
                         "health": _evidence(f, i, seen, fired, fired + EVIDENCE_S)})
            continue
        k0 = int(np.argmax(after))
        recover_s = max(0.0, float(t_pose[k0] - end))
        span = (t_pose >= t_pose[k0]) & (t_pose < nxt) & covered
        worst_m = float(err_m[span].max()) if span.any() else float("nan")
        worst_d = float(dist[span].max()) if span.any() else float("nan")
        said = _evidence(f, i, seen, fired, (end if math.isfinite(end) else fired) + EVIDENCE_S)
        why = []
        if recover_s > RECOVER_S:
            why.append(f"tracking after {recover_s:.1f} s > {RECOVER_S:g}")
        if not worst_d <= MAX_SIGMA:
            why.append(f"{worst_d:.1f} sigma > {MAX_SIGMA:g}")
        if not said:
            why.append("not in health")
        rows.append({**row, "recover_s": round(recover_s, 2), "worst_err_m": round(worst_m, 3),
                     "worst_sigma": round(worst_d, 2), "poses_after": int(span.sum()),
                     "health": said, "ok": not why, "why": "; ".join(why)})
    return rows


def format_table(rows: list[dict[str, Any]]) -> str:
    head = ("fault", "down s", "recover s", "worst m", "worst sigma", "ok", "health said")
    out = [head]
    for r in rows:
        out.append((r["fault"], "-" if r.get("down_s") is None else f"{r['down_s']:.1f}",
                     f"{r['recover_s']:.2f}" if "recover_s" in r else "-",
                     f"{r['worst_err_m']:.3f}" if "worst_err_m" in r else "-",
                     f"{r['worst_sigma']:.2f}" if "worst_sigma" in r else "-",
                     "yes" if r["ok"] else f"NO: {r['why']}", r.get("health", "")[:80]))
    widths = [max(len(str(r[c])) for r in out) for c in range(len(head) - 1)]
    return "\n".join("  ".join(str(c).ljust(w) for c, w in zip(r[:-1], widths, strict=True))
                     + "  " + str(r[-1]) for r in out)


def build_map(path: Path, scenario: str | None, seed: int | None) -> int:
    """The map of the campaign: the scenario's mapping run, offline, with true poses
    (as the demo's mapping phase, without running it live)."""
    from hw_sim.scenario import load_scenario
    from hw_sim.sim import simulate
    from services.demo.mapping import build_and_store
    from services.extractor.features import feature_fn
    from services.mapper.build import BuildParams, PosedScan

    run = simulate(load_scenario(scenario, seed=seed))
    fn, _ = feature_fn("css")
    scans = []
    for k in range(len(run.scan_t_s)):
        f = fn(run.ranges_m[k].astype(float), run.angles_rad, run.intensity[k])
        scans.append(PosedScan(int(run.scan_t_ns[k]), run.scan_pose[k], f.range_m, f.bearing_rad,
                               f.kind.astype(np.int64)))
    return len(build_and_store(scans, path, {"source": "bench/faults.py"}, BuildParams()))


def campaign(short: bool, out: Path, log: IO[str]) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    faults = SHORT if short else FULL
    duration = DURATION_S["short" if short else "full"]
    out.mkdir(parents=True, exist_ok=True)
    map_path = out / "map.sqlite"
    n = build_map(map_path, None, None)
    log.write(f"campaign: map of {n} landmarks from the mapping run (offline, true poses)\n")
    opts = DemoOptions(out=out, duration_s=duration, figures=False, can="slcan")
    demo = FaultDemo(opts, faults, map_path, log=log)
    t0 = time.monotonic()
    track, truth = demo.campaign()
    wall = time.monotonic() - t0
    if demo._base_ns is None:
        raise RuntimeError("no ground truth arrived: hw_sim did not drive")
    rows = judge(faults, demo.seen, track, truth, demo._base_ns, duration)
    meta = {"duration_s": duration, "wall_s": round(wall, 1), "poses": len(track),
            "faults": len(faults), "failed": sum(not r["ok"] for r in rows),
            "restarts": {}}
    return rows, meta


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--short", action="store_true", help="the CI form (4 faults, 26 s run)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--out", type=Path, default=Path("out/faults"), help="work folder")
    args = ap.parse_args(argv)
    rows, meta = campaign(args.short, args.out, sys.stderr)
    if args.json:
        print(json.dumps({"rows": rows, **meta}))
    else:
        print(format_table(rows))
        print(f"{meta['faults'] - meta['failed']} of {meta['faults']} faults recovered "
              f"(run {meta['duration_s']:g} s, {meta['poses']} poses, wall {meta['wall_s']} s)")
    return 0 if meta["failed"] == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
