"""``natnav certs``: a private certificate authority and TLS certificates for Zenoh.

Makes, in one directory (PEM files, keys readable by the owner only):

- ``ca.pem`` / ``ca-key.pem``: the private CA (self-signed, ``CA:TRUE``, path length 0).
  Keep ``ca-key.pem`` off the vehicle once the certificates are made.
- ``router.pem`` / ``router-key.pem``: the router's server certificate
  (``serverAuth``), with the subject alternative names given by ``--host``
  (default ``localhost`` and ``127.0.0.1``).
- ``<name>.pem`` / ``<name>-key.pem`` for each client: a client certificate
  (``clientAuth``) whose common name is ``<name>``. The Zenoh access-control
  subjects in ``deploy/zenoh/secure/router.json5`` match these common names:
  ``natnav-vehicle`` (the on-vehicle services, full rights) and ``natnav-operator``
  (off-vehicle read-only clients) by default.

Keys are ECDSA P-256 in PKCS#8, which rustls (Zenoh's TLS) accepts. The pure part,
:func:`make_ca` / :func:`make_leaf`, takes the validity start as an argument; only
:func:`cli` reads the clock and writes files. ``docs/security.md`` gives the
equivalent openssl commands.

:func:`security_warnings` (pure) and :func:`config_warnings` (reads a Zenoh JSON5
file) say what is insecure about a router config, for ``natnav router`` to print at
start: plain tcp reachable from the network, TLS without client certificates, no
access control.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from protocol.errors import DataError
from services.runtime.command import entry_point
from services.runtime.config import ArgumentParser

#: Common name of the CA certificate.
CA_COMMON_NAME = "natnav private CA"
#: Common name of the router's server certificate.
ROUTER_COMMON_NAME = "natnav-router"
#: Client certificates made by default: on-vehicle services and a read-only operator.
DEFAULT_CLIENTS = ("natnav-vehicle", "natnav-operator")
#: Host names / addresses the router certificate is valid for by default.
DEFAULT_HOSTS = ("localhost", "127.0.0.1")
#: Default validity of every certificate, days.
DEFAULT_VALID_DAYS = 825


@dataclass(frozen=True)
class Issued:
    """A certificate with its private key."""

    cert: x509.Certificate
    key: ec.EllipticCurvePrivateKey

    def cert_pem(self) -> bytes:
        """The certificate, PEM."""
        return self.cert.public_bytes(serialization.Encoding.PEM)

    def key_pem(self) -> bytes:
        """The private key, unencrypted PKCS#8 PEM."""
        return self.key.private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.PKCS8,
            serialization.NoEncryption(),
        )


def _name(common_name: str) -> x509.Name:
    return x509.Name([
        x509.NameAttribute(NameOID.ORGANIZATION_NAME, "natnav"),
        x509.NameAttribute(NameOID.COMMON_NAME, common_name),
    ])


def make_ca(not_before: dt.datetime, valid_days: int = DEFAULT_VALID_DAYS) -> Issued:
    """A self-signed CA certificate valid from ``not_before`` for ``valid_days`` days."""
    key = ec.generate_private_key(ec.SECP256R1())
    name = _name(CA_COMMON_NAME)
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(not_before)
        .not_valid_after(not_before + dt.timedelta(days=valid_days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True, content_commitment=False, key_encipherment=False,
                data_encipherment=False, key_agreement=False, key_cert_sign=True,
                crl_sign=True, encipher_only=False, decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    return Issued(cert, key)


def make_leaf(
    ca: Issued,
    common_name: str,
    *,
    server: bool,
    hosts: Sequence[str] = (),
    not_before: dt.datetime,
    valid_days: int = DEFAULT_VALID_DAYS,
) -> Issued:
    """An end-entity certificate signed by ``ca``.

    Args:
        ca: the issuing CA.
        common_name: subject CN (the access-control subject of a client).
        server: True for a server certificate (``serverAuth``), False for a client
            one (``clientAuth``).
        hosts: DNS names or IP addresses put in the subject alternative names; a
            client certificate gets its common name as a DNS name when empty.
        not_before: start of validity (UTC).
        valid_days: validity, days.
    """
    key = ec.generate_private_key(ec.SECP256R1())
    sans: list[x509.GeneralName] = []
    for host in hosts or ((common_name,) if not server else ()):
        try:
            sans.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            sans.append(x509.DNSName(host))
    usage = ExtendedKeyUsageOID.SERVER_AUTH if server else ExtendedKeyUsageOID.CLIENT_AUTH
    builder = (
        x509.CertificateBuilder()
        .subject_name(_name(common_name))
        .issuer_name(ca.cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(not_before)
        .not_valid_after(not_before + dt.timedelta(days=valid_days))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True, content_commitment=False, key_encipherment=False,
                data_encipherment=False, key_agreement=False, key_cert_sign=False,
                crl_sign=False, encipher_only=False, decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.ExtendedKeyUsage([usage]), critical=False)
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(ca.key.public_key()), critical=False
        )
    )
    if sans:
        builder = builder.add_extension(x509.SubjectAlternativeName(sans), critical=False)
    return Issued(builder.sign(ca.key, hashes.SHA256()), key)


_LOOPBACK_HOSTS = ("localhost", "::1")


def _is_loopback(host: str) -> bool:
    if host in _LOOPBACK_HOSTS:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _split_endpoint(endpoint: str) -> tuple[str, str]:
    """(protocol, host) of a Zenoh endpoint such as ``tls/0.0.0.0:7448#iface=eth0``."""
    proto, _, rest = endpoint.partition("/")
    addr = rest.split("#", 1)[0].split("?", 1)[0]
    if addr.startswith("["):
        host = addr[1:addr.find("]")]
    else:
        host = addr.rsplit(":", 1)[0] if ":" in addr else addr
    return proto, host


def security_warnings(
    listen_endpoints: Sequence[str], *, access_control: bool, mtls: bool
) -> list[str]:
    """What a router listening on ``listen_endpoints`` lets in that it should not.

    Empty when every off-host endpoint is TLS (or QUIC) with client certificates and
    access control is on; loopback-only listeners raise no warning.
    """
    out: list[str] = []
    exposed = False
    for ep in listen_endpoints:
        proto, host = _split_endpoint(ep)
        if proto in ("unixsock-stream", "vsock") or _is_loopback(host):
            continue
        exposed = True
        if proto not in ("tls", "quic"):
            out.append(f"{ep}: plain {proto} reachable from the network, no encryption, "
                       "no authentication")
        elif not mtls:
            out.append(f"{ep}: TLS without client certificates (enable_mtls is off): "
                       "anyone may connect")
    if exposed and not access_control:
        out.append("access_control is off: a client may publish sensor data and poses, "
                   "and command set_pose")
    return out


def _endpoint_list(value: object) -> list[str]:
    if isinstance(value, list):
        return [str(v) for v in value]
    if isinstance(value, dict):  # per-mode form {router: [...], peer: [...]}
        return [str(v) for v in value.get("router", [])]
    return []


def config_warnings(path: str | Path, listen: Sequence[str] = ()) -> list[str]:
    """:func:`security_warnings` of a Zenoh JSON5 router config (``listen`` overrides
    its endpoints, as ``natnav router --listen`` does). ``path`` is found as the session
    finds it (:func:`services.runtime.config.resolve_zenoh_config`)."""
    import json

    import zenoh

    from services.runtime.config import resolve_zenoh_config

    cfg = zenoh.Config.from_file(str(resolve_zenoh_config(path)))

    def get(key: str) -> object:
        try:
            return json.loads(cfg.get_json(key))
        except Exception:  # noqa: BLE001 - a key absent from the file reads as unset
            return None

    endpoints = list(listen) or _endpoint_list(get("listen/endpoints"))
    return security_warnings(endpoints, access_control=bool(get("access_control/enabled")),
                             mtls=bool(get("transport/link/tls/enable_mtls")))


def _write(path: Path, data: bytes, *, private: bool) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600 if private else 0o644)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def write_bundle(
    out_dir: Path,
    *,
    clients: Sequence[str] = DEFAULT_CLIENTS,
    hosts: Sequence[str] = DEFAULT_HOSTS,
    valid_days: int = DEFAULT_VALID_DAYS,
    now: dt.datetime | None = None,
) -> dict[str, Path]:
    """Make the CA, the router certificate and one certificate per client in ``out_dir``.

    Returns a map of file role (``ca``, ``router``, ``router-key``, ``<client>``,
    ``<client>-key``, ``ca-key``) to path.
    """
    start = (now or dt.datetime.now(dt.UTC)) - dt.timedelta(minutes=5)  # clock skew margin
    out_dir.mkdir(parents=True, exist_ok=True)
    ca = make_ca(start, valid_days)
    paths: dict[str, Path] = {}

    def save(role: str, issued: Issued) -> None:
        paths[role] = out_dir / f"{role}.pem"
        paths[f"{role}-key"] = out_dir / f"{role}-key.pem"
        _write(paths[role], issued.cert_pem(), private=False)
        _write(paths[f"{role}-key"], issued.key_pem(), private=True)

    save("ca", ca)
    save("router", make_leaf(ca, ROUTER_COMMON_NAME, server=True, hosts=hosts,
                             not_before=start, valid_days=valid_days))
    for client in clients:
        if not client or "/" in client or client in ("ca", "router"):
            raise ValueError(f"bad client name {client!r}")
        save(client, make_leaf(ca, client, server=False, not_before=start,
                               valid_days=valid_days))
    return paths


@entry_point("certs")
def cli(argv: list[str]) -> int:
    """``natnav certs -o DIR [--client NAME ...] [--host H ...] [--days N]``."""
    parser = ArgumentParser(
        prog="natnav certs",
        description="Make a private CA, a router (server) certificate and client "
                    "certificates for Zenoh TLS with mutual authentication.",
    )
    parser.add_argument("-o", "--out", type=Path, required=True, help="output directory")
    parser.add_argument("--client", action="append", default=None, metavar="NAME",
                        help="client common name (repeatable; default: "
                             f"{', '.join(DEFAULT_CLIENTS)})")
    parser.add_argument("--host", action="append", default=None, metavar="HOST",
                        help="router DNS name or IP (repeatable; default: "
                             f"{', '.join(DEFAULT_HOSTS)})")
    parser.add_argument("--days", type=int, default=DEFAULT_VALID_DAYS, help="validity, days")
    parser.add_argument("--force", action="store_true", help="overwrite an existing CA")
    args = parser.parse_args(argv)
    if (args.out / "ca.pem").exists() and not args.force:
        sys.stderr.write(f"natnav certs: {args.out / 'ca.pem'} exists; use --force to replace\n")
        return 1
    try:
        paths = write_bundle(args.out, clients=args.client or DEFAULT_CLIENTS,
                             hosts=args.host or DEFAULT_HOSTS, valid_days=args.days)
    except ValueError as exc:
        sys.stderr.write(f"natnav certs: {exc}\n")
        return 2
    except OSError as exc:
        raise DataError(f"cannot write the certificates: {exc.strerror or exc}",
                        where=str(exc.filename or args.out)) from None
    for role, path in paths.items():
        sys.stdout.write(f"{role:>24}  {path}\n")
    sys.stdout.write("Keep ca-key.pem off the vehicle; give each client only its own key.\n")
    return 0
