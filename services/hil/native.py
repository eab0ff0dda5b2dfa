"""The native vcan path: find or create ``vcan0`` on a kernel that has SocketCAN.

On a kernel with CAN support (``CONFIG_CAN_VCAN``), a user creates the interface once::

    sudo modprobe vcan
    sudo ip link add dev vcan0 type vcan
    sudo ip link set up vcan0

:func:`ensure_vcan` does the same when run as root, and reports whether it worked; on a
kernel without CAN (``Error: Unknown device type.``) it returns False and ``natnav hil``
falls back to the QEMU guest.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

#: The interface the HIL suite uses.
VCAN_NAME = "vcan0"
#: ``/sys/class/net/<if>/type`` of a CAN interface (ARPHRD_CAN).
ARPHRD_CAN = 280


def vcan_present(name: str = VCAN_NAME, sys_net: Path = Path("/sys/class/net")) -> bool:
    """True when network interface ``name`` exists and is a CAN interface."""
    try:
        return int((sys_net / name / "type").read_text().strip()) == ARPHRD_CAN
    except (OSError, ValueError):
        return False


def vcan_up(name: str = VCAN_NAME, sys_net: Path = Path("/sys/class/net")) -> bool:
    """True when CAN interface ``name`` exists and is administratively up."""
    try:
        flags = int((sys_net / name / "flags").read_text().strip(), 16)
    except (OSError, ValueError):
        return False
    return vcan_present(name, sys_net) and bool(flags & 0x1)  # IFF_UP


def _run(argv: list[str]) -> bool:
    if shutil.which(argv[0]) is None:
        return False
    return subprocess.run(argv, capture_output=True, check=False).returncode == 0


def ensure_vcan(name: str = VCAN_NAME) -> bool:
    """Make ``name`` exist and be up, if this kernel and user can; return True if it is.

    Without root it only reports whether the interface is already usable. As root it
    runs ``modprobe vcan``, ``ip link add dev <name> type vcan`` and
    ``ip link set up <name>``; each may fail (no module on this kernel), which is
    reported as False, never raised.
    """
    if vcan_up(name):
        return True
    if os.geteuid() != 0:
        return False
    if not vcan_present(name):
        _run(["modprobe", "vcan"])
        _run(["ip", "link", "add", "dev", name, "type", "vcan"])
    if vcan_present(name):
        _run(["ip", "link", "set", "up", name])
    return vcan_up(name)
