"""Scoring localization on real data: ``natnav eval acfr`` (see :mod:`.cli`)."""
