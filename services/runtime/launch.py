"""``natnav launch PROFILE``: run the services of a deploy profile as OS processes.

Each service runs as its own process in its own process group. When the profile has
``router = true`` the launcher first starts ``natnav router --listen <endpoint>`` and
waits until it accepts connections; every service gets ``NATNAV_CONNECT=<endpoint>``,
``NATNAV_VEHICLE_ID``, ``NATNAV_ZENOH_CONFIG`` and ``NATNAV_NAME=<service name>``.

A service that dies is restarted according to its policy with exponential backoff
(``backoff_initial_s`` doubling up to ``backoff_max_s``; a run longer than
``backoff_reset_s`` resets it), and the launcher says so on stderr with the exit code
or signal. A service that exits with status 2 (:data:`EXIT_BAD_INPUT`: a bad config,
file or endpoint, which a restart cannot mend) is never restarted: the launcher
prints its one line (``natnav SVC: what is wrong (where)``), stops every service and
exits 2 itself. Ctrl-C / SIGTERM stops everything: SIGINT to each service, SIGTERM after
``stop_timeout_s``, SIGKILL after :data:`KILL_AFTER_S` more (the router last); a second
Ctrl-C kills at once.

:class:`Launcher` is the reusable core (``start()`` / ``poll()`` / ``stop()``, or
``run()``), e.g. for ``natnav demo``.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from types import TracebackType
from typing import IO, Any

from protocol.paths import INSTALL_ROOT, checkout_root
from services.runtime.command import EXIT_BAD_INPUT, entry_point
from services.runtime.config import ArgumentParser, parse_value
from services.runtime.params import format_value
from services.runtime.profile import (
    ROUTER_NAME,
    Profile,
    ProfileError,
    ServiceSpec,
    load_profile,
)
from services.runtime.shutdown import shutdown_signals, signal_name

#: After SIGTERM, wait this long before SIGKILL, s.
KILL_AFTER_S = 2.0
#: Longest wait for the launched router to accept connections, s.
ROUTER_READY_TIMEOUT_S = 10.0
#: ``run(show_health=True)``: longest wait for every service to be alive, s.
ALIVE_TIMEOUT_S = 30.0
#: Main-loop poll period, s.
POLL_S = 0.05
#: How much of the end of a service's output is searched for its one-line error, bytes.
TAIL_BYTES = 16384


#: prctl option: signal the child when its parent thread dies (linux/prctl.h).
_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:
    """In the child before exec: get SIGTERM when the launcher dies (Linux only)."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM))


def describe_exit(returncode: int) -> str:
    """``exited with code 3`` or ``killed by signal 9 (SIGKILL)``."""
    if returncode < 0:
        return f"killed by signal {-returncode} ({signal_name(-returncode)})"
    return f"exited with code {returncode}"


def error_line(output: bytes) -> str:
    """The last ``natnav CMD: ...`` line of a service's output ("" when there is none):
    the one line a command prints when it stops on bad input."""
    for raw in reversed(output.splitlines()):
        line = raw.decode("utf-8", "replace").strip()
        if line.startswith("natnav "):
            return line
    return ""


class _Tail:
    """Copies a child's stderr pipe to ``sink`` line by line, keeping the last lines."""

    def __init__(self, pipe: IO[bytes], sink: IO[str]) -> None:
        self.data = b""
        self._pipe = pipe
        self._sink = sink
        self._thread = threading.Thread(target=self._pump, daemon=True, name="launch-tail")
        self._thread.start()

    def _pump(self) -> None:
        for line in iter(self._pipe.readline, b""):
            self.data = (self.data + line)[-TAIL_BYTES:]
            with contextlib.suppress(OSError, ValueError):
                self._sink.write(line.decode("utf-8", "replace"))
                self._sink.flush()
        self._pipe.close()

    def join(self, timeout_s: float = 1.0) -> bytes:
        self._thread.join(timeout_s)
        return self.data


def _tcp_address(endpoint: str) -> tuple[str, int] | None:
    """``("127.0.0.1", 7447)`` for ``tcp/127.0.0.1:7447`` (None if not tcp)."""
    proto, _, rest = endpoint.partition("/")
    if proto != "tcp":
        return None
    host, _, port = rest.split("#")[0].rpartition(":")
    host = host.strip("[]")
    if not host or not port.isdigit():
        return None
    return (host, int(port))


def wait_tcp_ready(endpoint: str, timeout_s: float, alive: Any = None) -> bool:
    """Wait until ``endpoint`` (tcp) accepts a connection; False on timeout or if
    ``alive()`` turns False. Non-tcp endpoints: True after a short pause."""
    addr = _tcp_address(endpoint)
    if addr is None:
        time.sleep(0.5)
        return True
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if alive is not None and not alive():
            return False
        try:
            with socket.create_connection(addr, timeout=0.2):
                return True
        except OSError:
            time.sleep(0.05)
    return False


@dataclass
class ServiceStatus:
    """Process state of one service, as shown by the launcher.

    Attributes:
        name: service name. state: ``running``, ``backoff``, ``stopped``, ``failed``
        (exited and not restarted) or ``pending``. pid: current pid or None.
        restarts: restarts so far. uptime_s: time since the current start, s.
        last_exit: description of the last exit, "" if none.
    """

    name: str
    state: str
    pid: int | None
    restarts: int
    uptime_s: float
    last_exit: str


class ServiceProcess:
    """One supervised service: its argv, environment, process and restart state."""

    def __init__(self, spec: ServiceSpec, argv: list[str], env: dict[str, str],
                 log: IO[bytes] | None, die_with_parent: bool = False) -> None:
        self.spec = spec
        self.die_with_parent = die_with_parent
        self.argv = argv
        self.env = env
        self.log = log
        self.popen: subprocess.Popen[bytes] | None = None
        self.state = "pending"
        self.restarts = 0
        self.failures = 0
        self.started_at = 0.0
        self.next_start = 0.0
        self.last_exit = ""
        self.last_returncode: int | None = None
        #: the service's own line when it stopped on bad input (exit status 2), else "".
        self.error = ""
        self._log_start = 0
        self._tail: _Tail | None = None

    @property
    def name(self) -> str:
        """Service name."""
        return self.spec.name

    @property
    def pid(self) -> int | None:
        """Pid of the running process, or None."""
        return self.popen.pid if self.popen is not None and self.state == "running" else None

    def spawn(self, now: float) -> None:
        """Start the process (own process group)."""
        out = self.log if self.log is not None else None
        if out is not None:
            out.flush()
            self._log_start = out.tell()
        self.popen = subprocess.Popen(
            self.argv, env=self.env, stdin=subprocess.DEVNULL, stdout=out,
            stderr=subprocess.STDOUT if out is not None else subprocess.PIPE, process_group=0,
            preexec_fn=_die_with_parent if self.die_with_parent else None,
        )
        self._tail = None
        if out is None and self.popen.stderr is not None:  # shown as before, tail kept
            self._tail = _Tail(self.popen.stderr, sys.stderr)
        self.state = "running"
        self.started_at = now

    def output_tail(self) -> bytes:
        """The end of what the last run wrote (log file or stderr), after it exited."""
        if self._tail is not None:
            return self._tail.join()
        if self.log is None or self.log.closed:
            return b""
        self.log.flush()
        try:
            with open(self.log.name, "rb") as f:
                f.seek(max(self._log_start, f.seek(0, os.SEEK_END) - TAIL_BYTES))
                return f.read()
        except OSError:
            return b""

    def signal(self, signum: int) -> None:
        """Send ``signum`` to the process group of the running process."""
        if self.popen is None or self.popen.returncode is not None:
            return
        try:
            os.killpg(self.popen.pid, signum)
        except ProcessLookupError:
            pass
        except PermissionError:
            self.popen.send_signal(signum)

    def status(self, now: float) -> ServiceStatus:
        """Current :class:`ServiceStatus`."""
        up = now - self.started_at if self.state == "running" else 0.0
        return ServiceStatus(self.name, self.state, self.pid, self.restarts, up, self.last_exit)


class Launcher:
    """Supervisor of the services of one profile.

    Args:
        profile: the parsed profile.
        endpoint: hub endpoint (default: the profile's); the router listens on it and
            services connect to it.
        vehicle_id: vehicle id (default: the profile's).
        log_dir: write each service's stdout+stderr to ``<log_dir>/<name>.log``
            (default: inherit the launcher's).
        out: stream for status and event lines (default ``sys.stderr``).
        extra_env: extra environment for every child.
        python: Python interpreter used for natnav subcommands.
        die_with_parent: children get SIGTERM if the launcher dies without stopping
            them (Linux ``PR_SET_PDEATHSIG``). Note it fires when the *thread* that
            started them exits, so only use it when that thread lives as long as the
            launcher (the CLI does).
    """

    def __init__(
        self,
        profile: Profile,
        *,
        endpoint: str | None = None,
        vehicle_id: str | None = None,
        log_dir: str | Path | None = None,
        out: IO[str] | None = None,
        extra_env: Mapping[str, str] | None = None,
        python: str = sys.executable,
        die_with_parent: bool = False,
    ) -> None:
        self.profile = profile
        self.die_with_parent = die_with_parent
        self.endpoint = endpoint or profile.endpoint
        self.vehicle_id = vehicle_id or profile.vehicle_id
        self.log_dir = Path(log_dir) if log_dir is not None else None
        self.out = out if out is not None else sys.stderr
        self.python = python
        self._extra_env = dict(extra_env or {})
        self._t0 = time.monotonic()
        self._hurry = threading.Event()
        self._logs: list[IO[bytes]] = []
        self.processes: list[ServiceProcess] = []
        specs = list(profile.services)
        if profile.router:
            specs.insert(0, ServiceSpec(
                name=ROUTER_NAME, argv=("router", "--listen", self.endpoint,
                                        "--vehicle-id", self.vehicle_id),
                restart="always", backoff_initial_s=0.2, backoff_max_s=2.0,
            ))
        for spec in specs:
            self.processes.append(self._make_process(spec))
        self._started = False
        self._stopped = False

    # ---------------------------------------------------------------- building
    def _fill(self, item: str, spec: ServiceSpec) -> str:
        for token, value in (("{python}", self.python), ("{endpoint}", self.endpoint),
                             ("{vehicle_id}", self.vehicle_id), ("{name}", spec.name),
                             ("{repo}", str(INSTALL_ROOT))):
            item = item.replace(token, value)
        return item

    def argv_for(self, spec: ServiceSpec) -> list[str]:
        """The full argv of ``spec`` (placeholders filled, ``--set`` appended)."""
        argv = [self._fill(a, spec) for a in spec.argv]
        if spec.natnav:
            argv = [self.python, "-m", "services.cli", *argv]
        for key, value in spec.overrides.items():
            argv += ["--set", f"{key}={format_value(value)}"]
        return argv

    def env_for(self, spec: ServiceSpec) -> dict[str, str]:
        """Environment of ``spec``'s process."""
        env = dict(os.environ)
        env.update(
            NATNAV_VEHICLE_ID=self.vehicle_id,
            NATNAV_NAME=spec.name,
            PYTHONUNBUFFERED="1",
        )
        checkout = checkout_root()  # a checkout runs without an install; a wheel is on sys.path
        paths = [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]
        if checkout is not None and str(checkout) not in paths:
            env["PYTHONPATH"] = os.pathsep.join([str(checkout), *paths])
        if spec.name == ROUTER_NAME and self.profile.router:
            env.pop("NATNAV_CONNECT", None)
            env.pop("NATNAV_ZENOH_CONFIG", None)
        else:
            env["NATNAV_ZENOH_CONFIG"] = self.profile.zenoh_config
            if self.profile.router or self.endpoint:
                env["NATNAV_CONNECT"] = self.endpoint
        if self.profile.ros2:
            env["NATNAV_ROS2"] = "true"  # docs/ros2.md
        env.update(self._extra_env)
        env.update(spec.env)
        return env

    def _make_process(self, spec: ServiceSpec) -> ServiceProcess:
        log: IO[bytes] | None = None
        if self.log_dir is not None:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            log = open(self.log_dir / f"{spec.name}.log", "ab")  # noqa: SIM115 - closed in stop()
            self._logs.append(log)
        return ServiceProcess(spec, self.argv_for(spec), self.env_for(spec), log,
                              die_with_parent=self.die_with_parent)

    # ---------------------------------------------------------------- lifecycle
    def __enter__(self) -> Launcher:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    def say(self, text: str) -> None:
        """Write one line to the launcher's output stream."""
        self.out.write(f"launch: {text}\n")
        self.out.flush()

    def process(self, name: str) -> ServiceProcess:
        """The supervised process ``name``."""
        for p in self.processes:
            if p.name == name:
                return p
        raise KeyError(f"no service {name!r}; have {[p.name for p in self.processes]}")

    def start(self) -> None:
        """Start the router (if any, and wait until it accepts connections), then the rest.

        Raises:
            RuntimeError: the router did not come up within ROUTER_READY_TIMEOUT_S.
        """
        if self._started:
            return
        self._started = True
        self._t0 = time.monotonic()
        for p in self.processes:
            p.spawn(time.monotonic())
            self.say(f"started {p.name} (pid {p.pid}): {' '.join(p.argv[3:] if p.spec.natnav else p.argv)}")
            if p.name == ROUTER_NAME and self.profile.router:
                popen = p.popen
                ready = wait_tcp_ready(self.endpoint, ROUTER_READY_TIMEOUT_S,
                                       alive=lambda popen=popen: popen is not None and popen.poll() is None)
                if not ready:
                    self.stop()
                    raise RuntimeError(f"router on {self.endpoint} did not come up")

    def poll(self) -> list[str]:
        """Reap exited services and (re)start those whose backoff expired.

        Returns the event lines (also written to the output stream).
        """
        events: list[str] = []
        now = time.monotonic()
        for p in self.processes:
            if p.state == "running" and p.popen is not None and p.popen.poll() is not None:
                rc = p.popen.returncode
                p.last_returncode = rc
                p.last_exit = describe_exit(rc)
                ran_s = now - p.started_at
                if ran_s >= p.spec.backoff_reset_s:
                    p.failures = 0
                restart = p.spec.restart == "always" or (p.spec.restart == "on-failure" and rc != 0)
                what = f"{p.name} (pid {p.popen.pid}) {p.last_exit} after {ran_s:.1f} s"
                if rc == EXIT_BAD_INPUT:
                    p.error = error_line(p.output_tail()) or f"natnav {p.name}: {p.last_exit}"
                    p.state = "failed"
                    events.append(f"{what}: bad input, not restarted: {p.error}")
                elif restart and not self._stopped:
                    delay = min(p.spec.backoff_max_s, p.spec.backoff_initial_s * 2.0 ** p.failures)
                    p.failures += 1
                    p.state = "backoff"
                    p.next_start = now + delay
                    events.append(f"{what}; restart #{p.restarts + 1} in {delay:.2f} s")
                else:
                    p.state = "stopped" if rc == 0 else "failed"
                    events.append(f"{what}; not restarted (restart = {p.spec.restart!r})")
            elif p.state == "backoff" and now >= p.next_start and not self._stopped:
                p.restarts += 1
                p.spawn(now)
                events.append(f"restarted {p.name} (pid {p.pid}), restart #{p.restarts}")
        for e in events:
            self.say(e)
        return events

    def status(self) -> list[ServiceStatus]:
        """State of every service."""
        now = time.monotonic()
        return [p.status(now) for p in self.processes]

    def status_line(self) -> str:
        """One compact line: uptime and ``name state pid (restarts)`` per service."""
        parts = []
        for s in self.status():
            extra = f" pid {s.pid}" if s.pid is not None else ""
            extra += f" ({s.restarts} restarts)" if s.restarts else ""
            parts.append(f"{s.name} {s.state}{extra}")
        return f"up {time.monotonic() - self._t0:.0f} s | " + " | ".join(parts)

    def wait_alive(self, names: Sequence[str] | None = None, timeout_s: float = 20.0,
                   cancel: threading.Event | None = None) -> bool:
        """Supervise (``poll``) until every service in ``names`` (default: all) holds a
        liveliness token on the hub endpoint, or ``timeout_s`` passes. Needs a router
        profile (it connects to the hub in client mode). Returns True when all are alive;
        False on timeout or when ``cancel`` is set.
        """
        from services.runtime.session import open_session
        from services.runtime.status import collect

        wanted = set(names if names is not None else (p.name for p in self.processes))
        deadline = time.monotonic() + timeout_s
        with open_session("client", connect=[self.endpoint]) as session:
            while time.monotonic() < deadline and not (cancel is not None and cancel.is_set()):
                self.poll()
                if self.bad_input() is not None:
                    return False
                alive = {v.service for v in collect(session, self.vehicle_id, 0.2) if v.alive}
                if wanted <= alive:
                    return True
                time.sleep(0.1)
        return False

    def health_table(self, wait_s: float = 0.5) -> str:
        """The ``natnav status`` table of this stack (connects to the hub as a client)."""
        from services.runtime.session import open_session
        from services.runtime.status import collect, format_table

        with open_session("client", connect=[self.endpoint]) as session:
            views = collect(session, self.vehicle_id, wait_s)
        return format_table(views)

    def bad_input(self) -> ServiceProcess | None:
        """The first service that stopped on bad input (exit status 2), or None."""
        return next((p for p in self.processes if p.error), None)

    def running(self) -> bool:
        """True while some service is running or waiting to restart."""
        return any(p.state in ("running", "backoff") for p in self.processes)

    def hurry(self, signum: int | None = None) -> None:
        """Make a stop in progress skip its waits and SIGKILL what is left."""
        self._hurry.set()

    def stop(self, timeout_s: float | None = None,
             first: signal.Signals = signal.SIGINT) -> dict[str, int | None]:
        """Stop every service (router last): ``first`` (SIGINT), then SIGTERM, then SIGKILL.

        Args:
            timeout_s: first signal -> SIGTERM delay, s (default: each service's
                ``stop_timeout_s``).
            first: the first signal. Every natnav service stops the same way on SIGINT
                and SIGTERM once running; SIGTERM also ends a service still importing
                silently, where SIGINT would print a KeyboardInterrupt traceback (the
                stop after another service's bad input comes that early).

        Returns:
            service name -> last return code (None if it never ran).
        """
        if not self._stopped:
            self._stopped = True
            services = [p for p in self.processes if not (p.name == ROUTER_NAME and self.profile.router)]
            routers = [p for p in self.processes if p not in services]
            for group in (services, routers):
                self._stop_group(group, timeout_s, first)
            for log in self._logs:
                log.close()
        return {p.name: p.last_returncode for p in self.processes}

    def _stop_group(self, group: list[ServiceProcess], timeout_s: float | None,
                    first: signal.Signals = signal.SIGINT) -> None:
        for p in group:
            if p.state == "backoff":
                p.state = "stopped"
        live = [p for p in group if p.state == "running" and p.popen is not None]
        grace = max((timeout_s if timeout_s is not None else p.spec.stop_timeout_s) for p in live) if live else 0.0
        for signum, wait_s in ((first, grace), (signal.SIGTERM, KILL_AFTER_S),
                               (signal.SIGKILL, 5.0)):
            live = [p for p in live if p.popen is not None and p.popen.poll() is None]
            if not live:
                break
            if signum != first:
                self.say(f"{signal_name(signum)} to {', '.join(p.name for p in live)}")
            for p in live:
                p.signal(signum)
            deadline = time.monotonic() + wait_s
            while time.monotonic() < deadline and any(p.popen is not None and p.popen.poll() is None for p in live):
                if self._hurry.is_set() and signum != signal.SIGKILL:
                    break
                time.sleep(0.02)
        for p in group:
            if p.popen is not None and p.state == "running":
                try:
                    rc = p.popen.wait(timeout=5.0)
                except subprocess.TimeoutExpired:
                    self.say(f"{p.name} (pid {p.popen.pid}) did not die")
                    continue
                p.last_returncode = rc
                p.last_exit = describe_exit(rc)
                p.state = "stopped"

    def run(self, duration_s: float | None = None, status_period_s: float = 10.0,
            show_health: bool = False) -> int:
        """Start, supervise until SIGINT/SIGTERM or ``duration_s``, stop. Returns the exit code.

        ``show_health``: once every service is alive, print the status table (liveliness
        and health of each service) on stdout. Exit code 0, or 1 when a service ended
        ``failed`` (or, with ``show_health``, did not come up within ALIVE_TIMEOUT_S), or
        2 when a service stopped on bad input: then everything is stopped at once and
        that service's line is the launcher's last line.
        """
        stop = threading.Event()
        not_up = False
        with shutdown_signals(lambda s: stop.set(), on_second=self.hurry):
            self.start()
            self.say(self.status_line())
            if show_health:
                if self.wait_alive(timeout_s=ALIVE_TIMEOUT_S, cancel=stop):
                    self.say("every service is alive")
                elif not stop.is_set() and self.bad_input() is None:
                    not_up = True
                    self.say(f"not every service came up within {ALIVE_TIMEOUT_S:.0f} s")
                if not stop.is_set() and self.bad_input() is None:
                    sys.stdout.write(self.health_table() + "\n")
                    sys.stdout.flush()
            deadline = None if duration_s is None else time.monotonic() + duration_s
            next_status = time.monotonic() + status_period_s
            while not stop.wait(POLL_S):
                if self.poll():
                    self.say(self.status_line())
                if self.bad_input() is not None:
                    break
                now = time.monotonic()
                if deadline is not None and now >= deadline:
                    break
                if status_period_s > 0 and now >= next_status:
                    next_status = now + status_period_s
                    self.say(self.status_line())
                if not self.running():
                    self.say("no service left running")
                    break
            self.say("stopping")
            codes = self.stop(first=signal.SIGTERM if self.bad_input() is not None else signal.SIGINT)
        failed = [p.name for p in self.processes if p.state == "failed"]
        self.say("stopped: " + ", ".join(f"{n} {describe_exit(c) if c is not None else 'never ran'}"
                                        for n, c in codes.items()))
        bad = self.bad_input()
        if bad is not None:
            self.out.write(bad.error + "\n")
            self.out.flush()
            return EXIT_BAD_INPUT
        return 1 if failed or not_up else 0


def apply_sets(profile: Profile, sets: Sequence[str]) -> Profile:
    """Apply ``SERVICE.KEY=VALUE`` overrides (TOML values) to a profile's services.

    Raises:
        ProfileError: malformed item or unknown service.
    """
    specs = {s.name: s for s in profile.services}
    for item in sets:
        target, sep, text = item.partition("=")
        name, dot, key = target.strip().partition(".")
        if not sep or not dot or not key:
            raise ProfileError(f"--set expects SERVICE.KEY=VALUE, got {item!r}")
        if name not in specs:
            raise ProfileError(f"--set {item!r}: no service {name!r} in profile {profile.name}")
        value = parse_value(text.strip(), None, key, "--set")
        spec = specs[name]
        specs[name] = replace(spec, overrides={**spec.overrides, key: value})
    return replace(profile, services=tuple(specs[s.name] for s in profile.services))


@entry_point("launch")
def cli(argv: list[str]) -> int:
    """Entry point of ``natnav launch``."""
    parser = ArgumentParser(
        prog="natnav launch",
        description="Start the services of a deploy profile as processes; restart them "
                    "when they die; stop them all on Ctrl-C.",
    )
    parser.add_argument("profile", help="profile path, or name in deploy/profiles/ (e.g. test)")
    parser.add_argument("--connect", "--endpoint", dest="endpoint", metavar="ENDPOINT",
                        help="hub endpoint: the router listens here, services connect here "
                             "(default: the profile's)")
    parser.add_argument("--vehicle-id", metavar="ID", help="vehicle id (default: the profile's)")
    parser.add_argument("--set", dest="sets", action="append", default=[], metavar="SVC.KEY=VALUE",
                        help="config override for one service; repeatable")
    parser.add_argument("--for-seconds", "--duration", dest="duration_s", type=float,
                        metavar="S", help="stop everything after S seconds")
    parser.add_argument("--log-dir", metavar="DIR", help="write each service's output to DIR/<name>.log")
    parser.add_argument("--show-health", action="store_true",
                        help="once every service is alive, print their liveliness and health "
                             "(the natnav status table) on stdout")
    parser.add_argument("--status-period", dest="status_period_s", type=float, default=10.0,
                        metavar="S", help="print a status line every S seconds (0: only on events)")
    args = parser.parse_args(argv)
    try:
        profile = apply_sets(load_profile(args.profile), args.sets)
    except ProfileError as exc:
        sys.stderr.write(f"natnav launch: {exc}\n")
        return 2
    launcher = Launcher(profile, endpoint=args.endpoint, vehicle_id=args.vehicle_id,
                        log_dir=args.log_dir, die_with_parent=True)
    try:
        return launcher.run(args.duration_s, status_period_s=args.status_period_s,
                            show_health=args.show_health)
    except RuntimeError as exc:
        sys.stderr.write(f"natnav launch: {exc}\n")
        launcher.stop()
        return 1
