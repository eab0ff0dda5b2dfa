"""The processes of a demo run: the hub router, hw_sim and the natnav services.

Every piece is its own OS process supervised by the runtime's
:class:`~services.runtime.launch.Launcher` (restart policy, staged SIGINT / SIGTERM /
SIGKILL stop). They all talk over Zenoh through one router on a free loopback port
(``tcp/127.0.0.1:PORT``; multicast scouting is off everywhere):

- the **router** (its own launcher, alive for the whole demo);
- **hw_sim** (``natnav sim``), one launcher per run: it serves the CAN bus (slcan on a
  pseudo-terminal, or socketcan on vcan0 when the kernel has it) and the laser (LMS
  telegrams on a serial pseudo-terminal), and publishes ground truth over Zenoh;
- the **stack** (``natnav gateway``, ``extractor``, and for the localization run
  ``mapper`` and ``localizer``), one launcher per run, started once hw_sim has said
  where its devices are.
"""

from __future__ import annotations

import json
import math
import os
import socket
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from services.runtime.launch import Launcher
from services.runtime.profile import Profile, ServiceSpec

#: Longest wait for hw_sim to build its run and open its devices, s.
SIM_READY_TIMEOUT_S = 60.0
#: How long hw_sim waits for the gateway to open the CAN channel before it drives, s.
SIM_WAIT_CLIENT_S = 30.0
#: Serial baud of the simulated LMS (hw_sim --laser-baud and gateway laser.baud), bit/s.
LASER_BAUD = 38400
#: ... for scan rates above 5 Hz (a real LMS2xx at 37.5 / 75 Hz is on RS-422).
FAST_LASER_BAUD = 500_000
#: Restart policy of the services: a killed service comes back after this delay, s.
RESTART_BACKOFF_S = 0.3


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def cpu_seconds(pid: int) -> float | None:
    """User + system CPU time of process ``pid`` so far, s (``/proc/<pid>/stat``); None
    when the process is gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2:].split()
    # fields[0] is field 3 (state): utime and stime are fields 14 and 15
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def endpoint_of(port: int) -> str:
    """``tcp/127.0.0.1:PORT``."""
    return f"tcp/127.0.0.1:{port}"


def have_vcan(iface: str = "vcan0") -> bool:
    """True when the kernel has the SocketCAN interface ``iface`` and it is up."""
    try:
        flags = int(Path(f"/sys/class/net/{iface}/flags").read_text().strip(), 16)
    except (OSError, ValueError):
        return False
    return bool(flags & 0x1)


def can_transport(choice: str = "auto") -> str:
    """``socketcan`` where vcan0 exists and is up (or when asked), else ``slcan``."""
    if choice == "auto":
        return "socketcan" if have_vcan() else "slcan"
    if choice not in ("slcan", "socketcan"):
        raise ValueError(f"CAN transport {choice!r}: expected auto, slcan or socketcan")
    return choice


def router_launcher(endpoint: str, vehicle_id: str, log_dir: Path, out: IO[str]) -> Launcher:
    """A launcher holding only the hub router on ``endpoint``."""
    profile = Profile(name="demo-router", services=(), vehicle_id=vehicle_id,
                      endpoint=endpoint, router=True, zenoh_config="client")
    return Launcher(profile, endpoint=endpoint, vehicle_id=vehicle_id, log_dir=log_dir, out=out)


@dataclass(frozen=True)
class SimOptions:
    """What hw_sim runs.

    Attributes:
        scenario: scenario file or name (None: the paper's trial); exclusive with dataset.
        dataset: ACFR-layout folder to replay; run: its run number.
        seed: noise seed override (None: the scenario's).
        duration_s: cut the run to this many seconds (None: whole run).
        clock: ``realtime`` or ``scaled:N``.
        laser_rate_hz: LMS scan rate override (5, 37.5 or 75 Hz), None: the scenario's.
        can: ``slcan`` or ``socketcan``.
        laser: ``pty`` (serial pseudo-terminal) or ``udp:PORT``.
        laser_baud: the serial baud hw_sim models on the pty, bit/s.
        truth: publish ground truth over Zenoh.
        phase: ``mapping`` or ``localization`` (the scenario's ``[world.changes]``).
        vehicle_profile: vehicle profile name or path (None: the scenario's).
        faults: a link-fault plan for hw_sim (``natnav sim --faults``; bench/faults.py).
    """

    scenario: str | None = None
    dataset: str | None = None
    run: int = 1
    seed: int | None = None
    duration_s: float | None = None
    clock: str = "realtime"
    laser_rate_hz: float | None = None
    can: str = "slcan"
    laser: str = "pty"
    laser_baud: int = LASER_BAUD
    truth: bool = True
    phase: str = "mapping"
    vehicle_profile: str | None = None
    faults: str | None = None

    def argv(self, endpoint: str) -> list[str]:
        """``natnav sim`` arguments."""
        a = ["sim", "--can", self.can, "--laser", self.laser, "--clock", self.clock,
             "--laser-baud", str(self.laser_baud),
             "--truth", "zenoh" if self.truth else "none", "--zenoh-config", "client",
             "--connect", endpoint, "--vehicle-id", "{vehicle_id}",
             *(["--wait-client", str(SIM_WAIT_CLIENT_S)] if self.can == "slcan" else [])]
        if self.dataset is not None:
            a += ["--dataset", self.dataset, "--run", str(self.run)]
        elif self.scenario is not None:
            a += ["--scenario", self.scenario]
        if self.vehicle_profile is not None:
            a += ["--vehicle-profile", self.vehicle_profile]
        if self.seed is not None:
            a += ["--seed", str(self.seed)]
        if self.duration_s is not None:
            a += ["--duration", repr(float(self.duration_s))]
        if self.laser_rate_hz is not None:
            a += ["--laser-rate", f"{self.laser_rate_hz:g}"]
        if self.dataset is None and self.phase != "mapping":
            a += ["--phase", self.phase]
        if self.faults:
            a += ["--faults", self.faults]
        return a


@dataclass
class SimDevices:
    """Where hw_sim serves its devices (from its ``ready`` line).

    Attributes:
        can_interface: ``slcan`` or ``socketcan``; can_channel: pty path or iface.
        laser_transport: ``serial`` or ``udp``.
        laser_port: serial pty path (serial). laser_udp_port: UDP port (udp).
        info: the other ``hw_sim:`` lines (source, clock).
    """

    can_interface: str
    can_channel: str
    laser_transport: str = "serial"
    laser_port: str = ""
    laser_udp_port: int = 0
    info: list[str] = field(default_factory=list)


def sim_launcher(opts: SimOptions, endpoint: str, vehicle_id: str, log_dir: Path,
                 out: IO[str], name: str) -> Launcher:
    """A launcher running hw_sim once (never restarted), output to ``log_dir/<name>.log``."""
    spec = ServiceSpec(name=name, argv=tuple(opts.argv(endpoint)), restart="never",
                       stop_timeout_s=3.0)
    profile = Profile(name=f"demo-{name}", services=(spec,), vehicle_id=vehicle_id,
                      endpoint=endpoint, router=False, zenoh_config="client")
    return Launcher(profile, endpoint=endpoint, vehicle_id=vehicle_id, log_dir=log_dir, out=out)


def wait_sim_ready(launcher: Launcher, log_path: Path,
                   timeout_s: float = SIM_READY_TIMEOUT_S,
                   stop: threading.Event | None = None) -> SimDevices:
    """Wait for hw_sim's ``hw_sim: ready {json}`` line in its log and parse it.

    Raises:
        RuntimeError: hw_sim exited, did not get ready in time (with its log tail), or
            ``stop`` was set.
    """
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if stop is not None and stop.is_set():
            raise RuntimeError("stopped while waiting for hw_sim")
        launcher.poll()
        text = log_path.read_text(errors="replace") if log_path.is_file() else ""
        for line in text.splitlines():
            if line.startswith("hw_sim: ready "):
                ready = json.loads(line[len("hw_sim: ready "):])
                can_kind, _, can_where = str(ready.get("can", "")).partition(" ")
                laser_kind, _, laser_where = str(ready.get("laser", "")).partition(" ")
                if can_kind not in ("slcan", "socketcan") or laser_kind not in ("serial", "udp"):
                    raise RuntimeError(f"hw_sim serves can={ready.get('can')!r} "
                                       f"laser={ready.get('laser')!r}; the demo needs slcan or "
                                       f"socketcan, and a serial pty or UDP")
                info = [ln for ln in text.splitlines() if ln.startswith("hw_sim: source")]
                udp = int(laser_where.rpartition(":")[2]) if laser_kind == "udp" else 0
                return SimDevices(can_kind, can_where, laser_kind,
                                  laser_where if laser_kind == "serial" else "", udp, info)
        if not launcher.running():
            raise RuntimeError(f"hw_sim exited before it was ready:\n{_tail(text)}")
        time.sleep(0.05)
    raise RuntimeError(f"hw_sim not ready after {timeout_s:.0f} s:\n{_tail(log_path)}")


def _tail(text_or_path: str | Path, lines: int = 15) -> str:
    if isinstance(text_or_path, Path):
        text_or_path = text_or_path.read_text(errors="replace") if text_or_path.is_file() else ""
    return "\n".join(text_or_path.splitlines()[-lines:])


@dataclass(frozen=True)
class StackOptions:
    """Settings of the natnav services of one run.

    Attributes:
        devices: hw_sim's devices (the gateway opens them).
        map_path: SQLite map for the map service (None: mapping run, no localizer).
        initial_pose: ``(x_m, y_m, phi_rad)`` of the laser point at the start.
        initial_std: ``(x_m, y_m, phi_deg)`` 1-sigma of the initial pose (known: the
            run starts there).
        checkpoint_path: the localizer's checkpoint file (None: none); a restarted
            localizer resumes from it.
        health_period_s: health publication period of every service, s.
        extra: service name -> extra ``key = value`` overrides.
    """

    devices: SimDevices
    map_path: Path | None = None
    initial_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
    initial_std: tuple[float, float, float] = (0.1, 0.1, 2.0)
    checkpoint_path: Path | None = None
    health_period_s: float = 0.5
    extra: dict[str, dict[str, Any]] = field(default_factory=dict)


def _service(name: str, command: Sequence[str], overrides: dict[str, Any]) -> ServiceSpec:
    return ServiceSpec(name=name, argv=tuple(command), overrides=overrides, restart="on-failure",
                       backoff_initial_s=RESTART_BACKOFF_S, backoff_max_s=2.0,
                       backoff_reset_s=5.0, stop_timeout_s=3.0)


def stack_services(opts: StackOptions) -> list[ServiceSpec]:
    """The services of one run (gateway and extractor; map service and localizer when
    a map is given)."""
    d = opts.devices
    common = {"health_period_s": opts.health_period_s}
    laser: dict[str, Any] = ({"laser.transport": "serial", "laser.port": d.laser_port}
                             if d.laser_transport == "serial" else
                             {"laser.transport": "udp", "laser.udp_host": "127.0.0.1",
                              "laser.udp_port": d.laser_udp_port})
    gw = {**common, "can.interface": d.can_interface, "can.channel": d.can_channel, **laser,
          "reconnect.initial_s": 0.05, "reconnect.max_s": 0.5,
          **opts.extra.get("gateway", {})}
    specs = [_service("gateway", ["gateway"], gw),
             _service("extractor", ["extractor"], {**common, **opts.extra.get("extractor", {})})]
    if opts.map_path is not None:
        specs.append(_service("mapper", ["mapper"], {
            **common, "map_path": str(opts.map_path), **opts.extra.get("mapper", {})}))
        x, y, phi = opts.initial_pose
        sx, sy, sphi_deg = opts.initial_std
        specs.append(_service("localizer", ["localizer"], {
            **common,  # every other key: the deployed filter's default
            "initial_pose": [float(x), float(y), math.degrees(phi)],  # m, m, deg
            "initial_std": [float(sx), float(sy), float(sphi_deg)],
            "initial_pose_known": True,
            **({"checkpoint_path": str(opts.checkpoint_path)} if opts.checkpoint_path else {}),
            **opts.extra.get("localizer", {})}))
    return specs


def services_launcher(specs: Sequence[ServiceSpec], label: str, endpoint: str, vehicle_id: str,
                      log_dir: Path, out: IO[str]) -> Launcher:
    """A launcher of ``specs``, each a client of the hub router on ``endpoint``."""
    profile = Profile(name=f"demo-{label}", services=tuple(specs), vehicle_id=vehicle_id,
                      endpoint=endpoint, router=False, zenoh_config="client")
    return Launcher(profile, endpoint=endpoint, vehicle_id=vehicle_id, log_dir=log_dir, out=out,
                    extra_env={"NATNAV_CONFIG": ""})  # no config file of the user's shell
