"""Record, replay, view and report: MCAP recordings and the Foxglove bridge.

- :mod:`.channels`: which MCAP channel a Zenoh key is written to (pure).
- :mod:`.foxglove_map`: natnav messages -> Foxglove-schema messages (pure).
- :mod:`.mcapio`: crash-safe MCAP writer and a lenient reader of (possibly cut) files.
- :mod:`.record`, :mod:`.replay`, :mod:`.view`, :mod:`.report`: the ``natnav``
  subcommands (``cli(argv) -> int``).
- The scores and figures are :mod:`services.scoring.metrics` and
  :mod:`services.scoring.figures`, shared with the demo, the eval and the HIL trial.
"""
