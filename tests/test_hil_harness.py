"""The HIL suite on real SocketCAN, in CI, on a host kernel without CAN.

Boots the throw-away QEMU guest (software CPU, the installed Debian kernel, real vcan0),
runs ``tests/hil`` in it with ``NATNAV_HIL_TRANSPORT=socketcan``, and checks what came
back: pytest's exit status and junit counts, the frame ledger (zero loss, counted at both
ends), and that the guest had no network but loopback and vcan0. If the guest cannot
boot, this test fails; it is never skipped. The host-side pieces (initramfs, cpio, the
stage-2 script, the report parsing) are checked here too, without booting.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from protocol.paths import INSTALL_ROOT
from services.hil.cli import cli
from services.hil.harness import (
    GuestSpec,
    guest_mounts,
    qemu_command,
    run_in_guest,
    stage2_script,
)
from services.hil.initramfs import (
    CpioEntry,
    GuestKernel,
    find_guest_kernel,
    init_script,
    load_order,
    newc_archive,
)
from services.hil.native import vcan_present, vcan_up
from services.hil.suite import SuiteCounts, parse_junit, summarise

#: Tests of the contract suite (tests/hil/test_contract.py), one per transport.
CONTRACT_TESTS = 5


def _suite_size(transport: str) -> int:
    """Number of tests ``tests/hil`` collects for ``transport`` (collection only)."""
    out = subprocess.run(
        [sys.executable, "-m", "pytest", "--collect-only", "-q", "-p", "no:cacheprovider",
         "tests/hil"],
        cwd=INSTALL_ROOT, env={**os.environ, "NATNAV_HIL_TRANSPORT": transport},
        capture_output=True, text=True, check=True,
    ).stdout  # fmt: skip
    return sum(1 for line in out.splitlines() if line.startswith("tests/hil/"))


#: Hard limit of the guest run; a healthy run takes about a minute.
GUEST_TIMEOUT_S = 600.0

MODULES_DEP = """\
kernel/fs/9p/9p.ko.xz: kernel/fs/netfs/netfs.ko.xz kernel/net/9p/9pnet.ko.xz kernel/fs/fscache/fscache.ko.xz
kernel/net/9p/9pnet.ko.xz:
kernel/net/9p/9pnet_virtio.ko.xz: kernel/net/9p/9pnet.ko.xz kernel/drivers/virtio/virtio_ring.ko.xz kernel/drivers/virtio/virtio.ko.xz
kernel/fs/netfs/netfs.ko.xz:
kernel/fs/fscache/fscache.ko.xz: kernel/fs/netfs/netfs.ko.xz
kernel/drivers/virtio/virtio.ko.xz:
kernel/drivers/virtio/virtio_ring.ko.xz:
"""


def test_load_order_puts_dependencies_first_once() -> None:
    order = load_order(MODULES_DEP, ["9pnet_virtio", "9p", "virtio_pci"])
    names = [p.rsplit("/", 1)[-1].split(".ko")[0] for p in order]
    assert sorted(names) == sorted(set(names))
    for module, deps in (
        ("9pnet_virtio", ["9pnet", "virtio_ring", "virtio"]),
        ("9p", ["netfs", "9pnet", "fscache"]),
        ("fscache", ["netfs"]),
    ):
        assert all(names.index(d) < names.index(module) for d in deps), (module, names)
    assert "virtio_pci" not in names  # not in modules.dep: built in, skipped


def test_newc_archive_lists_with_cpio(tmp_path: Path) -> None:
    archive = newc_archive(
        [
            CpioEntry("bin", 0o755),
            CpioEntry("bin/tool", 0o755, b"#!/bin/sh\n"),
            CpioEntry("x", 0o644, b"abc"),
        ]
    )
    assert len(archive) % 4 == 0
    listed = subprocess.run(
        ["cpio", "-t", "--quiet"], input=archive, capture_output=True, check=True
    ).stdout.decode()
    assert listed.split() == ["bin", "bin/tool", "x"]
    subprocess.run(["cpio", "-id", "--quiet"], input=archive, cwd=tmp_path, check=True)
    assert (tmp_path / "x").read_bytes() == b"abc"
    assert (tmp_path / "bin" / "tool").stat().st_mode & 0o777 == 0o755


def test_installed_kernel_has_vcan_and_initramfs_modules() -> None:
    kernel = find_guest_kernel()
    assert kernel.vmlinuz.is_file()
    order = load_order((kernel.modules_dir / "modules.dep").read_text(), ["9pnet_virtio", "9p"])
    assert any(p.split("/")[-1].startswith("9p.ko") for p in order)


def test_guest_scripts_and_command_keep_the_guest_offline(tmp_path: Path) -> None:
    kernel = GuestKernel("6.1.0-test-amd64", Path("/boot/vmlinuz-x"), Path("/lib/modules/x"))
    argv = qemu_command(kernel, tmp_path / "initrd", tmp_path / "s2.sh", tmp_path)
    assert argv[argv.index("-nic") + 1] == "none"
    assert "-netdev" not in argv
    assert argv[argv.index("-cpu") + 1] == "max"
    assert "readonly=on" in argv[argv.index("-fsdev") + 1]
    spec = GuestSpec(argv=["true"], cwd=tmp_path, results_dir=tmp_path, env={"A": "b c"})
    script = stage2_script(spec)
    assert "ip link add dev vcan0 type vcan" in script
    assert "export A='b c'" in script
    assert "sysrq-trigger" in script
    assert "insmod /lib/modules/$m.ko" in init_script(["virtio", "9p"])


def test_results_path_must_fit_the_kernel_command_line(tmp_path: Path) -> None:
    spec = GuestSpec(argv=["true"], cwd=tmp_path, results_dir=tmp_path / "a b")
    with pytest.raises(ValueError, match="spaces"):
        run_in_guest(spec, tmp_path / "cache")


#: (checkout, results folder) as a user or CI may lay them out: under /tmp and /run
#: (which the guest covers with its own tmpfs), elsewhere (/mnt), nested either way.
GUEST_LAYOUTS = [
    ("/tmp/ci/clone", "/tmp/ci/clone/.hil/runs/1"),  # natnav hil from a CI clone in /tmp
    ("/tmp/ci/clone", "/tmp/pytest/results"),
    ("/tmp/ci/clone", "/mnt/results/1"),
    ("/mnt/work/clone", "/tmp/pytest/results"),  # the test suite from a checkout elsewhere
    ("/mnt/work/clone", "/mnt/work/clone/.hil/runs/1"),  # natnav hil from a checkout elsewhere
    ("/run/user/1000/clone", "/run/user/1000/clone/.hil/runs/1"),
    ("/tmp/out/clone", "/tmp/out"),  # the checkout inside the results folder
]

#: Runs :func:`guest_mounts` as stage 2 does, in a private mount namespace: first a tmpfs
#: on /tmp, /run and /mnt stands for the host's folders (so nothing touches the real
#: ones), then the fragment, then what the guest's command needs.
_MOUNTS_CHECK = """
set -u
finish() {{ echo "finish $1"; exit "$1"; }}
for d in /tmp /run /mnt; do mount -t tmpfs host "$d" || finish 90; done
W={cwd}
R={results}
mkdir -p "$W" "$R" || finish 91
echo checkout > "$W/marker" && echo host > /tmp/host-only || finish 92
{mounts}
[ "$(cat "$W/marker")" = checkout ] || finish 200
echo result > "$R/written" || finish 201
[ "$(cat "$S/results/written")" = result ] || finish 202
touch /tmp/guest-file || finish 203
[ ! -e /tmp/host-only ] || finish 204
echo mounts-ok
"""


@pytest.mark.parametrize(("cwd", "results"), GUEST_LAYOUTS)
def test_guest_mounts_keep_the_checkout_and_results_visible(cwd: str, results: str) -> None:
    """The stage-2 mounts in a user + mount namespace: the checkout is visible at its path
    (its files readable: the guest runs its .venv python), the results folder writable at
    its path and the writes land in the host's folder, /tmp is the guest's own tmpfs."""
    mounts = guest_mounts(Path(results), Path(cwd), stash="/mnt/.stash")
    script = _MOUNTS_CHECK.format(cwd=cwd, results=results, mounts=mounts)
    r = subprocess.run(["unshare", "--user", "--map-root-user", "--mount", "sh", "-c", script],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 0 and r.stdout.strip().endswith("mounts-ok"), (
        f"exit {r.returncode}: {r.stdout} {r.stderr}\n{mounts}")


def test_guest_paths_must_be_absolute_and_not_a_tmpfs_folder(tmp_path: Path) -> None:
    for cwd, results in ((Path("rel"), tmp_path), (Path("/tmp"), tmp_path),
                         (tmp_path, Path("/run"))):  # a relative results folder is resolved
        with pytest.raises(ValueError, match="must be an absolute path"):
            run_in_guest(GuestSpec(argv=["true"], cwd=cwd, results_dir=results),
                         tmp_path / "cache")


@pytest.mark.slow
@pytest.mark.hil
@pytest.mark.timeout(GUEST_TIMEOUT_S + 120)
def test_a_checkout_under_tmp_runs_its_python_in_the_guest(tmp_path: Path) -> None:
    """A real guest boot from a checkout under /tmp with its results folder inside it (the
    layout of ``natnav hil`` in a CI clone under /tmp, which once ended in ``python: not
    found``): the guest runs the checkout's ``.venv/bin/python``, which reads a file of the
    checkout and writes into the results folder."""
    checkout = tmp_path / "clone"
    (checkout / ".venv" / "bin").mkdir(parents=True)
    # The base interpreter, as a real venv's python links to: sys.executable may itself lie
    # under /tmp (the suite run from a clone there), which the guest does not share.
    (checkout / ".venv" / "bin" / "python").symlink_to(os.path.realpath(sys.executable))
    (checkout / "marker").write_text("checkout\n")
    results = checkout / ".hil" / "runs" / "1"
    results.mkdir(parents=True)
    assert checkout.is_relative_to("/tmp")
    code = ("import pathlib, sys; m = pathlib.Path('marker').read_text(); "
            f"pathlib.Path({str(results / 'seen')!r}).write_text(m); print(sys.executable)")
    spec = GuestSpec(argv=[".venv/bin/python", "-c", code], cwd=checkout, results_dir=results,
                     timeout_s=GUEST_TIMEOUT_S)
    result = run_in_guest(spec, INSTALL_ROOT / ".hil")
    tail = "\n".join(result.console_log.read_text(errors="replace").splitlines()[-30:])
    assert result.exit_status == 0 and not result.timed_out, tail
    assert (results / "seen").read_text() == "checkout\n"


def test_parse_junit_and_summary() -> None:
    xml = (
        '<testsuites><testsuite name="pytest" errors="1" failures="2" skipped="0" tests="9">'
        "</testsuite></testsuites>"
    )
    counts = parse_junit(xml)
    assert counts == SuiteCounts(passed=6, failed=2, errors=1, skipped=0)
    ledger = {
        "transports": ["socketcan"],
        "frames_sent": 10,
        "frames_decoded": 9,
        "entries": [{"test": "burst", "transport": "socketcan", "rate_hz": 600.0}],
    }
    report = summarise(
        ledger, SuiteCounts(passed=5), requested=["socketcan"], in_guest=True,
        exit_status=0, timed_out=False, wall_s=1.0, boot_s=0.5, results_dir=Path("/r"),
    )  # fmt: skip
    assert report.transport == "socketcan"
    assert report.burst_rate_hz == {"socketcan": 600.0}
    assert not report.ok  # one frame lost
    assert report.as_json()["failed"] == 0


def test_vcan_detection_reads_sysfs(tmp_path: Path) -> None:
    (tmp_path / "vcan0").mkdir()
    (tmp_path / "vcan0" / "type").write_text("280\n")
    (tmp_path / "vcan0" / "flags").write_text("0x1\n")
    (tmp_path / "eth0").mkdir()
    (tmp_path / "eth0" / "type").write_text("1\n")
    assert vcan_present("vcan0", tmp_path) and vcan_up("vcan0", tmp_path)
    assert not vcan_present("eth0", tmp_path)
    assert not vcan_present("vcan1", tmp_path)
    (tmp_path / "vcan0" / "flags").write_text("0x0\n")
    assert not vcan_up("vcan0", tmp_path)


@pytest.mark.slow
@pytest.mark.hil
@pytest.mark.timeout(GUEST_TIMEOUT_S + 120)
def test_natnav_hil_runs_the_suite_on_real_vcan_in_the_guest(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``natnav hil --json --where guest``: one guest boot, the whole socketcan suite."""
    status = cli(
        [
            "--json",
            "--where",
            "guest",
            "--results",
            str(tmp_path),
            "--timeout-s",
            str(GUEST_TIMEOUT_S),
        ]
    )
    out = json.loads(capsys.readouterr().out)
    console = (tmp_path / "console.log").read_text(errors="replace")
    tail = "\n".join(console.splitlines()[-60:])
    assert not out["timed_out"], f"guest hit the {GUEST_TIMEOUT_S} s timeout:\n{tail}"
    assert out["exit_status"] == 0, f"guest pytest exit {out['exit_status']}:\n{tail}"
    assert status == 0
    assert out["in_guest"] is True
    assert out["transport"] == "socketcan"
    assert out["transports"] == ["socketcan"]
    expected = _suite_size("socketcan")
    assert expected >= CONTRACT_TESTS
    assert (out["passed"], out["failed"], out["skipped"]) == (expected, 0, 0), tail
    assert out["frames_sent"] > 0
    assert out["frames_decoded"] == out["frames_sent"]
    assert out["bad_frames_rejected"] == out["bad_frames_sent"] > 0
    assert out["ok"] is True
    ledger = json.loads((tmp_path / "frames.json").read_text())
    assert {e["test"] for e in ledger["entries"]} == {
        "nominal", "bad_frames", "unknown_ids", "link_down_up", "burst", "trial",
    }  # fmt: skip
    trial = out["trial"]["socketcan"]
    assert trial["peak_pos_m"] == out["trial_peak_pos_m"] < 0.25
    assert trial["peak_heading_deg"] == out["trial_peak_heading_deg"] < 2.0
    links = (tmp_path / "links.txt").read_text().split()
    assert sorted(links) == ["lo", "vcan0"], f"guest network interfaces: {links}"
