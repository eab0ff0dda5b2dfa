"""The wheel ships every file a command reads at run time, and commands run from the
installed wheel (outside any checkout) find them.

The wheel is built from the files a clean clone would hold (git's tracked and
not-ignored files, copied to a temporary folder) with the venv's setuptools (the dev
extra), and installed with ``pip --target`` into a folder put first on ``PYTHONPATH``:
the commands below then import natnav from that folder, not from the checkout (checked).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest

from protocol.paths import INSTALL_ROOT

#: Top-level folders whose files all ship (code, ``py.typed`` and data files alike).
SHIPPED_TREES = ("protocol", "navdata", "services", "hw_sim", "deploy")
#: A wheel build, an install and a Python start per command: generous on a loaded machine.
BUILD_TIMEOUT_S = 300
COMMAND_TIMEOUT_S = 120


def _source_files() -> list[str]:
    """Paths (relative) of the files a clean clone holds: tracked, plus new files not
    ignored (so that a file added but not yet committed is checked too)."""
    out = subprocess.run(
        ["git", "ls-files", "--cached", "--others", "--exclude-standard", "-z"],
        cwd=INSTALL_ROOT, capture_output=True, check=True, timeout=60,
    ).stdout.decode()
    return sorted(p for p in set(out.split("\0"))
                  if p and ((INSTALL_ROOT / p).exists() or (INSTALL_ROOT / p).is_symlink()))


def _expected_in_wheel(files: list[str]) -> set[str]:
    """Every file under :data:`SHIPPED_TREES`, a symlinked folder by the files in it."""
    want: set[str] = set()
    for rel in files:
        if rel.split("/", 1)[0] not in SHIPPED_TREES or "__pycache__" in rel:
            continue
        path = INSTALL_ROOT / rel
        if path.is_dir():  # a symlinked folder (navdata/acfr-carpark-2001 -> data/...)
            want |= {f"{rel}/{p.relative_to(path).as_posix()}" for p in path.rglob("*")
                     if p.is_file()}
        else:
            want.add(rel)
    return want


@dataclass(frozen=True)
class Installed:
    """A wheel built from the source files and installed into ``site``."""

    wheel: Path
    site: Path
    workdir: Path  # an empty folder outside the checkout, the commands' cwd

    def env(self) -> dict[str, str]:
        env = {k: v for k, v in os.environ.items() if not k.startswith("NATNAV_")}
        env["PYTHONPATH"] = str(self.site)
        return env

    def run(self, *args: str, timeout: float = COMMAND_TIMEOUT_S) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, *args], cwd=self.workdir, env=self.env(),
                              capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Installed:
    root = tmp_path_factory.mktemp("wheel")
    src = root / "src"
    for rel in _source_files():
        dest = src / rel
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(INSTALL_ROOT / rel, dest, follow_symlinks=False)
    out = root / "dist"
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q"]
    subprocess.run([*pip, "wheel", "--no-deps", "--no-build-isolation", "--no-index",
                    "-w", str(out), str(src)], check=True, capture_output=True,
                   timeout=BUILD_TIMEOUT_S)
    (wheel,) = out.glob("natnav-*.whl")
    site = root / "site"
    subprocess.run([*pip, "install", "--no-deps", "--no-index", "--target", str(site),
                    str(wheel)], check=True, capture_output=True, timeout=BUILD_TIMEOUT_S)
    workdir = root / "elsewhere"
    workdir.mkdir()
    assert not workdir.resolve().is_relative_to(INSTALL_ROOT)
    return Installed(wheel, site, workdir)


def test_the_wheel_holds_every_file_of_the_shipped_trees(installed: Installed) -> None:
    with zipfile.ZipFile(installed.wheel) as z:
        names = set(z.namelist())
    want = _expected_in_wheel(_source_files())
    # the runtime-read files this test is about, so that an empty list cannot pass
    for must in ("deploy/zenoh/peer.json5", "deploy/zenoh/secure/router.json5",
                 "deploy/profiles/vehicle.toml", "deploy/systemd/natnav.target",
                 "protocol/can/vehicle.dbc", "protocol/vehicles/acfr_ute.toml",
                 "hw_sim/scenarios/paper_trial.toml", "navdata/acfr-carpark-2001/run1_laser.npz",
                 "navdata/acfr-carpark-2001/README.md"):
        assert must in want
    missing = sorted(want - names)
    assert not missing, f"not in the wheel: {missing}"


#: Prints, from the installed wheel, where each default path resolves (and where from).
_PATHS_PROBE = """
import json
import protocol.paths as p
from hw_sim.scenario import DEFAULT_SCENARIO, SCENARIOS_DIR
from protocol.can.dbc import DEFAULT_DBC
from protocol.vehicle import profile_path
from services.runtime.config import DEFAULT_ZENOH_CONFIG, resolve_zenoh_config
from services.runtime.profile import resolve_profile
from services.runtime.router import DEFAULT_ROUTER_CONFIG
paths = {
    "zenoh_default": resolve_zenoh_config(DEFAULT_ZENOH_CONFIG),
    "zenoh_client": resolve_zenoh_config("client"),
    "zenoh_router": resolve_zenoh_config(DEFAULT_ROUTER_CONFIG),
    "zenoh_secure": resolve_zenoh_config("deploy/zenoh/secure/router.json5"),
    "profile_vehicle": resolve_profile("vehicle"),
    "profile_test": resolve_profile("test"),
    "scenario_default": DEFAULT_SCENARIO,
    "scenario_dir": SCENARIOS_DIR,
    "dbc": DEFAULT_DBC,
    "vehicle_profile": profile_path("acfr_ute"),
    "data_readme": p.DATA_DIR / "README.md",
    "systemd": p.DEPLOY_DIR / "systemd" / "natnav.target",
}
print(json.dumps({"root": str(p.INSTALL_ROOT), "checkout": str(p.checkout_root()),
                  "paths": {k: str(v) for k, v in paths.items()}}))
"""


def test_default_paths_resolve_inside_the_installed_wheel(installed: Installed) -> None:
    r = installed.run("-c", _PATHS_PROBE)
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout)
    site = installed.site.resolve()
    assert Path(got["root"]) == site and got["checkout"] == "None"
    for name, path in got["paths"].items():
        p = Path(path)
        assert p.exists(), f"{name}: {p} missing"
        assert p.resolve().is_relative_to(site), f"{name}: {p} is not in the wheel"


def test_commands_run_from_the_installed_wheel_find_their_files(
    installed: Installed, free_port: Callable[[], int]
) -> None:
    # the default scenario and vehicle profile (hw_sim/scenarios, protocol/vehicles)
    r = installed.run("-m", "services.cli", "sim", "--check")
    assert r.returncode == 0 and "paper_trial" in r.stdout, r.stderr
    # the shipped ACFR runs (the default --data of css-plot, eval and map build)
    r = installed.run("-m", "services.cli", "css-plot", "--scan", "100", "-o", "plots")
    assert r.returncode == 0, r.stderr
    assert (installed.workdir / "plots" / "scan100_overview.png").is_file()
    # the default session config (deploy/zenoh/peer.json5) and the router's
    r = installed.run("-m", "services.cli", "heartbeat", "--listen",
                      f"tcp/127.0.0.1:{free_port()}", "--set", "exit_after_s=0.5",
                      "--set", "exit_code=0")
    assert r.returncode == 0, r.stderr
    r = installed.run("-m", "services.cli", "router", "--listen",
                      f"tcp/127.0.0.1:{free_port()}", "--for-seconds", "0.5")
    assert r.returncode == 0 and "listening on" in r.stderr, r.stderr
    # a developer tool that needs a checkout says so instead of failing half-way
    r = installed.run("-m", "services.cli", "hil")
    assert r.returncode == 2 and "checkout" in r.stderr
