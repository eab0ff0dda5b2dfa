"""Scoring of localization runs, for every tool: one run record, one scorer, one figure
set, one offline replay loop (docs/scoring.md).

- :mod:`.metrics`: :class:`~.metrics.RunRecord`, :func:`~.metrics.score` and the
  metrics table :data:`~.metrics.METRICS` (pure);
- :mod:`.figures`: the paper's figures of a scored run (matplotlib);
- :mod:`.replay`: a run's sensor data through the extractor and localizer cores into a
  run record (pure).

Its layer sits below the tools that use it (demo, eval, recorder, HIL) and above the
services it drives (pyproject.toml, ``[tool.importlinter]``).
"""
