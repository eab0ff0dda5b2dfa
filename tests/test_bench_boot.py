"""bench/_boot.py is every bench's one preamble ([1/8] D7/D8): each ``bench/*.py`` imports
it first, and then starts from any folder with the checkout on PYTHONPATH too (bench/
holds protocol.py and hw_sim.py, which shadowed the packages: bench/faults.py broke so)."""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest

from protocol.paths import INSTALL_ROOT

BENCH = INSTALL_ROOT / "bench"
SCRIPTS = sorted(p for p in BENCH.glob("*.py") if p.name != "_boot.py")


def test_every_bench_imports_the_boot_module_first() -> None:
    assert len(SCRIPTS) >= 10
    for path in SCRIPTS:
        body = [n for n in ast.parse(path.read_text()).body
                if not (isinstance(n, ast.Expr) and isinstance(n.value, ast.Constant))]
        imports = [n for n in body if not (isinstance(n, ast.ImportFrom) and n.module == "__future__")]
        first = imports[0]
        assert isinstance(first, ast.Import) and first.names[0].name == "_boot", path.name
        text = path.read_text()
        assert "sys.path.insert" not in text.split("\ndef ", 1)[0], f"{path.name} repeats the preamble"
        assert "NUM_THREADS" not in text, f"{path.name} sets BLAS threads itself"


@pytest.mark.parametrize("name", ["faults", "protocol", "hw_sim"])
def test_a_bench_named_like_a_package_starts_with_the_checkout_on_pythonpath(
        name: str, tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(INSTALL_ROOT), str(BENCH)])}
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        env.pop(var, None)
    p = subprocess.run([sys.executable, str(BENCH / f"{name}.py"), "--help"], cwd=BENCH, env=env,
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "usage" in p.stdout.lower()
    q = subprocess.run(
        [sys.executable, "-c",
         "import sys, os; sys.path.insert(0, sys.argv[1]); import _boot, protocol; "
         "print(protocol.__file__, os.environ['OPENBLAS_NUM_THREADS'])", str(BENCH)],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert q.returncode == 0, q.stderr[-2000:]
    where, threads = q.stdout.split()
    assert Path(where).resolve() == (INSTALL_ROOT / "protocol" / "__init__.py").resolve()
    assert threads == "1"
