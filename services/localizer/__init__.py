"""EKF localizer (the paper's Section 3 and Appendix B) and EKF-SLAM, as pure cores.

Modules:
- :mod:`.model`: vehicle geometry, state layout, noise as ``std**2`` with units.
- :mod:`.ekf`: pure ``predict`` / ``observe`` / ``gate`` / ``update`` functions.
- :mod:`.association`: nearest-neighbour data association with ambiguity rejection.
- :mod:`.core`: the :class:`~services.localizer.core.Localizer` class (time passed in).
- :mod:`.slam`: EKF-SLAM by state augmentation with partitioned updates.
"""
