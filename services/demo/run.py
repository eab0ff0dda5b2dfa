"""``natnav demo``: the paper's trial, live, with every piece in its own process.

1. **Mapping run**: hw_sim drives the scenario with ground truth on; the gateway,
   extractor (separate processes) turn CAN frames and LMS telegrams into landmarks;
   the demo pairs each landmark message with the ground truth at its stamp and builds
   the map (``services.mapper.build``) into an SQLite file.
2. **Localization run**: hw_sim drives the scenario again with another noise seed;
   the map service serves the map, the localizer tracks the vehicle from the
   scenario's start pose; ground truth is only recorded, for scoring.
3. Progress every few seconds. The run is recorded as ``natnav record`` does
   (``localization.mcap`` in the output folder, which ``natnav report`` reads), then
   reported through the same path as ``natnav report``
   (:func:`services.recorder.report.report`: the one scorer,
   :mod:`services.scoring.metrics`, and the one figure set,
   :mod:`services.scoring.figures`), scored against the simulator's exact truth.

With ``--dataset DIR`` the ACFR logs are replayed through hw_sim's dataset source
instead (map from ``--map-run``, localise ``--run``, scored against RTK GPS).
"""

from __future__ import annotations

import json
import math
import os
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any, cast

import numpy as np

from protocol.errors import NatnavError
from protocol.pose2d import wrap_angles
from protocol.streams import DEFAULT_VEHICLE_ID
from protocol.vehicle import (
    DEFAULT_PROFILE,
    VehicleGeometry,
    VehicleProfile,
    load_profile,
)
from services.demo import stack
from services.demo.collect import Collector, LiveRun
from services.demo.mapping import build_and_store, posed_scans
from services.mapper.build import BuildParams
from services.mapper.store import MapStore
from services.recorder.mcapio import RecordingWriter
from services.recorder.report import report
from services.runtime.launch import Launcher
from services.runtime.profile import ServiceSpec
from services.runtime.session import open_session
from services.runtime.shutdown import shutdown_signals
from services.scoring.metrics import (
    Errors,
    RunRecord,
    ScoreView,
    Track,
    Truth,
    format_summary,
    latency_percentiles_ms,
    score,
)

if TYPE_CHECKING:
    from hw_sim.world import World

#: Period of the progress lines, s.
PROGRESS_PERIOD_S = 3.0
#: Longest wait for the services of a run to hold their liveliness tokens, s.
ALIVE_TIMEOUT_S = 45.0
#: Pause after the services are alive, so that their subscriptions are in place, s.
SETTLE_S = 1.0
#: After hw_sim ends, keep recording this long for the last poses, s.
TAIL_S = 1.0
#: A localization run whose localizer reported ``lost`` for more than this share of its
#: time failed: the demo says so and exits 1 (a run that diverged once exited 0).
LOST_SHARE_MAX = 0.10
#: hw_sim has driven this long (wall time) and no scan reached the demo: stop, s.
FIRST_SCANS_TIMEOUT_S = 10.0
#: Added to the scenario seed for the localization run (another noise draw).
LOCALIZATION_SEED_OFFSET = 1


class DemoInterrupted(Exception):
    """Ctrl-C / SIGTERM during the demo."""


class ServiceBadInput(NatnavError):
    """A service of the demo stopped on bad input (exit status 2): it is not restarted,
    the demo stops with the service's own line."""

    @staticmethod
    def of(service: str, line: str) -> ServiceBadInput:
        """From the service's ``natnav CMD: what (where)`` line."""
        _, sep, rest = line.partition(": ")
        return ServiceBadInput(f"{service} stopped on bad input: {rest if sep else line}")


@dataclass(frozen=True)
class DemoOptions:
    """Options of ``natnav demo`` (see ``natnav demo --help``)."""

    scenario: str | None = None
    dataset: str | None = None
    map_run: int = 1
    run: int = 2
    out: Path = Path("out/demo")
    clock: str = "realtime"
    can: str = "auto"
    port: int | None = None
    map_path: Path | None = None
    duration_s: float | None = None
    vehicle_id: str = DEFAULT_VEHICLE_ID
    figures: bool = True
    seed: int | None = None
    laser_rate_hz: float | None = None
    vehicle_profile: str | None = None
    localizer_set: dict[str, Any] = field(default_factory=dict)
    service_sets: dict[str, dict[str, Any]] = field(default_factory=dict)
    progress_period_s: float = PROGRESS_PERIOD_S


@dataclass
class PhaseResult:
    """One run of the demo: its data and the pids of its processes."""

    name: str
    data: LiveRun
    pids: dict[str, list[int]]
    restarts: dict[str, int]
    sim_summary: dict[str, Any]
    cpu_pct: dict[str, float] = field(default_factory=dict)


class Demo:
    """Runs the phases; every process under a :class:`Launcher`. Use :meth:`run`."""

    def __init__(self, opts: DemoOptions, log: IO[str] = sys.stderr) -> None:
        self.opts = opts
        self.log = log
        self.out = Path(opts.out)
        self.logs = self.out / "logs"
        self.stop = threading.Event()
        self.t0 = time.monotonic()
        self.port = opts.port or stack.free_tcp_port()
        self.endpoint = stack.endpoint_of(self.port)
        self.can = stack.can_transport(opts.can)
        self._launchers: list[Launcher] = []
        self._pids: dict[str, set[int]] = {}
        self._launcher_out = cast(IO[str], _Prefixed(log, self._elapsed))

    # ------------------------------------------------------------------ output
    def _elapsed(self) -> float:
        return time.monotonic() - self.t0

    def say(self, text: str) -> None:
        """One progress line on the log stream."""
        self.log.write(f"[{self._elapsed():6.1f} s] {text}\n")
        self.log.flush()

    # ------------------------------------------------------------------ main
    def run(self) -> dict[str, Any]:
        """Run the whole demo; returns the JSON result. Raises DemoInterrupted on Ctrl-C."""
        self.out.mkdir(parents=True, exist_ok=True)
        self.logs.mkdir(parents=True, exist_ok=True)
        with shutdown_signals(lambda s: self.stop.set(), on_second=self._hurry):
            try:
                return self._run()
            finally:
                self._stop_all()

    def _hurry(self, signum: int) -> None:
        for la in self._launchers:
            la.hurry(signum)

    def _stop_all(self) -> None:
        for la in reversed(self._launchers):
            la.stop()
        self._launchers.clear()

    def _check_inputs(self) -> None:
        """Read every input file and folder once before anything starts, so a bad one is
        one line (status 2) and not a stack that comes up and fails."""
        o = self.opts
        if o.dataset is not None:
            from navdata.acfr import check_runs
            check_runs(o.dataset, sorted({o.run} if o.map_path is not None else {o.map_run, o.run}))
        elif o.scenario is not None:
            from hw_sim.scenario import load_scenario
            load_scenario(o.scenario)
        if o.map_path is not None:
            with MapStore(o.map_path, readonly=True) as store:
                store.count()

    def _run(self) -> dict[str, Any]:
        o = self.opts
        self._check_inputs()
        laser = "a serial pty" if self.can == "slcan" else "UDP"
        self.say(f"natnav demo: router {self.endpoint}, CAN over {self.can}, laser over {laser}, "
                 f"clock {o.clock}, output {self.out}/ (logs in {self.logs}/)")
        if o.clock != "realtime":
            self.say(f"clock {o.clock}: hw_sim's devices carry simulated time and the gateway "
                     "stamps on it (time_base = device), so the stack runs at that pace")
        router = stack.router_launcher(self.endpoint, o.vehicle_id, self.logs, self._launcher_out)
        self._launchers.append(router)
        router.start()
        self._poll([router])
        result: dict[str, Any] = {"logs": str(self.logs), "router": self.endpoint,
                                  "can_transport": self.can,
                                  "clock": o.clock, "demo_pid": os.getpid()}
        with open_session("client", connect=[self.endpoint]) as session, \
                Collector(session, o.vehicle_id) as col:
            phases: list[PhaseResult] = []
            map_path = o.map_path
            if map_path is None:
                mapping = self._phase("mapping", col, self._sim_options(mapping=True), None,
                                      self._start_pose(mapping=True))
                phases.append(mapping)
                map_path = self.out / "map.sqlite"
                scans = posed_scans(mapping.data.landmarks, self._mapping_poses(mapping.data))
                lms = build_and_store(scans, map_path, params=map_build_params(), meta={
                    "source": "natnav demo mapping run", "scenario": o.scenario or o.dataset or
                    "paper_trial", "scans": len(scans)})
                self.say(f"map: {len(lms)} landmarks from {len(scans)} scans at ground-truth "
                         f"poses -> {map_path}")
                result["map"] = {"path": str(map_path), "landmarks": len(lms), "scans": len(scans)}
                if len(lms) == 0:
                    raise RuntimeError("the mapping run produced no landmark; see the logs in "
                                       f"{self.logs}")
            loc = self._phase("localization", col, self._sim_options(mapping=False), map_path,
                              self._start_pose(mapping=False))
            phases.append(loc)
            instances = {k: sorted(v) for k, v in col.instances.items()}
        with MapStore(map_path, readonly=True) as store:
            the_map = store.all()
        dgps = self._truth_with_heading(loc.data, mapping=False)
        truth = self._exact_truth(loc.data) if o.dataset is None else dgps
        recording = self.out / "localization.mcap"
        write_recording(recording, loc.data.raw, {"vehicle_id": o.vehicle_id})
        result["recording"] = str(recording)
        record = replace(loc.data.record, truth=truth, map_xy_m=the_map.xy_m,
                         map_cov=the_map.cov_m2)
        scan = None
        if o.figures and loc.data.scans:
            s = loc.data.scans[len(loc.data.scans) // 2]
            scan = (np.asarray(s.ranges_m, dtype=float), s.angles_rad())
        run_title = o.dataset and f"ACFR run {o.run}" or (o.scenario or "paper_trial")
        scored, files = report(record, self.out, command="demo", title=run_title,
                               paper_names=True, figures=o.figures, world=self._world(),
                               scan=scan)
        sc = scored.view("demo", latency_ms=latency_percentiles_ms(loc.data.latency_ns))
        result.update(sc.to_json())
        result["latency_landmarks_ms"] = latency_percentiles_ms(loc.data.landmarks_latency_ns)
        if o.dataset is None:
            result["stamp_error_ms"] = self._stamp_errors(loc.data)
        result["latency_scan_ms"] = latency_percentiles_ms(loc.data.scan_latency_ns)
        result["truth"] = "simulator (noise-free)" if o.dataset is None else "RTK GPS"
        if o.dataset is None:
            # the same run against the DGPS stream hw_sim published (1-2 cm noise)
            j = score(replace(record, truth=dgps), innovations_of=False).view("demo").to_json()
            result["vs_dgps"] = {k: j[k] for k in ("peak_pos_m", "rms_pos_m", "peak_heading_deg",
                                                   "within_2sigma", "within_2sigma_axes",
                                                   "nees_mean")}
        result["phases"] = {p.name: {"pids": p.pids, "restarts": p.restarts, "cpu_pct": p.cpu_pct,
                                     "poses": len(p.data.track), "truth": len(p.data.truth),
                                     "landmark_msgs": len(p.data.landmarks),
                                     "statuses": p.data.statuses, "sim": p.sim_summary}
                            for p in phases}
        result["instances"] = instances
        result["targets"] = targets_met(sc)
        ok, line = paper_verdict(float(sc.peak_pos_m), float(sc.peak_heading_deg))
        result["paper"] = {"ok": ok, "line": line, "peak_pos_m": PAPER_PEAK_POS_M,
                           "peak_heading_deg": PAPER_PEAK_HEADING_DEG}
        if o.figures:
            result["figures"] = [str(p) for p in files if p.suffix == ".png"]
        table = format_table(sc, title=f"natnav demo: localization run ({run_title})")
        table += f"\nscored against the {result['truth']} truth"
        if "vs_dgps" in result:
            v = result["vs_dgps"]
            table += (f"; against the DGPS stream: peak {_cm(v['peak_pos_m'])}, "
                      f"RMS {_cm(v['rms_pos_m'])}, within 2 sigma {_pct(v['within_2sigma'])}, "
                      f"NEES {_num(v['nees_mean'])}")
        for key, what in (("latency_scan_ms", "telegram -> scan (gateway)"),
                          ("latency_landmarks_ms", "telegram -> landmarks (+ extractor)")):
            lat = result[key]
            table += f"\nlatency {what}: p50 {_num(lat['p50'])} ms, p99 {_num(lat['p99'])} ms"
        result["table"] = table
        (self.out / "result.json").write_text(json.dumps(result, indent=2, default=str) + "\n")
        return result

    # ------------------------------------------------------------------ pieces
    def _sim_options(self, *, mapping: bool) -> stack.SimOptions:
        o = self.opts
        if o.dataset is not None:
            return stack.SimOptions(dataset=o.dataset, run=o.map_run if mapping else o.run,
                                    clock=o.clock, can=self.can, duration_s=o.duration_s,
                                    vehicle_profile=o.vehicle_profile)
        rate = None if mapping else o.laser_rate_hz
        seed = o.seed
        if not mapping:
            base = seed if seed is not None else _scenario_seed(o.scenario)
            seed = base + LOCALIZATION_SEED_OFFSET
        return stack.SimOptions(scenario=o.scenario, seed=seed, clock=o.clock, can=self.can,
                                duration_s=o.duration_s, laser_rate_hz=rate,
                                phase="mapping" if mapping else "localization",
                                vehicle_profile=o.vehicle_profile,
                                laser_baud=run_laser_baud(o))

    def _vehicle_profile(self) -> str:
        """The vehicle of the run: ``--vehicle-profile``, else the scenario's (the
        services and the simulator must agree), else the default (real data)."""
        o = self.opts
        if o.vehicle_profile is not None:
            return o.vehicle_profile
        if o.dataset is not None:
            return DEFAULT_PROFILE
        from hw_sim.scenario import load_scenario

        return load_scenario(o.scenario).profile

    def _profile(self) -> VehicleProfile:
        return load_profile(self._vehicle_profile())

    def _geometry(self) -> VehicleGeometry:
        return self._profile().geometry

    def _start_pose(self, *, mapping: bool) -> tuple[float, float, float]:
        o = self.opts
        if o.dataset is not None:
            return _dataset_start_pose(Path(o.dataset), o.map_run if mapping else o.run,
                                       self._profile())
        from hw_sim.scenario import load_scenario

        x, y, phi = load_scenario(o.scenario).start_laser_pose
        return (float(x), float(y), float(phi))

    def _world(self) -> World | None:
        """The scenario's world (for the path figure); None for real data."""
        if self.opts.dataset is not None:
            return None
        from hw_sim.scenario import load_scenario

        return load_scenario(self.opts.scenario, phase="localization").active_world

    def _mapping_poses(self, data: LiveRun) -> Truth:
        """Poses of the laser point behind the mapping run's landmarks.

        Simulation: the DGPS ground truth stream (position and heading). Real data: the
        RTK fixes carry no heading, and a heading from the fixes' track is noisy at
        5 Hz (about a degree, 35 cm at 20 m), so, as the paper's DGPS/LVDT/encoder
        fusion, the logged GPS and odometry are fused and smoothed
        (:func:`services.mapper.survey.reference_poses`) at each scan's stamp.
        """
        if self.opts.dataset is None:
            return data.truth
        return _dataset_reference(Path(self.opts.dataset), self.opts.map_run, data,
                                  self._profile())

    def _exact_truth(self, data: LiveRun) -> Truth:
        """The simulator's noise-free pose of the laser point at each ground-truth message.

        hw_sim numbers its fixes from 0 (``header.seq``) at ``k / gps.rate_hz`` of
        simulated time on the deterministic trajectory of the scenario, so the true
        pose behind message k is that trajectory's laser pose at that time.
        """
        from hw_sim.scenario import load_scenario
        from hw_sim.sim import trajectory

        sc = replace(load_scenario(self.opts.scenario), profile=self._vehicle_profile())
        if self.opts.duration_s is not None:
            sc = replace(sc, duration_s=self.opts.duration_s)
        t_s = np.round(data.truth_seq * (1e9 / sc.gps.rate_hz)) / 1e9
        if len(t_s) == 0:
            return data.truth
        pose = trajectory(sc).laser_at(t_s)
        return Truth(data.truth.stamp_ns, pose[:, :2].copy(),
                     wrap_angles(pose[:, 2]),
                     np.zeros(len(t_s)))

    def _stamp_errors(self, data: LiveRun) -> dict[str, dict[str, float]]:
        """The gateway's stamps minus the true sample times, ms (p50, p99, max of the
        absolute error, and the median signed error), for CAN (odometry) and the laser.

        The simulator's sample k of a stream is at ``k / rate`` of simulated time, its
        fix j at ``j / gps rate``, and a fix is stamped ``base + t_j`` on the host clock:
        the true time of sample k is ``base + t_k``. Messages are matched in order (the
        demo checks that nothing was dropped)."""
        from hw_sim.scenario import load_scenario
        from hw_sim.schedule import sample_times_ns

        sc = load_scenario(self.opts.scenario)
        duration = self.opts.duration_s if self.opts.duration_s is not None else sc.duration_s
        if not len(data.truth):
            return {}
        t_fix = np.round(data.truth_seq * (1e9 / sc.gps.rate_hz)).astype(np.int64)
        base = int(np.median(data.truth.stamp_ns - t_fix))
        laser_rate = self.opts.laser_rate_hz or sc.laser.rate_hz
        out = {}
        for name, stamps, rate in (("can", data.odometry_stamp_ns, sc.encoder.rate_hz),
                                   ("laser", data.scan_stamp_ns, laser_rate)):
            true = base + sample_times_ns(rate, duration)
            n = min(len(true), len(stamps))
            out[name] = stamp_error_ms(np.asarray(stamps[:n]) - true[:n])
            out[name]["n"] = float(n)
        return out

    def _truth_with_heading(self, data: LiveRun, *, mapping: bool) -> Truth:
        """The truth of a run; for RTK GPS (no heading) on the odometry's clock (the
        profile's ``[gps] time_offset_s``, as the offline readers) with the slip-corrected
        GPS track heading of the laser point filled in (navdata.groundtruth)."""
        truth = data.truth
        if self.opts.dataset is None:
            return truth
        profile = self._profile()
        truth = gps_on_odometry_clock(truth, profile)
        if np.isfinite(truth.phi_rad).any():
            return truth
        run = self.opts.map_run if mapping else self.opts.run
        return _dataset_truth_heading(Path(self.opts.dataset), run, truth, data.truth_seq,
                                      profile)

    def _phase(self, name: str, col: Collector, sim_opts: stack.SimOptions,
               map_path: Path | None, start_pose: tuple[float, float, float]) -> PhaseResult:
        """One run: services up (gateway last), hw_sim drives, record, stop everything."""
        o = self.opts
        what = "with ground truth for the map" if map_path is None else \
            "ground truth recorded for scoring only"
        self.say(f"phase {name}: {_describe_source(sim_opts)}, {what}")
        col.begin()
        self._pids = {k: v for k, v in self._pids.items() if k == "router"}
        sim_name = f"sim-{name}"
        sim_log = self.logs / f"{sim_name}.log"
        if sim_log.exists():
            sim_log.unlink()
        extra = _service_extra(o, self._vehicle_profile())
        # the start pose of this run is known: no checkpoint of an earlier run may win
        checkpoint = self.out / "localizer.ckpt"
        checkpoint.unlink(missing_ok=True)
        core_specs = [s for s in stack.stack_services(stack.StackOptions(
            stack.SimDevices("slcan", ""), map_path=map_path, initial_pose=start_pose,
            checkpoint_path=checkpoint, extra=extra))
            if s.name != "gateway"]
        core = self._launcher(core_specs, "core")
        core.start()
        self._wait_alive(col, [s.name for s in core_specs], [core])
        if self.can == "slcan":
            # hw_sim serves the ptys, so it starts first and waits for the gateway to
            # open the CAN channel before it drives.
            sim = self._sim(sim_opts, sim_name)
            sim.start()
            devices = stack.wait_sim_ready(sim, sim_log, stop=self.stop)
            gateway = self._launcher(self._gateway_specs(devices), "gateway")
            gateway.start()
            self._wait_alive(col, ["gateway"], [core, gateway, sim])
        else:
            # socketcan: hw_sim drives at once, so the gateway goes first (laser on UDP).
            udp = stack.free_udp_port()
            devices = stack.SimDevices("socketcan", "vcan0", "udp", laser_udp_port=udp)
            gateway = self._launcher(self._gateway_specs(devices), "gateway")
            gateway.start()
            self._wait_alive(col, ["gateway"], [core, gateway])
            sim = self._sim(replace(sim_opts, can="socketcan:vcan0", laser=f"udp:{udp}"), sim_name)
            sim.start()
        launchers = [core, gateway, sim]
        self.say(f"phase {name}: services alive ({', '.join(sorted(col.alive_services()))}); "
                 f"hw_sim drives")
        cpu = self._supervise(name, col, [*launchers, self._launchers[0]], sim)
        t_end = time.monotonic() + TAIL_S
        while time.monotonic() < t_end:
            self._check_stop()
            self._poll(launchers)
            time.sleep(0.05)
        pids = {p.name: sorted(self._pids.get(p.name, set())) for la in launchers
                for p in la.processes}
        restarts = {p.name: p.restarts for la in launchers for p in la.processes}
        data = col.snapshot()
        for la in launchers:
            la.stop()
            self._launchers.remove(la)
        summary = _sim_summary(sim_log)
        save_run_data(self.out / f"{name}_data.npz", data)
        self.say(f"phase {name}: done; {len(data.track)} poses, {len(data.truth)} truth samples, "
                 f"{len(data.landmarks)} landmark messages")
        return PhaseResult(name, data, pids, restarts, summary, cpu)

    def _gateway_specs(self, devices: stack.SimDevices) -> list[ServiceSpec]:
        return [s for s in stack.stack_services(stack.StackOptions(
            devices, extra=_service_extra(self.opts, self._vehicle_profile())))
            if s.name == "gateway"]

    def _launcher(self, specs: list[ServiceSpec], label: str) -> Launcher:
        la = stack.services_launcher(specs, label, self.endpoint, self.opts.vehicle_id,
                                     self.logs, self._launcher_out)
        self._launchers.append(la)
        return la

    def _sim(self, sim_opts: stack.SimOptions, sim_name: str) -> Launcher:
        la = stack.sim_launcher(sim_opts, self.endpoint, self.opts.vehicle_id, self.logs,
                                self._launcher_out, sim_name)
        self._launchers.append(la)
        return la

    def _wait_alive(self, col: Collector, names: list[str], launchers: list[Launcher]) -> None:
        """Supervise until every service of ``names`` holds a liveliness token."""
        deadline = time.monotonic() + ALIVE_TIMEOUT_S
        while time.monotonic() < deadline:
            self._check_stop()
            self._poll(launchers)
            for la in launchers:
                failed = [p.name for p in la.processes if p.state == "failed"]
                if failed:
                    raise RuntimeError(f"{', '.join(failed)} failed at start; see {self.logs}/")
            if set(names) <= col.alive_services():
                time.sleep(SETTLE_S)
                return
            time.sleep(0.1)
        raise RuntimeError(f"services {names} not alive after {ALIVE_TIMEOUT_S:.0f} s; "
                           f"see {self.logs}/")

    def _poll(self, launchers: list[Launcher]) -> None:
        """Poll the launchers (reap, restart) and note the pid of every process."""
        for la in launchers:
            la.poll()
            for p in la.processes:
                if p.popen is not None:
                    self._pids.setdefault(p.name, set()).add(p.popen.pid)
            bad = la.bad_input()
            if bad is not None:
                raise ServiceBadInput.of(bad.name, bad.error)

    def _check_stop(self) -> None:
        if self.stop.is_set():
            raise DemoInterrupted()

    def _supervise(self, name: str, col: Collector, launchers: list[Launcher],
                   sim: Launcher) -> dict[str, float]:
        """Poll the launchers (restarts) and print progress until hw_sim has ended.

        Returns the CPU use of each process over the run, % of one core (processes
        that restarted meanwhile are left out).
        """
        period = self.opts.progress_period_s
        next_progress = time.monotonic() + period if period > 0 else math.inf
        first_scans_by = time.monotonic() + FIRST_SCANS_TIMEOUT_S
        cpu0 = _cpu_sample(launchers)
        while True:
            self._check_stop()
            self._poll(launchers)
            if not sim.running():
                return _cpu_pct(cpu0, _cpu_sample(launchers))
            now = time.monotonic()
            if first_scans_by and now >= first_scans_by:
                if col.counts()["scan"] == 0:
                    raise RuntimeError(no_scans_reason(col, FIRST_SCANS_TIMEOUT_S))
                first_scans_by = 0.0
            if now >= next_progress:
                next_progress = now + period
                self.say(progress_line(name, col))
            time.sleep(0.05)



def no_scans_reason(col: Collector, waited_s: float) -> str:
    """One line on why no scan came: the gateway's own reason (its health names the drop
    reason and count, e.g. ``gateway dropped 375 laser telegrams: beam_count (...)``)
    when it gave one, else what its health counts show."""
    h = col.health.get("gateway")
    if h is not None and h.last_error.startswith("gateway "):
        return h.last_error
    if h is None:
        return f"no scan after {waited_s:.0f} s of driving and no health from the gateway"
    c = h.counts
    return (f"no scan after {waited_s:.0f} s of driving: the gateway read "
            f"{c.get('laser_bytes_in', 0)} laser bytes, {c.get('laser_telegrams', 0)} telegrams"
            + (f"; last error: {h.last_error}" if h.last_error else ""))


def stamp_error_ms(err_ns: np.ndarray) -> dict[str, float]:
    """``p50``, ``p99``, ``max`` of |error| and the signed ``median`` of errors (ns in,
    ms out)."""
    e = np.asarray(err_ns, dtype=np.float64) / 1e6
    if not e.size:
        return {"p50": math.nan, "p99": math.nan, "max": math.nan, "median": math.nan}
    a = np.abs(e)
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max()), "median": float(np.median(e))}


def failure(result: dict[str, Any]) -> str:
    """One line saying why a finished demo failed ("" when it did not): the localizer
    was ``lost`` (or ``relocalizing``) for more than :data:`LOST_SHARE_MAX` of the
    localization run."""
    status = result.get("status_s") or {}
    total = sum(float(v) for v in status.values())
    lost = float(status.get("lost", 0.0)) + float(status.get("relocalizing", 0.0))
    if total <= 0.0 or lost <= LOST_SHARE_MAX * total:
        return ""
    rms = result.get("rms_pos_m")
    err = f", RMS position error {rms:.2f} m" if isinstance(rms, float) else ""
    return (f"the localization diverged: the localizer was lost for {lost:.0f} of {total:.0f} s"
            f"{err} (see the logs in {result.get('logs', 'the output folder')})")


def map_build_params() -> BuildParams:
    """Map building parameters of the mapping run: the mapper's defaults, the same as
    ``natnav map build`` and ``natnav eval`` (``services.mapper.build``; docs/demo.md
    tells what the covariance of the mean did to the live real-data run)."""
    return BuildParams()

def write_recording(path: Path, raw: list[tuple[str, bytes, int]],
                    metadata: dict[str, str]) -> None:
    """Write a run's raw messages as an MCAP recording, as ``natnav record`` does
    (:class:`services.recorder.mcapio.RecordingWriter`: raw and Foxglove channels)."""
    w = RecordingWriter(path, metadata={"source": "natnav demo", **metadata})
    try:
        for key, data, t_ns in raw:
            w.write(key, data, t_ns)
    finally:
        w.close()


def demo_score(track: Track, truth: Truth, *, latency_ns: np.ndarray, scans: int
               ) -> tuple[ScoreView, Errors]:
    """The demo's view of a run's score (its ``--json`` names, with ``latency_ms``) and
    the aligned errors."""
    s = score(RunRecord(track, truth, scans=scans))
    return s.view("demo", latency_ms=latency_percentiles_ms(latency_ns)), s.errors


def format_table(s: ScoreView, title: str = "natnav demo") -> str:
    """The end-of-run table as text (one metric per line)."""
    lat = s.extra.get("latency_ms")
    return format_summary(s.score, title, lat if isinstance(lat, dict) else None)


def save_run_data(path: Path, data: LiveRun) -> None:
    """Write the streams of a run to an NPZ file (poses, truth, landmark observations),
    for offline analysis (e.g. re-building the map with other parameters)."""
    lms = data.landmarks
    counts = np.array([len(m) for m in lms], dtype=np.int64)
    def cat(name: str, shape: tuple[int, ...]) -> np.ndarray:
        parts = [np.asarray(getattr(m, name), dtype=np.float64) for m in lms]
        return np.concatenate(parts) if parts else np.zeros((0, *shape))
    t = data.track
    np.savez_compressed(
        path, pose_stamp_ns=t.stamp_ns, pose=t.pose, pose_cov=t.cov, pose_status=t.status,
        pose_updated=t.updated, pose_nis=t.nis, pose_matched=t.matched,
        truth_stamp_ns=data.truth.stamp_ns, truth_xy_m=data.truth.xy_m,
        truth_phi_rad=data.truth.phi_rad, truth_seq=data.truth_seq,
        lm_stamp_ns=np.array([m.header.stamp_ns for m in lms], dtype=np.int64),
        lm_scan_rx_ns=np.array([m.scan_rx_stamp_ns for m in lms], dtype=np.int64),
        lm_count=counts, lm_range_m=cat("range_m", ()), lm_bearing_rad=cat("bearing_rad", ()),
        lm_kind=cat("kind", ()), lm_cov_xy=cat("cov_xy", (2, 2)),
        latency_ns=data.latency_ns)


def _cpu_sample(launchers: list[Launcher]) -> dict[str, tuple[int, float, float]]:
    """name -> (pid, CPU seconds, monotonic time) of every running process."""
    out = {}
    for la in launchers:
        for p in la.processes:
            pid = p.pid
            if pid is not None:
                c = stack.cpu_seconds(pid)
                if c is not None:
                    out[p.name] = (pid, c, time.monotonic())
    return out


def _cpu_pct(a: dict[str, tuple[int, float, float]],
             b: dict[str, tuple[int, float, float]]) -> dict[str, float]:
    """CPU % of one core between two samples, for processes in both with the same pid."""
    out = {}
    for name, (pid, c0, t0) in a.items():
        if name in b and b[name][0] == pid and b[name][2] > t0:
            out[name] = round(100.0 * (b[name][1] - c0) / (b[name][2] - t0), 1)
    return out


#: Services that read ``vehicle_profile`` (the demo gives them the run's vehicle).
_VEHICLE_SERVICES = ("gateway", "extractor", "localizer")


def _service_extra(o: DemoOptions, vehicle_profile: str) -> dict[str, dict[str, Any]]:
    """service -> config overrides: the run's ``vehicle_profile``, the gateway's clock and
    serial baud for the run, then ``--set`` items, then ``--localizer-set``.

    A scaled clock makes the gateway stamp on the devices' (simulated) time; a laser
    faster than 5 Hz is on a 500 kbaud line (a 361-value telegram takes 190 ms at the
    default 38,400 baud), hw_sim and the gateway alike.
    """
    out: dict[str, dict[str, Any]] = {name: {"vehicle_profile": vehicle_profile}
                                      for name in _VEHICLE_SERVICES}
    out["gateway"]["laser.baud"] = run_laser_baud(o)
    if o.clock != "realtime":
        out["gateway"]["time_base"] = "device"
    for name, v in o.service_sets.items():
        out.setdefault(name, {}).update(v)
    if o.localizer_set:
        out.setdefault("localizer", {}).update(o.localizer_set)
    return out


def laser_baud(rate_hz: float | None) -> int:
    """Serial baud of the simulated LMS at a scan rate (None: 5 Hz or less): the LMS200's
    500 kbaud above 5 Hz."""
    return stack.FAST_LASER_BAUD if rate_hz is not None and rate_hz > 5.0 else stack.LASER_BAUD


def run_laser_baud(o: DemoOptions) -> int:
    """The one serial baud of a demo run, hw_sim's and the gateway's (the gateway dates a
    serial scan by its bytes at that baud): :func:`laser_baud` of ``--laser-rate``, else
    of the scenario's own ``[laser] rate_hz`` (the lms_* scenarios run at 18.75-75 Hz)."""
    rate = o.laser_rate_hz
    if rate is None and o.dataset is None:
        rate = _scenario_laser_rate(o.scenario)
    return laser_baud(rate)


def progress_line(name: str, col: Collector) -> str:
    """``phase, sim time, pose error so far, matched landmarks`` of the run so far."""
    data = col.snapshot()
    t_sim = (float(data.truth.stamp_ns[-1] - data.truth.stamp_ns[0]) / 1e9
             if len(data.truth) > 1 else 0.0)
    n_lm = sum(len(m) for m in data.landmarks)
    parts = [f"{name:<12} sim {t_sim:5.1f} s", f"{len(data.landmarks)} scans, "
             f"{n_lm / max(len(data.landmarks), 1):4.1f} landmarks/scan"]
    if len(data.track):
        sc = score(RunRecord(data.track, data.truth, scans=len(data.landmarks)),
                   innovations_of=False).view("demo")
        last = data.track.status[-1]
        if math.isfinite(sc.rms_pos_m):
            parts.append(f"pos err rms {sc.rms_pos_m * 100:4.1f} cm peak {sc.peak_pos_m * 100:4.1f}"
                         f" cm, heading peak {sc.peak_heading_deg:4.2f} deg")
        parts.append(f"matched {sc.matched_per_scan:4.2f}/scan")
        parts.append(f"status {last}")
    return " | ".join(parts)


def _num(v: Any) -> str:
    return f"{v:.2f}" if isinstance(v, float) and math.isfinite(v) else "n/a"


def _cm(v: Any) -> str:
    return f"{v * 100:.1f} cm" if isinstance(v, float) and math.isfinite(v) else "n/a"


def _pct(v: Any) -> str:
    return f"{v * 100:.1f} %" if isinstance(v, float) and math.isfinite(v) else "n/a"


#: The paper's result (Madhavan & Durrant-Whyte 2004): peak errors under these.
PAPER_PEAK_POS_M = 0.25
PAPER_PEAK_HEADING_DEG = 2.0


def paper_verdict(peak_pos_m: float, peak_heading_deg: float) -> tuple[bool, str]:
    """``(ok, one line)``: is the scored run within the paper's figure (peak position
    error < 25 cm and peak heading error < 2 deg)? A run that could not be scored
    (NaN) is not."""
    pos = f"peak position error {_cm(peak_pos_m)}"
    head = (f"peak heading error {peak_heading_deg:.2f} deg" if math.isfinite(peak_heading_deg)
            else "peak heading error n/a")
    if not (math.isfinite(peak_pos_m) and math.isfinite(peak_heading_deg)):
        return False, f"FAILED: the localization run could not be scored ({pos}, {head})"
    bad = []
    if peak_pos_m >= PAPER_PEAK_POS_M:
        bad.append(f"{pos} >= {PAPER_PEAK_POS_M * 100:.0f} cm")
    if peak_heading_deg >= PAPER_PEAK_HEADING_DEG:
        bad.append(f"{head} >= {PAPER_PEAK_HEADING_DEG:g} deg")
    if bad:
        return False, f"FAILED: worse than the paper's figure: {'; '.join(bad)}"
    return True, (f"ok: within the paper's figure ({pos} < {PAPER_PEAK_POS_M * 100:.0f} cm, "
                  f"{head} < {PAPER_PEAK_HEADING_DEG:g} deg)")


def targets_met(s: ScoreView) -> dict[str, bool]:
    """The issue's targets on the default scenario, each True when reached."""
    def ok(v: float, fn: Callable[[float], bool]) -> bool:
        return bool(math.isfinite(v) and fn(v))
    return {
        "peak_pos_le_15cm": ok(s.peak_pos_m, lambda v: v <= 0.15),
        "rms_pos_le_7cm": ok(s.rms_pos_m, lambda v: v <= 0.07),
        "peak_heading_le_1deg": ok(s.peak_heading_deg, lambda v: v <= 1.0),
        "within_2sigma_ge_95pct": ok(s.within_2sigma, lambda v: v >= 0.95),
    }


def _scenario_seed(scenario: str | None) -> int:
    from hw_sim.scenario import load_scenario

    return int(load_scenario(scenario).seed)


def _scenario_laser_rate(scenario: str | None) -> float:
    """The scan rate the scenario's ``[laser]`` sets, Hz."""
    from hw_sim.scenario import load_scenario

    return float(load_scenario(scenario).laser.rate_hz)


def _describe_source(s: stack.SimOptions) -> str:
    if s.dataset is not None:
        return f"ACFR run {s.run} from {s.dataset}"
    return f"scenario {s.scenario or 'paper_trial'}" + (f" seed {s.seed}" if s.seed is not None else "")


def _sim_summary(log_path: Path) -> dict[str, Any]:
    text = log_path.read_text(errors="replace") if log_path.is_file() else ""
    for line in reversed(text.splitlines()):
        if line.startswith("hw_sim: done "):
            try:
                out: dict[str, Any] = json.loads(line[len("hw_sim: done "):])
                return out
            except json.JSONDecodeError:
                break
    return {}


def gps_on_odometry_clock(truth: Truth, profile: VehicleProfile) -> Truth:
    """RTK GPS truth received live (stamped as its fixes) on the odometry's clock: the
    profile's ``[gps] time_offset_s`` (``protocol.vehicle.GpsConfig``), as
    :func:`navdata.acfr.as_profile` puts it offline."""
    g = profile.gps.time_offset_ns
    return truth if not g else replace(truth, stamp_ns=truth.stamp_ns + g)


def _dataset_start_pose(folder: Path, run: int,
                        profile: VehicleProfile | None = None) -> tuple[float, float, float]:
    """Start pose of a logged run from its RTK GPS (as in the paper)."""
    from navdata.acfr import load_profiled_run
    from services.mapper.survey import reference_poses

    prof = profile or load_profile(DEFAULT_PROFILE)
    r = load_profiled_run(folder, run, prof)
    t0 = int(min(r.ute.stamp_ns[0], r.gps.stamp_ns[0]))
    p = reference_poses(r, prof.geometry, np.array([max(t0, int(r.gps.stamp_ns[0]))]))[0]
    return (float(p[0]), float(p[1]), float(p[2]))


def _dataset_reference(folder: Path, run: int, data: LiveRun,
                       profile: VehicleProfile | None = None) -> Truth:
    """GPS + odometry reference poses of a logged run at the stamps of its landmark
    messages (host clock), as a Truth. The host-to-log clock offset comes from the
    truth messages: message k (``header.seq``) is fix k of the log (both on the
    odometry's clock: the profile's GPS time offset)."""
    from navdata.acfr import load_profiled_run
    from services.mapper.survey import reference_poses

    prof = profile or load_profile(DEFAULT_PROFILE)
    r = load_profiled_run(folder, run, prof)
    k = np.asarray(data.truth_seq, dtype=np.int64)
    ok = (k >= 0) & (k < len(r.gps.stamp_ns))
    if not ok.any() or not data.landmarks:
        return data.truth
    truth = gps_on_odometry_clock(data.truth, prof)
    offset = int(np.median(truth.stamp_ns[ok] - r.gps.stamp_ns[k[ok]]))
    stamps = np.array(sorted({m.header.stamp_ns for m in data.landmarks}), dtype=np.int64)
    pose = reference_poses(r, prof.geometry, stamps - offset)
    return Truth(stamps, pose[:, :2].copy(), pose[:, 2].copy(), np.zeros(len(stamps)))


def _dataset_truth_heading(folder: Path, run: int, truth: Truth, seq: np.ndarray,
                           profile: VehicleProfile | None = None) -> Truth:
    """Fill the truth heading from the dataset's slip-corrected GPS track heading.

    The truth messages are the run's GPS fixes, numbered from 0 by hw_sim (``seq``):
    message k carries fix k, whose heading is the track heading at that fix (NaN where
    the vehicle is too slow for a track heading).
    """
    from navdata.acfr import load_profiled_run
    from navdata.groundtruth import track_heading

    prof = profile or load_profile(DEFAULT_PROFILE)
    _, hdg, valid = track_heading(load_profiled_run(folder, run, prof), prof.geometry)
    phi = np.full(len(truth), np.nan)
    k = np.asarray(seq, dtype=np.int64)
    ok = (k >= 0) & (k < len(hdg))
    good = np.zeros(len(truth), dtype=bool)
    good[ok] = valid[k[ok]]
    phi[good] = hdg[k[good]]
    return replace(truth, phi_rad=phi)


class _Prefixed:
    """A text stream wrapper giving the launchers' lines the demo's time prefix."""

    def __init__(self, out: IO[str], elapsed: Callable[[], float]) -> None:
        self._out = out
        self._elapsed = elapsed

    def write(self, text: str) -> int:
        for line in text.splitlines():
            self._out.write(f"[{self._elapsed():6.1f} s]   {line}\n")
        return len(text)

    def flush(self) -> None:
        self._out.flush()
