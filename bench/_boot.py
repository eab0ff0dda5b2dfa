"""The one preamble of every ``bench/*.py``: import it first, before numpy and the project.

    import _boot  # noqa: F401  (bench/_boot.py: one BLAS thread, the checkout on sys.path)

Run as a script (``python bench/NAME.py``), ``sys.path[0]`` is ``bench/``, whose
``protocol.py`` and ``hw_sim.py`` would shadow the packages of the same name; with the
checkout also on ``PYTHONPATH`` the shadowing wins anyway (bench/faults.py used to break
so). This module therefore:

- takes ``bench/`` off ``sys.path`` and puts the checkout first, so ``import protocol``
  is the package wherever the bench is started from and whatever ``PYTHONPATH`` says;
- sets BLAS/OpenMP to one thread (``setdefault``: a caller's value wins) before numpy
  loads: a bench measures one process on one core, and the services a bench starts
  inherit the same environment, so runs on a shared 2-core machine compare.

Loaded by file from a test (``importlib.util.spec_from_file_location``), register this
module as ``sys.modules["_boot"]`` first (tests/test_faults.py does).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

BENCH_DIR = Path(__file__).resolve().parent
REPO_ROOT = BENCH_DIR.parent

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != BENCH_DIR]
if not sys.path or Path(sys.path[0] or ".").resolve() != REPO_ROOT:
    sys.path.insert(0, str(REPO_ROOT))
