"""Landmark map: SQLite + R*Tree store (:mod:`.store`), building from ground-truth runs
(:mod:`.build`), the ``natnav map`` command (:mod:`.cli`) and the Zenoh map service
(:mod:`.node`)."""
