"""The openssl steps of docs/security.md make certificates the secure router accepts."""

from __future__ import annotations

import re
import shutil
import subprocess
from collections.abc import Callable
from contextlib import ExitStack
from pathlib import Path

import pytest
import zenoh

from protocol.paths import INSTALL_ROOT
from tests.test_security import Net

DOC = INSTALL_ROOT / "docs" / "security.md"


def _openssl_block() -> str:
    text = DOC.read_text()
    m = re.search(r"<!-- openssl-steps -->\s*```bash\n(.*?)```\s*<!-- /openssl-steps -->",
                  text, re.S)
    assert m, "docs/security.md lost its openssl block"
    return m.group(1)


def test_openssl_steps_make_working_certificates(
    tmp_path: Path, free_port: Callable[[], int]
) -> None:
    assert shutil.which("openssl"), "openssl is needed for this test"
    certs = tmp_path / "certs"
    certs.mkdir()
    proc = subprocess.run(["bash", "-c", _openssl_block()], cwd=certs, capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert {p.name for p in certs.iterdir()} == {
        "ca.pem", "ca-key.pem", "router.pem", "router-key.pem", "natnav-vehicle.pem",
        "natnav-vehicle-key.pem", "natnav-operator.pem", "natnav-operator-key.pem"}
    with ExitStack() as stack:
        net = Net(certs, free_port(), free_port(), stack)
        net.tls_client("natnav-operator")  # accepted
        with pytest.raises(zenoh.ZError):
            net.tls_client(None)  # still mutual: no certificate, no entry
