"""The bus's certificates: a CA and the certificates it signs (EC P-256 keys, ECDSA with
SHA-256, PEM files, keys unencrypted and mode 0600), for a mesh of routers (``stacklsh
bus-credentials --mesh``) and for the TLS tests and benchmarks. Each certificate serves both
ends of a link (a router's listens and connects with the same), so it is for TLS server and
client authentication alike; what Zenoh's TLS (rustls) asks of them: docs/SECURITY.md,
"Certificates".
"""

from __future__ import annotations

import datetime
import ipaddress
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from stacklsh.io import write_atomic

#: what a certificate's key may do: a CA's signs certificates (and revocation lists), an end's signs its TLS handshakes
_CA_USAGE = x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False, data_encipherment=False,
                          key_agreement=False, key_cert_sign=True, crl_sign=True, encipher_only=False, decipher_only=False)
_END_USAGE = x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False, data_encipherment=False,
                           key_agreement=False, key_cert_sign=False, crl_sign=False, encipher_only=False, decipher_only=False)


def _name(common_name: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def _alternative_name(san: str) -> x509.GeneralName:
    kind, _, value = san.partition(":")
    if kind == "DNS" and value:
        return x509.DNSName(value)
    if kind == "IP":
        return x509.IPAddress(ipaddress.ip_address(value))
    raise ValueError(f"a subject alternative name is DNS:NAME or IP:ADDRESS, not {san!r}")


def _signed(subject: x509.Name, key: ec.EllipticCurvePrivateKey, issuer: x509.Name, issuer_key: ec.EllipticCurvePrivateKey,
            days: int, extensions: list[tuple[x509.ExtensionType, bool]]) -> x509.Certificate:
    """A certificate of ``subject``'s ``key``, valid from now for ``days``, with ``extensions``
    (each with whether it is critical) and the key identifiers, signed by ``issuer_key``."""
    now = datetime.datetime.now(datetime.UTC)
    builder = (x509.CertificateBuilder().subject_name(subject).issuer_name(issuer).public_key(key.public_key())
               .serial_number(x509.random_serial_number()).not_valid_before(now).not_valid_after(now + datetime.timedelta(days=days))
               .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
               .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(issuer_key.public_key()), critical=False))
    for extension, critical in extensions:
        builder = builder.add_extension(extension, critical=critical)
    return builder.sign(issuer_key, hashes.SHA256())


def _write(folder: Path, name: str, certificate: x509.Certificate, key: ec.EllipticCurvePrivateKey) -> tuple[Path, Path]:
    """``{name}.pem`` and ``{name}-key.pem`` (mode 0600) in ``folder``; returns (certificate, key)."""
    certificate_file, key_file = folder / f"{name}.pem", folder / f"{name}-key.pem"
    write_atomic(key_file, key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()), mode=0o600)
    write_atomic(certificate_file, certificate.public_bytes(serialization.Encoding.PEM))
    return certificate_file, key_file


def make_ca(folder: Path, name: str = "ca", days: int = 2) -> Path:
    """A self-signed CA in ``folder`` (made if missing), common name ``stacklsh-{name}``:
    ``{name}.pem`` and ``{name}-key.pem``; returns the certificate."""
    folder.mkdir(parents=True, exist_ok=True)
    key = ec.generate_private_key(ec.SECP256R1())
    subject = _name(f"stacklsh-{name}")
    certificate = _signed(subject, key, subject, key, days, [(x509.BasicConstraints(ca=True, path_length=None), True), (_CA_USAGE, True)])
    return _write(folder, name, certificate, key)[0]


def make_certificate(folder: Path, name: str, sans: list[str], ca: str = "ca", days: int = 2) -> tuple[Path, Path]:
    """``{name}.pem`` (common name ``name``, subject alternative names ``sans`` such as
    ``DNS:localhost`` or ``IP:10.0.0.1``, for TLS servers and clients) signed by the CA ``{ca}``
    of ``folder``, and its key ``{name}-key.pem``; returns (certificate, key)."""
    names = x509.SubjectAlternativeName([_alternative_name(san) for san in sans])
    issuer = x509.load_pem_x509_certificate((folder / f"{ca}.pem").read_bytes())
    issuer_key = serialization.load_pem_private_key((folder / f"{ca}-key.pem").read_bytes(), password=None)
    key = ec.generate_private_key(ec.SECP256R1())
    usage = x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH])
    certificate = _signed(_name(name), key, issuer.subject, issuer_key, days,
                          [(x509.BasicConstraints(ca=False, path_length=None), True), (_END_USAGE, True), (usage, False), (names, False)])
    return _write(folder, name, certificate, key)
