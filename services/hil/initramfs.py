"""Build the guest's initramfs from the installed Debian kernel package.

The initramfs is tiny: a static busybox, the kernel modules that reach the host's root
over virtio-9p, and an ``/init`` that mounts that root and hands over to a stage-2
script living on it (so the guest runs the project's own checkout and ``.venv``).

Pure parts (:func:`load_order`, :func:`newc_archive`, :func:`init_script`) take text and
bytes and return text and bytes; :func:`build_initramfs` does the file I/O and caches
the result by content hash, so a rebuild only happens when the kernel, busybox or the
init script change.
"""

from __future__ import annotations

import gzip
import hashlib
import lzma
import os
import shutil
import subprocess
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from protocol.errors import NatnavError

#: Modules the guest needs before it can mount the host root (dependencies are added
#: from ``modules.dep``, in load order). Built-in ones are skipped.
ROOT_MODULES: tuple[str, ...] = ("virtio_pci", "9pnet_virtio", "9p")
#: The module that proves a kernel package can give us SocketCAN vcan.
VCAN_MODULE_REL = "kernel/drivers/net/can/vcan.ko"
#: Where Debian's busybox-static installs its binary.
BUSYBOX_PATH = Path("/bin/busybox")
#: Compressed module suffixes the kernel packages use, and how we read them.
_MODULE_SUFFIXES: tuple[str, ...] = ("", ".xz", ".gz", ".zst")
#: The 9p mount tag of the host root (shared with :mod:`services.hil.harness`).
ROOT_TAG = "host0"
#: The 9p mount tag of the writable results folder.
RESULTS_TAG = "results"
#: Kernel command-line keys the init script reads.
CMDLINE_STAGE2 = "natnav.stage2"
CMDLINE_RESULTS = "natnav.results"


class HilSetupError(NatnavError, RuntimeError):
    """The host lacks something the guest needs (kernel package, busybox, qemu)."""


@dataclass(frozen=True)
class GuestKernel:
    """An installed kernel package that can boot the guest and has vcan.

    Attributes:
        version: the ``uname -r`` of the package, e.g. ``6.1.0-58-amd64``.
        vmlinuz: path of the bootable image (``/boot/vmlinuz-<version>``).
        modules_dir: its module tree (``/lib/modules/<version>``).
    """

    version: str
    vmlinuz: Path
    modules_dir: Path


def _module_file(modules_dir: Path, rel: str) -> Path | None:
    """Return the existing file for module path ``rel`` (any compression), or None."""
    for suffix in _MODULE_SUFFIXES:
        candidate = modules_dir / (rel + suffix)
        if candidate.is_file():
            return candidate
    return None


def find_guest_kernel(
    modules_root: Path = Path("/lib/modules"), boot_dir: Path = Path("/boot")
) -> GuestKernel:
    """Find the newest installed kernel that ships ``vcan.ko`` and a bootable image.

    Raises:
        HilSetupError: when no such kernel is installed (run ``.ci/apt-hil.sh``).
    """
    found: list[GuestKernel] = []
    if modules_root.is_dir():
        for entry in sorted(modules_root.iterdir()):
            vmlinuz = boot_dir / f"vmlinuz-{entry.name}"
            if _module_file(entry, VCAN_MODULE_REL) is not None and vmlinuz.is_file():
                found.append(GuestKernel(entry.name, vmlinuz, entry))
    if not found:
        raise HilSetupError(
            f"no kernel under {modules_root} has {VCAN_MODULE_REL} and a {boot_dir}/vmlinuz-*; "
            "install linux-image-amd64 (not -cloud-) with .ci/apt-hil.sh"
        )
    # Version strings sort well enough within one Debian release; prefer the newest.
    return sorted(
        found,
        key=lambda k: [
            int(p) if p.isdigit() else p for p in k.version.replace("-", ".").split(".")
        ],
    )[-1]


def _module_name(rel: str) -> str:
    """``kernel/fs/9p/9p.ko.xz`` -> ``9p``, with ``-`` normalised to ``_`` like kmod."""
    base = rel.rsplit("/", 1)[-1]
    base = base.split(".ko", 1)[0]
    return base.replace("-", "_")


def load_order(modules_dep: str, wanted: Sequence[str]) -> list[str]:
    """Return the module paths to insert, dependencies first, for the ``wanted`` names.

    Args:
        modules_dep: the text of ``/lib/modules/<ver>/modules.dep``
            (lines ``path: dep_path dep_path ...``).
        wanted: module names (``virtio_pci``, ``9p``); a name missing from the file is
            taken as built into the kernel and skipped.

    Returns:
        Relative module paths as written in ``modules.dep``, each once, every module
        after all of its dependencies.
    """
    deps: dict[str, list[str]] = {}
    path_of: dict[str, str] = {}
    for line in modules_dep.splitlines():
        if ":" not in line:
            continue
        head, tail = line.split(":", 1)
        head = head.strip()
        path_of[_module_name(head)] = head
        deps[head] = tail.split()
    order: list[str] = []
    seen: set[str] = set()

    def visit(path: str) -> None:
        if path in seen:
            return
        seen.add(path)
        # modprobe inserts the dependency list back to front; any topological order works.
        for dep in reversed(deps.get(path, [])):
            visit(dep)
        order.append(path)

    for name in wanted:
        path = path_of.get(name.replace("-", "_"))
        if path is not None:
            visit(path)
    return order


def read_module(path: Path) -> bytes:
    """Return the uncompressed bytes of a kernel module (``.ko``, ``.ko.xz/.gz/.zst``).

    busybox's ``insmod`` takes plain ELF objects only, so the initramfs stores them
    decompressed.
    """
    raw = path.read_bytes()
    if path.name.endswith(".xz"):
        return lzma.decompress(raw)
    if path.name.endswith(".gz"):
        return gzip.decompress(raw)
    if path.name.endswith(".zst"):
        zstd = shutil.which("zstd")
        if zstd is None:
            raise HilSetupError(f"{path} is zstd-compressed and no zstd binary is installed")
        return subprocess.run([zstd, "-dc", str(path)], check=True, capture_output=True).stdout
    return raw


@dataclass(frozen=True)
class CpioEntry:
    """One member of a newc archive: a directory (``data is None``) or a regular file.

    Attributes:
        name: path inside the archive, without a leading ``/``.
        mode: permission bits (e.g. ``0o755``); the file type is implied by ``data``.
        data: file content, or None for a directory.
    """

    name: str
    mode: int
    data: bytes | None = None


def _pad4(n: int) -> bytes:
    return b"\0" * (-n % 4)


def newc_archive(entries: Iterable[CpioEntry]) -> bytes:
    """Return an uncompressed ``newc`` (SVR4, no CRC) cpio archive, as the kernel reads.

    Inodes are numbered from 1 in order; owner root, mtime 0, so the output is a pure
    function of the entries (reproducible, hashable for the cache).
    """
    out = bytearray()

    def member(ino: int, mode: int, nlink: int, name: str, data: bytes) -> None:
        name_b = name.encode() + b"\0"
        fields = (ino, mode, 0, 0, nlink, 0, len(data), 0, 0, 0, 0, len(name_b), 0)
        header = b"070701" + b"".join(b"%08X" % f for f in fields)
        out.extend(header + name_b + _pad4(len(header) + len(name_b)))
        out.extend(data + _pad4(len(data)))

    for ino, entry in enumerate(entries, start=1):
        if entry.data is None:
            member(ino, 0o040000 | entry.mode, 2, entry.name, b"")
        else:
            member(ino, 0o100000 | entry.mode, 1, entry.name, entry.data)
    member(0, 0, 1, "TRAILER!!!", b"")
    return bytes(out)


def init_script(module_names: Sequence[str]) -> str:
    """Return the initramfs ``/init``: insert modules, mount the host root, switch to it.

    Args:
        module_names: base names of the ``/lib/modules/<name>.ko`` files in load order.

    The script reads ``natnav.stage2=<path>`` and ``natnav.results=<path>`` from the
    kernel command line. The host root is mounted read-only; the results folder is a
    second, writable 9p share mounted at the same path as on the host. Any failure
    prints a ``natnav-hil: FATAL`` line and powers the guest off.
    """
    mods = " ".join(module_names)
    return f"""#!/bin/busybox sh
B=/bin/busybox
fatal() {{ echo "natnav-hil: FATAL $*"; $B sync; echo o > /proc/sysrq-trigger; $B sleep 30; }}
$B mkdir -p /proc /sys /dev /newroot
$B mount -t proc proc /proc
$B mount -t devtmpfs devtmpfs /dev
for m in {mods}; do
    $B insmod /lib/modules/$m.ko || fatal "insmod $m"
done
stage2=""
results=""
for arg in $($B cat /proc/cmdline); do
    case "$arg" in
        {CMDLINE_STAGE2}=*) stage2="${{arg#*=}}" ;;
        {CMDLINE_RESULTS}=*) results="${{arg#*=}}" ;;
    esac
done
[ -n "$stage2" ] || fatal "no {CMDLINE_STAGE2}= on the kernel command line"
opts=trans=virtio,version=9p2000.L,msize=262144
# The root is read-only and the guest throw-away: let it cache pages and metadata.
$B mount -t 9p -o ro,cache=loose,$opts {ROOT_TAG} /newroot || fatal "mount {ROOT_TAG}"
if [ -n "$results" ]; then
    $B mount -t 9p -o $opts {RESULTS_TAG} "/newroot$results" || fatal "mount {RESULTS_TAG}"
fi
$B mount --move /dev /newroot/dev || fatal "move /dev"
$B umount /proc
exec $B switch_root /newroot /bin/sh "$stage2"
fatal "switch_root"
"""


def build_initramfs(kernel: GuestKernel, cache_dir: Path, busybox: Path = BUSYBOX_PATH) -> Path:
    """Build (or reuse from ``cache_dir``) the initramfs for ``kernel``; return its path.

    The archive name carries a hash of its content, so concurrent runs and kernel
    upgrades never see a stale or half-written file (it is written then renamed).

    Raises:
        HilSetupError: busybox or a needed module is missing.
    """
    if not busybox.is_file():
        raise HilSetupError(f"{busybox} not found; install busybox-static (.ci/apt-hil.sh)")
    dep_text = (kernel.modules_dir / "modules.dep").read_text()
    rel_paths = load_order(dep_text, ROOT_MODULES)
    entries = [
        CpioEntry("bin", 0o755),
        CpioEntry("dev", 0o755),
        CpioEntry("proc", 0o755),
        CpioEntry("sys", 0o755),
        CpioEntry("newroot", 0o755),
        CpioEntry("lib", 0o755),
        CpioEntry("lib/modules", 0o755),
        CpioEntry("bin/busybox", 0o755, busybox.read_bytes()),
    ]
    names: list[str] = []
    for rel in rel_paths:
        path = kernel.modules_dir / rel
        if not path.is_file():
            raise HilSetupError(f"module {path} listed in modules.dep is missing")
        name = _module_name(rel)
        names.append(name)
        entries.append(CpioEntry(f"lib/modules/{name}.ko", 0o644, read_module(path)))
    entries.append(CpioEntry("init", 0o755, init_script(names).encode()))
    archive = newc_archive(entries)
    digest = hashlib.sha256(archive).hexdigest()[:16]
    cache_dir.mkdir(parents=True, exist_ok=True)
    target = cache_dir / f"initramfs-{kernel.version}-{digest}.cpio"
    if not target.is_file():
        tmp = cache_dir / f".{target.name}.{os.getpid()}.tmp"
        tmp.write_bytes(archive)
        tmp.replace(target)
    return target
