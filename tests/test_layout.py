"""The tree's layout is a checked contract: the import layers (import-linter, configured in
pyproject.toml) are kept, every package has a layer, and docs/DEVELOPING.md shows the
same layers and one line for every package."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

from protocol.paths import INSTALL_ROOT

PYPROJECT = INSTALL_ROOT / "pyproject.toml"
DEVELOPING = INSTALL_ROOT / "docs" / "DEVELOPING.md"
#: Folders never searched for packages.
NOT_SOURCE = {".venv", "build", ".git", ".hil", "out"}


def _importlinter() -> dict[str, Any]:
    config: dict[str, Any] = tomllib.loads(PYPROJECT.read_text(encoding="utf-8"))["tool"]["importlinter"]
    return config


def _contract(contract_id: str) -> dict[str, Any]:
    (contract,) = [c for c in _importlinter()["contracts"] if c.get("id") == contract_id]
    return contract


def _layer_modules() -> set[str]:
    return {m.strip() for layer in _contract("layers")["layers"] for m in layer.split("|")}


def _packages() -> list[str]:
    """Dotted names of every package of the tree (folders with ``__init__.py``)."""
    found = []
    for init in INSTALL_ROOT.rglob("__init__.py"):
        rel = init.parent.relative_to(INSTALL_ROOT)
        if rel.parts and not NOT_SOURCE & set(rel.parts) and "__pycache__" not in rel.parts:
            found.append(".".join(rel.parts))
    return sorted(found)


def _lint(root: Path) -> subprocess.CompletedProcess[str]:
    """import-linter on the tree at ``root`` with that tree's pyproject.toml (a fresh
    interpreter: the packages are found under ``root``, not where this one imported them)."""
    code = ("import sys; from importlinter.cli import lint_imports; "
            "sys.exit(lint_imports(config_filename='pyproject.toml', no_cache=True))")
    env = {**os.environ, "PYTHONPATH": str(root)}
    return subprocess.run([sys.executable, "-c", code], cwd=root, env=env,
                          capture_output=True, text=True, timeout=120)


def test_the_layer_contracts_are_kept() -> None:
    r = _lint(INSTALL_ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "Contracts: 2 kept, 0 broken" in r.stdout


def test_the_layer_check_fails_on_a_service_importing_a_tool(tmp_path: Path) -> None:
    """The same contracts on a copy of the tree in which the localizer imports the demo
    and hw_sim the extractor: both broken (so the check above can fail)."""
    for top in _importlinter()["root_packages"]:
        for src in (INSTALL_ROOT / top).rglob("*.py"):
            dest = tmp_path / src.relative_to(INSTALL_ROOT)
            dest.parent.mkdir(parents=True, exist_ok=True)
            dest.write_bytes(src.read_bytes())
    (tmp_path / "pyproject.toml").write_bytes(PYPROJECT.read_bytes())
    (tmp_path / "services" / "localizer" / "bad.py").write_text(
        "from services.demo import cli\n", encoding="utf-8")
    (tmp_path / "hw_sim" / "bad.py").write_text(
        "import services.extractor.core\n", encoding="utf-8")
    r = _lint(tmp_path)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "Contracts: 0 kept, 2 broken" in r.stdout
    assert "services.localizer.bad -> services.demo" in r.stdout
    assert "hw_sim.bad -> services.extractor.core" in r.stdout


def test_every_package_has_a_layer() -> None:
    layered = _layer_modules()
    roots = set(_importlinter()["root_packages"])
    missing = []
    for pkg in _packages():
        top, _, rest = pkg.partition(".")
        if top not in roots:
            continue  # tests, deploy (no code)
        # a top-level package is layered as a whole, except services (its subpackages)
        name = pkg if top == "services" else top
        if name != "services" and not any(name == m or name.startswith(m + ".") for m in layered):
            missing.append(name)
    assert not missing, f"packages without a layer in pyproject.toml: {sorted(set(missing))}"


def test_developing_md_shows_the_contract_layers() -> None:
    text = DEVELOPING.read_text(encoding="utf-8")
    block = re.search(r"```layers\n(.*?)```", text, re.S)
    assert block, "docs/DEVELOPING.md has no ```layers block"
    shown = [line.strip() for line in block.group(1).splitlines() if line.strip()]
    assert shown == [s.strip() for s in _contract("layers")["layers"]]


def test_developing_md_has_one_line_for_every_package() -> None:
    text = DEVELOPING.read_text(encoding="utf-8")
    layout = text.split("## Layout", 1)[1].split("\n## ", 1)[0]
    listed = re.findall(r"^- `([\w/]+)/`:", layout, re.M)
    packages = [p.replace(".", "/") for p in _packages()]
    assert sorted(listed) == sorted(set(listed)), "a package listed twice"
    assert set(packages) <= set(listed), f"not in docs/DEVELOPING.md: {sorted(set(packages) - set(listed))}"
    assert set(listed) <= set(packages), f"not packages: {sorted(set(listed) - set(packages))}"
