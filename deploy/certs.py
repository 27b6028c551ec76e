"""``setloc certs``: the certificates of a TLS deployment — a CA, the router's, one per role.

Every session of a TLS deployment shows a certificate signed by the CA (mutual TLS); its common name
is its role, which the router's access control (``deploy/zenoh/router-tls.json5``) maps to what it
may do. The router's certificate names the addresses and host names clients dial (subject
alternative names: a client checks the one it connected to). Keys are ECDSA P-256 in PKCS#8 PEM,
readable by their owner only. The CA key stays in the folder to sign more: keep it off the hosts.
"""

from __future__ import annotations

import datetime
import ipaddress
import os
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

#: Roles and the processes that take them (``Service.role``).
ROLES = {
    "sensor": "the feeder (simulator or receiver replay): sensor streams and the map",
    "estimator": "positioner, horizon, predictor, integrity monitor, CPF: fixes, poses, integrity",
    "worker": "SIVIA workers: answer horizon jobs",
    "viewer": "recorder, launcher and command-line tools: read streams, query poses and status",
}


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _write(path: Path, key: ec.EllipticCurvePrivateKey, cert: x509.Certificate) -> None:
    path.with_suffix(".pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    key_path = path.with_suffix(".key")
    key_path.unlink(missing_ok=True)
    fd = os.open(key_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)  # never readable by others
    with os.fdopen(fd, "wb") as fh:
        fh.write(
            key.private_bytes(
                serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
            )
        )


def _alt_name(name: str) -> x509.GeneralName:
    try:
        return x509.IPAddress(ipaddress.ip_address(name))
    except ValueError:
        return x509.DNSName(name)


def make_certs(
    out: str | Path,
    router_names: list[str],
    roles: list[str] | None = None,
    days: int = 365,
    ca_name: str = "setloc deployment CA",
) -> Path:
    """Write ``ca.pem``/``ca.key``, ``router.pem``/``.key`` (valid for ``router_names``) and one
    ``<role>.pem``/``.key`` per role (default :data:`ROLES`) into ``out``; return it."""
    if not router_names:
        raise ValueError("give at least one address or host name the router is dialled at")
    roles = list(ROLES) if roles is None else roles
    for role in roles:  # all checked before anything is written
        if role in ("ca", "router") or not role.replace("-", "").replace("_", "").isalnum():
            raise ValueError(f"{role!r} is not a role name (letters, digits, '-', '_'; not ca or router)")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    now = datetime.datetime.now(datetime.UTC)
    start, end = now - datetime.timedelta(minutes=5), now + datetime.timedelta(days=days)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = (
        x509.CertificateBuilder()
        .subject_name(_name(ca_name))
        .issuer_name(_name(ca_name))
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                key_cert_sign=True,
                crl_sign=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .sign(ca_key, hashes.SHA256())
    )
    _write(out / "ca", ca_key, ca)

    def leaf(cn: str, usage: list[x509.ObjectIdentifier], names: list[str]) -> None:
        key = ec.generate_private_key(ec.SECP256R1())
        builder = (
            x509.CertificateBuilder()
            .subject_name(_name(cn))
            .issuer_name(ca.subject)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(start)
            .not_valid_after(end)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.ExtendedKeyUsage(usage), critical=False)
        )
        if names:
            builder = builder.add_extension(
                x509.SubjectAlternativeName([_alt_name(n) for n in names]), critical=False
            )
        _write(out / cn, key, builder.sign(ca_key, hashes.SHA256()))

    # the router is dialled (server) and may dial other routers (client)
    leaf("router", [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH], router_names)
    for role in roles:
        leaf(role, [ExtendedKeyUsageOID.CLIENT_AUTH], [])
    return out
