"""Fixtures of the HIL contract suite: the transport, its link, the frame ledger.

Transports are chosen by ``NATNAV_HIL_TRANSPORT`` (comma-separated: ``socketcan``,
``slcan``). Unset, the suite runs ``slcan`` (a pty, available everywhere) plus
``socketcan`` when ``vcan0`` exists. On a host without vcan the socketcan half runs in
a QEMU guest started by ``tests/test_hil_harness.py``, which sets
``NATNAV_HIL_TRANSPORT=socketcan``; a requested transport that cannot be opened fails
the test, it is never skipped.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest

from services.hil.native import vcan_present
from tests.hil.ledger import LEDGER, LEDGER_ENV, Ledger
from tests.hil.links import CanLink, open_link
from tests.hil.profile import Profile, profile_for

TRANSPORT_ENV = "NATNAV_HIL_TRANSPORT"
IN_GUEST_ENV = "NATNAV_HIL_IN_GUEST"
KNOWN_TRANSPORTS = ("socketcan", "slcan")


def selected_transports() -> list[str]:
    """The transports this run covers (see the module docstring)."""
    raw = os.environ.get(TRANSPORT_ENV, "").strip()
    if not raw:
        return ["slcan", "socketcan"] if vcan_present() else ["slcan"]
    names = [n.strip() for n in raw.split(",") if n.strip()]
    unknown = [n for n in names if n not in KNOWN_TRANSPORTS]
    if unknown:
        raise pytest.UsageError(f"{TRANSPORT_ENV}: unknown transport(s) {unknown}")
    return names


def in_guest() -> bool:
    """True inside the harness's QEMU guest (it sets ``NATNAV_HIL_IN_GUEST=1``)."""
    return os.environ.get(IN_GUEST_ENV) == "1"


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    if "transport" in metafunc.fixturenames:
        metafunc.parametrize("transport", selected_transports())


@pytest.fixture
def link(transport: str, tmp_path: Path) -> Iterator[CanLink]:
    """An open link of the transport under test; a missing vcan0 fails the test."""
    if transport == "socketcan" and not vcan_present():
        pytest.fail(
            "transport socketcan requested but vcan0 does not exist: run `natnav hil` "
            "(it boots a guest when the kernel has no vcan) or create vcan0 as root"
        )
    opened = open_link(transport, tmp_path)
    try:
        yield opened
    finally:
        opened.close()


@pytest.fixture
def profile(transport: str) -> Profile:
    """Rates and lengths for this transport on this machine."""
    return profile_for(transport, in_guest())


@pytest.fixture
def ledger() -> Ledger:
    """The session's frame ledger (written at the end of the session)."""
    return LEDGER


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    path = os.environ.get(LEDGER_ENV)
    if path:
        LEDGER.write(Path(path))
