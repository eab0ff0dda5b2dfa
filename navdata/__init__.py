"""Logged datasets: readers of their files on disk and the ground truth read off them.

Below both ``hw_sim/`` (which replays a dataset as sensor traffic) and ``services/``
(the map builder, the extractor's real-data evaluation, the scorers): a dataset is not
a detail of any one tool. :mod:`navdata.acfr` reads the layout of
``data/acfr-carpark-2001``; :mod:`navdata.groundtruth` turns its RTK GPS track into
the laser pose's heading. (Named ``navdata``, not ``datasets``: a top-level
``datasets`` package would collide with Hugging Face's, which PyPI installs widely.)
"""
