"""The frame ledger: counts at both ends of every HIL test, written for the harness.

Each test records, per transport, the valid frames it put on the bus, the frames the
receiver decoded, the bad frames it injected and the rejections counted; the session
writes the totals to the JSON file named by ``NATNAV_HIL_FRAMES`` (the harness and
``natnav hil --json`` read it). Only valid frames enter ``frames_sent`` and
``frames_decoded``, so a lossless run has them equal.
"""

from __future__ import annotations

import json
import threading
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

#: Environment variable naming the ledger file.
LEDGER_ENV = "NATNAV_HIL_FRAMES"


@dataclass
class LedgerEntry:
    """Counts of one test on one transport; ``rate_hz`` is the achieved send rate and
    ``steer_one_sample_old`` the odometry messages paired with the previous sample's
    steering (the gateway's pairing window was exceeded); ``trial`` the pose errors of
    the shortened trial (``peak_pos_m``, ``rms_pos_m``, ``peak_heading_deg``,
    ``rms_heading_deg``, ...; only on the ``trial`` entry)."""

    test: str
    transport: str
    frames_sent: int
    frames_decoded: int
    bad_frames_sent: int = 0
    bad_frames_rejected: int = 0
    rate_hz: float | None = None
    steer_one_sample_old: int = 0
    trial: dict[str, float] | None = None


@dataclass
class Ledger:
    """All entries of one pytest session (thread-safe append)."""

    entries: list[LedgerEntry] = field(default_factory=list)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def record(self, entry: LedgerEntry) -> None:
        """Add one test's counts."""
        with self._lock:
            self.entries.append(entry)

    def summary(self) -> dict[str, Any]:
        """Return totals (``frames_sent``, ``frames_decoded``, ``transports``), the trial's
        pose errors per transport (``trial``) and the entries."""
        with self._lock:
            entries = list(self.entries)
        return {
            "transports": sorted({e.transport for e in entries}),
            "frames_sent": sum(e.frames_sent for e in entries),
            "frames_decoded": sum(e.frames_decoded for e in entries),
            "bad_frames_sent": sum(e.bad_frames_sent for e in entries),
            "bad_frames_rejected": sum(e.bad_frames_rejected for e in entries),
            "steer_one_sample_old": sum(e.steer_one_sample_old for e in entries),
            "trial": {e.transport: dict(e.trial) for e in entries if e.trial is not None},
            "entries": [asdict(e) for e in entries],
        }

    def write(self, path: Path) -> None:
        """Write :meth:`summary` as JSON (atomically: temp file then rename)."""
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(self.summary(), indent=2) + "\n")
        tmp.replace(path)


#: The session's ledger (one pytest process runs one session).
LEDGER = Ledger()
