"""Sensor and vehicle calibration from runs with RTK GPS (``natnav calibrate``).

The fitting cores (:mod:`.odometry`, :mod:`.laser`, :mod:`.noise`) are pure functions of
arrays (:class:`.logs.SensorLogs`); :mod:`.core` runs them per run and jointly,
:mod:`.outputs` writes the vehicle profile, the localizer's noise and the simulator's
sensor block, and :mod:`.cli` is the command. docs/calibration.md describes every
estimate and shows the values fitted on data/acfr-carpark-2001.
"""
