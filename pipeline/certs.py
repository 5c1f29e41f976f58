"""``flapstitch certs DIR``: a development certificate authority and the identities of the air–ground link.

Writes ``ca.pem`` (and ``ca-key.pem``), then for each identity ``NAME.pem`` and ``NAME-key.pem``: ``ground``
(the ground router), ``airborne`` (the relay's router) and ``viewer`` (a map viewer), each signed by the CA,
with the name as common name (what the routers' access-control lists match) and as DNS name, plus the
addresses given (a router's certificate must name the address its peers dial, or they refuse it).
"""
from __future__ import annotations

import datetime as dt
import ipaddress
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from pipeline.errors import UserError

IDENTITIES = ("ground", "airborne", "viewer")
DEFAULT_ADDRESSES = ("127.0.0.1", "10.200.0.1", "10.200.0.2")  # loopback, and the link test's veth pair
VALID_DAYS = 365


def _name(common_name: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "flapstitch development"),
                      x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def _write_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
    path.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                       serialization.NoEncryption()))
    path.chmod(0o600)


def make_certs(folder: str, addresses: list[str] | None = None, days: int = VALID_DAYS, *,
               force: bool = False) -> list[Path]:
    """Write the CA and one certificate per identity into ``folder``; returns the files written. An existing
    CA is replaced only with ``force``: every router and viewer that trusts it would be locked out."""
    out = Path(folder)
    if (out / "ca.pem").exists() and not force:
        raise UserError(f"{folder} already holds a CA (ca.pem); --force makes a new one, after which every "
                        "certificate made from the old one must be copied again")
    try:
        ips = [ipaddress.ip_address(a) for a in (addresses or DEFAULT_ADDRESSES)]
    except ValueError as exc:
        raise UserError(f"--address: {exc}; give IP addresses, e.g. --address 192.168.1.10") from None
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"cannot create {folder}: {exc.strerror}") from None
    now = dt.datetime.now(dt.timezone.utc)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = (x509.CertificateBuilder().subject_name(_name("flapstitch development CA"))
          .issuer_name(_name("flapstitch development CA")).public_key(ca_key.public_key())
          .serial_number(x509.random_serial_number()).not_valid_before(now - dt.timedelta(minutes=5))
          .not_valid_after(now + dt.timedelta(days=days))
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                       content_commitment=False, key_encipherment=False, data_encipherment=False,
                                       key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
          .sign(ca_key, hashes.SHA256()))
    (out / "ca.pem").write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    _write_key(out / "ca-key.pem", ca_key)
    written = [out / "ca.pem", out / "ca-key.pem"]
    for name in IDENTITIES:
        key = ec.generate_private_key(ec.SECP256R1())
        alt = [x509.DNSName(name), x509.DNSName("localhost")] + [x509.IPAddress(ip) for ip in ips]
        cert = (x509.CertificateBuilder().subject_name(_name(name)).issuer_name(ca.subject)
                .public_key(key.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.SubjectAlternativeName(alt), critical=False)
                # routers both accept (server) and dial (client) links with the same identity
                .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                      ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
                .sign(ca_key, hashes.SHA256()))
        (out / f"{name}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        _write_key(out / f"{name}-key.pem", key)
        written += [out / f"{name}.pem", out / f"{name}-key.pem"]
    return written
