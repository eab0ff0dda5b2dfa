"""Locations of files shipped inside the project (no environment, no ``../shared``)."""

from __future__ import annotations

from pathlib import Path

#: Root of the source tree (the folder holding ``protocol/``).
REPO_ROOT = Path(__file__).resolve().parent.parent
#: The ACFR car-park runs shipped with natnav (see its README for attribution).
DATA_DIR = REPO_ROOT / "data" / "acfr-carpark-2001"
#: Folder of this package's data files (DBC, vehicle profiles).
PROTOCOL_DIR = Path(__file__).resolve().parent
