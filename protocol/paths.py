"""Where natnav finds the files it reads at run time: the one definition for every package.

Every default path of a command points into the installed tree, next to the code: the
Zenoh configs, launch profiles and systemd units (``deploy/``), the DBC and vehicle
profiles (``protocol/``), the scenarios (``hw_sim/scenarios/``) and the ACFR runs
(``navdata/acfr-carpark-2001``, the ``data/acfr-carpark-2001`` folder of the checkout).
The wheel ships all of them (``tests/test_packaging.py`` checks), so a default works the
same from a checkout and from an installed wheel. Nothing here reads the environment or
reaches outside the tree (never into ``../shared``).
"""

from __future__ import annotations

from pathlib import Path

#: The folder holding natnav's top-level packages (``protocol/``, ``services/``,
#: ``deploy/``, ...): the checkout in development (editable install), ``site-packages``
#: when installed from the wheel. Relative paths in configs (``deploy/zenoh/peer.json5``)
#: are taken from here.
INSTALL_ROOT = Path(__file__).resolve().parent.parent
#: Folder of the protocol package's data files (DBC, vehicle profiles).
PROTOCOL_DIR = INSTALL_ROOT / "protocol"
#: Deployment files: ``zenoh/``, ``profiles/``, ``systemd/``.
DEPLOY_DIR = INSTALL_ROOT / "deploy"
#: The Zenoh session and router configs (``peer``, ``client``, ``router``, ``secure/``).
ZENOH_CONFIG_DIR = DEPLOY_DIR / "zenoh"
#: The launch profiles of ``natnav launch``.
PROFILE_DIR = DEPLOY_DIR / "profiles"
#: The ACFR car-park runs shipped with natnav (see its README for attribution).
DATA_DIR = INSTALL_ROOT / "navdata" / "acfr-carpark-2001"


def checkout_root() -> Path | None:
    """The checkout natnav runs from (a development install), or None when it runs from
    an installed wheel: the tree holds ``pyproject.toml`` and ``tests/`` only in a checkout.
    For developer tools that need the checkout itself (``natnav hil`` runs its
    ``tests/hil`` with its ``.venv``); no command's default may depend on it."""
    if (INSTALL_ROOT / "pyproject.toml").is_file() and (INSTALL_ROOT / "tests").is_dir():
        return INSTALL_ROOT
    return None
