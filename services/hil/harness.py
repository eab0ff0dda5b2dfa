"""Boot a throw-away QEMU guest (software CPU) with real SocketCAN vcan and run a command.

The host kernel here has no CAN; the installed Debian kernel package has. The guest
boots that kernel with a tiny initramfs (:mod:`services.hil.initramfs`), mounts the
host's root read-only over virtio-9p (so the checkout and ``.venv`` are at the same
paths), mounts one writable results folder, creates ``vcan0`` and runs the command.
It has no network (``-nic none``); loopback works.

The guest writes its exit status, and whatever the command writes (a junit report, the
frame ledger) into the results folder; the harness saves the console to
``console.log`` there, and kills QEMU at a hard timeout.

:func:`stage2_script` and :func:`qemu_command` are pure; :func:`run_in_guest` does the
process and file I/O.
"""

from __future__ import annotations

import os
import shlex
import shutil
import subprocess
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

from services.hil.initramfs import (
    CMDLINE_RESULTS,
    CMDLINE_STAGE2,
    RESULTS_TAG,
    ROOT_TAG,
    GuestKernel,
    HilSetupError,
    build_initramfs,
    find_guest_kernel,
)

#: Printed by stage 2 as soon as it runs: the harness measures boot time to it.
STAGE2_MARKER = "natnav-hil: stage2 start"
#: Printed by stage 2 just before it powers off, with the command's exit status.
DONE_MARKER = "natnav-hil: done status="
#: File (in the results folder) the guest writes the command's exit status to.
STATUS_FILE = "status"
#: File (in the results folder) the harness writes the guest console to.
CONSOLE_FILE = "console.log"
#: File (in the results folder) listing the guest's network interfaces.
LINKS_FILE = "links.txt"
#: Name of the CAN interface the guest creates.
VCAN_NAME = "vcan0"
#: Default guest size: 2 vCPUs (multi-threaded TCG), 2 GiB of RAM.
GUEST_CPUS = 2
GUEST_MEMORY = "2G"
#: Kernel settings of the guest. Socket receive queues of 8 MiB (the default is
#: 208 KiB, about 200 CAN frames): the software CPU, sharing the host with other work,
#: can stall a reader for half a second, and a burst must queue in the kernel meanwhile.
GUEST_SYSCTLS: dict[str, str] = {
    "net.core.rmem_default": "8388608",
    "net.core.rmem_max": "8388608",
}
#: Default hard timeout of one guest run, in seconds (boot + command + power-off).
DEFAULT_TIMEOUT_S = 600.0


@dataclass(frozen=True)
class GuestSpec:
    """What to run in the guest, and where.

    Attributes:
        argv: the command, run in ``cwd`` inside the guest.
        cwd: working directory in the guest (a host path; the root is shared).
        results_dir: host folder the guest may write; must exist and not be ``/``.
        env: extra environment for the command (on top of a minimal PATH/HOME/TMPDIR).
        timeout_s: hard wall-clock limit of the whole run, seconds.
        sysctls: kernel settings applied in the guest before the command
            (``net.core.rmem_default`` -> ``/proc/sys/net/core/rmem_default``).
    """

    argv: Sequence[str]
    cwd: Path
    results_dir: Path
    env: Mapping[str, str] = field(default_factory=dict)
    timeout_s: float = DEFAULT_TIMEOUT_S
    sysctls: Mapping[str, str] = field(default_factory=lambda: dict(GUEST_SYSCTLS))


@dataclass(frozen=True)
class GuestResult:
    """Outcome of one guest run.

    Attributes:
        exit_status: the command's exit code in the guest, or None if it never
            reported one (timeout, boot failure, crash).
        timed_out: QEMU was killed at the hard timeout.
        wall_s: wall time from launching QEMU to its exit, seconds.
        boot_s: wall time from launching QEMU to stage 2 starting, or None.
        results_dir: the folder holding ``status``, ``console.log`` and the reports.
        console_log: path of the saved guest console.
    """

    exit_status: int | None
    timed_out: bool
    wall_s: float
    boot_s: float | None
    results_dir: Path
    console_log: Path

    @property
    def ok(self) -> bool:
        """True when the command ran to completion in the guest and exited 0."""
        return self.exit_status == 0 and not self.timed_out


#: Folders stage 2 covers with a fresh tmpfs (the host root is shared read-only, and the
#: guest needs them writable): a host path below one of them is hidden until bound back.
GUEST_TMPFS = ("/run", "/tmp")
#: Where stage 2 keeps the checkout and the results folder reachable while the tmpfs go
#: on: the guest's /dev, a devtmpfs (writable, and no host path lies below it).
GUEST_STASH = "/dev/.natnav-hil"


def _covered(path: Path) -> bool:
    return any(path == Path(t) or path.is_relative_to(t) for t in GUEST_TMPFS)


def guest_mounts(results_dir: Path, cwd: Path, stash: str = GUEST_STASH) -> str:
    """Shell lines of stage 2 that mount the tmpfs of :data:`GUEST_TMPFS` and keep the
    results folder ``$R`` and the checkout ``$W`` visible at their host paths.

    Both are bound (recursively) into ``stash`` before any tmpfs goes on; after, each one
    below a covered folder is bound back at its own path, the outer one first, so that
    any nesting works: the results inside the checkout (``natnav hil``'s ``.hil/runs``),
    the reverse, or apart, under ``/tmp`` (a CI clone), ``/run`` or elsewhere. (Binding
    the results first once created the checkout's path inside the tmpfs, and the checkout
    was then taken as visible and never bound back.) Uses ``finish`` on failure.

    Args:
        results_dir, cwd: absolute host paths (what ``$R`` and ``$W`` hold).
        stash: a folder on a writable filesystem that no tmpfs of stage 2 covers.
    """
    restore = sorted(
        ((p, name, code) for p, name, code in
         ((cwd, "cwd", 137), (results_dir, "results", 134)) if _covered(p)),
        key=lambda item: len(item[0].parts),
    )
    lines = [
        f"S={shlex.quote(stash)}",
        'mkdir -p "$S/cwd" "$S/results" || finish 133',
        'mount --rbind "$R" "$S/results" || finish 133',
        'mount --rbind "$W" "$S/cwd" || finish 136',
        "mount -t tmpfs -o mode=0755 tmpfs /run || finish 122",
        "mount -t tmpfs -o mode=1777 tmpfs /tmp || finish 123",
    ]
    for _, name, code in restore:
        var = "$W" if name == "cwd" else "$R"
        lines.append(f'mkdir -p "{var}" && mount --rbind "$S/{name}" "{var}" || finish {code}')
    return "\n".join(lines)


def stage2_script(spec: GuestSpec, vcan_name: str = VCAN_NAME) -> str:
    """Return the stage-2 shell script the guest runs on the host's (read-only) root.

    It mounts proc, sysfs, devpts and tmpfs on ``/run``, ``/tmp`` and ``/dev/shm``
    (keeping the checkout and the results folder visible, :func:`guest_mounts`), loads
    ``vcan`` and ``can-raw``, brings ``lo`` up, applies ``spec.sysctls``, creates
    ``vcan_name``, runs the command with its output on the console and in
    ``command.log``, writes the exit status to ``status`` and powers off with sysrq.
    """
    results = shlex.quote(str(spec.results_dir))
    cwd = shlex.quote(str(spec.cwd))
    env = {
        "PATH": "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin",
        "HOME": "/run/home",
        "TMPDIR": "/tmp",
        "PYTHONDONTWRITEBYTECODE": "1",
        "PYTHONUNBUFFERED": "1",
        "NATNAV_HIL_IN_GUEST": "1",
        **spec.env,
    }
    exports = "\n".join(f"export {k}={shlex.quote(v)}" for k, v in env.items())
    sysctls = "\n".join(
        f"echo {shlex.quote(v)} > /proc/sys/{k.replace('.', '/')} || finish 135"
        for k, v in spec.sysctls.items()
    )
    command = " ".join(shlex.quote(a) for a in spec.argv)
    mounts = guest_mounts(Path(spec.results_dir), Path(spec.cwd))
    return f"""#!/bin/sh
# natnav HIL guest stage 2 (generated by services/hil/harness.py).
echo "{STAGE2_MARKER}"
R={results}
finish() {{
    echo "$1" > "$R/{STATUS_FILE}.tmp" && mv "$R/{STATUS_FILE}.tmp" "$R/{STATUS_FILE}"
    echo "{DONE_MARKER}$1"
    sync
    echo o > /proc/sysrq-trigger
    # Wait for the power-off without touching the (going) 9p root: exiting would panic.
    while :; do read -r _ < /dev/console || :; done
}}
mount -t proc proc /proc || finish 120
mount -t sysfs sysfs /sys || finish 121
W={cwd}
{mounts}
mkdir -p /dev/pts /dev/shm /run/home
mount -t devpts -o newinstance,ptmxmode=0666 devpts /dev/pts || finish 124
[ -e /dev/ptmx ] || ln -s pts/ptmx /dev/ptmx
mount -t tmpfs tmpfs /dev/shm || finish 125
modprobe vcan || finish 126
modprobe can-raw || finish 127
ip link set lo up || finish 128
{sysctls}
ip link add dev {vcan_name} type vcan || finish 129
ip link set up {vcan_name} || finish 130
ls /sys/class/net > "$R/{LINKS_FILE}"
{exports}
cd "$W" || finish 131
{{ {command} 2>&1; echo $? > /run/command.rc; }} | tee "$R/command.log"
finish "$(cat /run/command.rc 2>/dev/null || echo 132)"
"""


def qemu_command(
    kernel: GuestKernel,
    initrd: Path,
    stage2: Path,
    results_dir: Path,
    cpus: int = GUEST_CPUS,
    memory: str = GUEST_MEMORY,
) -> list[str]:
    """Return the QEMU argv: software CPU, serial console on stdio, no network.

    The host root is shared read-only (tag ``host0``), ``results_dir`` writable
    (tag ``results``, ``security_model=none``: files belong to the user running QEMU,
    who need not be root), both as 9p with inode remapping across host mounts.
    ``-cpu max`` matters: with the default CPU model numpy dies of an illegal
    instruction.
    """
    append = " ".join(
        [
            "console=ttyS0",
            "panic=-1",
            "loglevel=1",
            f"{CMDLINE_STAGE2}={stage2}",
            f"{CMDLINE_RESULTS}={results_dir}",
        ]
    )
    return [
        "qemu-system-x86_64",
        "-accel", "tcg,thread=multi",
        "-cpu", "max",
        "-m", memory,
        "-smp", str(cpus),
        "-nographic",
        "-no-reboot",
        "-kernel", str(kernel.vmlinuz),
        "-initrd", str(initrd),
        "-append", append,
        "-fsdev", "local,id=r,path=/,security_model=passthrough,multidevs=remap,readonly=on",
        "-device", f"virtio-9p-pci,fsdev=r,mount_tag={ROOT_TAG}",
        "-fsdev", f"local,id=w,path={results_dir},security_model=none,multidevs=remap",
        "-device", f"virtio-9p-pci,fsdev=w,mount_tag={RESULTS_TAG}",
        "-nic", "none",
    ]  # fmt: skip


def read_status(results_dir: Path) -> int | None:
    """Return the exit status the guest wrote, or None when there is none (or garbage)."""
    try:
        text = (results_dir / STATUS_FILE).read_text().strip()
    except OSError:
        return None
    try:
        return int(text)
    except ValueError:
        return None


def run_in_guest(
    spec: GuestSpec,
    cache_dir: Path,
    on_line: Callable[[str], None] | None = None,
    kernel: GuestKernel | None = None,
) -> GuestResult:
    """Boot the guest, run ``spec.argv`` in it on real vcan0, and return the outcome.

    Args:
        spec: the command, its folders, environment and hard timeout.
        cache_dir: where the initramfs is cached (e.g. ``<repo>/.hil``).
        on_line: called with each console line as it arrives (for live streaming);
            the console is saved to ``<results_dir>/console.log`` in any case.
        kernel: the kernel to boot; found with :func:`find_guest_kernel` if None.

    Raises:
        HilSetupError: QEMU, the kernel package or busybox is missing.
    """
    if shutil.which("qemu-system-x86_64") is None:
        raise HilSetupError(
            "qemu-system-x86_64 not found; install qemu-system-x86 (.ci/apt-hil.sh)"
        )
    results_dir = spec.results_dir.resolve()
    if results_dir == Path("/"):
        raise ValueError("results_dir must not be the root")
    for name, path in (("cwd", spec.cwd), ("results_dir", results_dir)):
        if not path.is_absolute() or str(path) in GUEST_TMPFS:
            # the guest binds both back over its own tmpfs at their host paths
            raise ValueError(f"{name} {path} must be an absolute path, and not {' or '.join(GUEST_TMPFS)}")
    if any(c.isspace() or c == "," for c in str(results_dir)):
        # The path travels on the kernel command line and in QEMU's -fsdev option.
        raise ValueError(f"results_dir {results_dir} must not contain spaces or commas")
    results_dir.mkdir(parents=True, exist_ok=True)
    (results_dir / STATUS_FILE).unlink(missing_ok=True)
    kernel = kernel or find_guest_kernel()
    initrd = build_initramfs(kernel, cache_dir)
    stage2 = results_dir / "stage2.sh"
    stage2.write_text(stage2_script(replace(spec, results_dir=results_dir)))
    argv = qemu_command(kernel, initrd, stage2, results_dir)
    console_log = results_dir / CONSOLE_FILE

    start = time.monotonic()
    boot_at: list[float] = []
    with console_log.open("w", encoding="utf-8", errors="replace") as log:
        proc = subprocess.Popen(
            argv,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        assert proc.stdout is not None
        stdout = proc.stdout

        def pump() -> None:
            for raw in iter(stdout.readline, b""):
                line = raw.decode("utf-8", errors="replace").rstrip("\r\n")
                if not boot_at and STAGE2_MARKER in line:
                    boot_at.append(time.monotonic() - start)
                log.write(line + "\n")
                log.flush()
                if on_line is not None:
                    on_line(line)

        reader = threading.Thread(target=pump, name="hil-console", daemon=True)
        reader.start()
        timed_out = False
        try:
            proc.wait(timeout=spec.timeout_s)
        except subprocess.TimeoutExpired:
            timed_out = True
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, 9)
                proc.wait()
            reader.join(timeout=5.0)
            stdout.close()
    wall_s = time.monotonic() - start
    return GuestResult(
        exit_status=None if timed_out else read_status(results_dir),
        timed_out=timed_out,
        wall_s=wall_s,
        boot_s=boot_at[0] if boot_at else None,
        results_dir=results_dir,
        console_log=console_log,
    )
