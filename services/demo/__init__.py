"""``natnav demo``: the paper's trial, live: hw_sim and the natnav services as separate
processes over Zenoh, scored against ground truth, with the paper's figures.

Modules: :mod:`~services.demo.cli` (the command), :mod:`~services.demo.run` (the
phases), :mod:`~services.demo.stack` (the processes), :mod:`~services.demo.collect`
(the demo's Zenoh client), :mod:`~services.demo.mapping` (map of the mapping run).
The run is recorded and reported as ``natnav report`` does
(:mod:`services.recorder.report`, :mod:`services.scoring.metrics`,
:mod:`services.scoring.figures`).
"""

from __future__ import annotations

from services.demo.cli import cli

__all__ = ["cli"]
