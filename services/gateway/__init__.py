"""The sensor gateway: CAN odometry and LMS laser scans in, natnav messages out.

Pure ingest cores (no I/O, no clock: stamps are arguments):

- :class:`~services.gateway.can_ingest.CanIngest`: CAN frames -> :class:`Odometry`.
- :class:`~services.gateway.laser_ingest.LaserIngest`: LMS byte stream or UDP
  datagrams -> :class:`LaserScan`.
- :class:`~services.gateway.backoff.Backoff`: the reconnection delay policy.

The I/O lives in :mod:`services.gateway.links` (python-can bus, serial port, UDP
socket, each reconnecting with backoff) and :mod:`services.gateway.node` (the Zenoh
service, ``natnav gateway``). See ``docs/gateway.md``.
"""

from services.gateway.backoff import Backoff
from services.gateway.can_ingest import CanIngest
from services.gateway.ingest import IngestResult, best_stamp_ns
from services.gateway.laser_ingest import LaserIngest

__all__ = ["Backoff", "CanIngest", "IngestResult", "LaserIngest", "best_stamp_ns"]
