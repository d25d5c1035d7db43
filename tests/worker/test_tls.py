"""The bus's certificates (worker/tls.py), read back with cryptography: the CA signs them, they
name what they were made for, for as long as they were asked, for TLS servers and clients, and
nothing but their PEM files is written; a server and a client with them shake hands (mTLS,
Python's ssl module on loopback), and an end with a certificate of another CA is refused.
"""

from __future__ import annotations

import datetime
import ipaddress
import socket
import ssl
import threading

import pytest
from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
from cryptography.x509.verification import PolicyBuilder, Store

from worker.tls import make_ca, make_certificate

SANS = ["DNS:localhost", "DNS:router-0", "IP:127.0.0.1", "IP:::1"]


def certificate(path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def extension(cert: x509.Certificate, kind):
    return cert.extensions.get_extension_for_class(kind)


@pytest.fixture
def made(tmp_path):
    """(folder, the CA's certificate, router-0's certificate, router-0's key): a CA of 3 days and a certificate of 5 by it."""
    ca = make_ca(tmp_path, days=3)
    cert, key = make_certificate(tmp_path, "router-0", SANS, days=5)
    return tmp_path, ca, cert, key


def test_the_folder_holds_only_the_promised_pems_the_keys_the_owners_only(made):
    folder, ca, cert, key = made
    assert (ca, cert, key) == (folder / "ca.pem", folder / "router-0.pem", folder / "router-0-key.pem")
    assert sorted(p.name for p in folder.iterdir()) == ["ca-key.pem", "ca.pem", "router-0-key.pem", "router-0.pem"]
    for key_file in (folder / "ca-key.pem", key):
        assert key_file.stat().st_mode & 0o777 == 0o600


def test_the_ca_is_self_signed_for_signing_certificates(made):
    _, ca, _, _ = made
    authority = certificate(ca)
    authority.verify_directly_issued_by(authority)
    assert authority.subject == authority.issuer
    assert authority.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == "stacklsh-ca"
    constraints = extension(authority, x509.BasicConstraints)
    assert constraints.critical and constraints.value.ca
    usage = extension(authority, x509.KeyUsage)
    assert usage.critical and usage.value.key_cert_sign and usage.value.crl_sign and not usage.value.digital_signature
    assert authority.not_valid_after_utc - authority.not_valid_before_utc == datetime.timedelta(days=3)


def test_a_certificate_is_the_cas_and_names_its_hosts_for_tls_servers_and_clients(made):
    _, ca, cert, key = made
    authority, end = certificate(ca), certificate(cert)
    end.verify_directly_issued_by(authority)  # raises unless the CA's key signed it
    assert end.issuer == authority.subject
    assert end.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == "router-0"
    names = extension(end, x509.SubjectAlternativeName).value
    assert names.get_values_for_type(x509.DNSName) == ["localhost", "router-0"]
    assert names.get_values_for_type(x509.IPAddress) == [ipaddress.ip_address("127.0.0.1"), ipaddress.ip_address("::1")]
    now = datetime.datetime.now(datetime.UTC)
    assert end.not_valid_before_utc <= now < end.not_valid_after_utc
    assert end.not_valid_after_utc - end.not_valid_before_utc == datetime.timedelta(days=5)
    constraints = extension(end, x509.BasicConstraints)
    assert constraints.critical and not constraints.value.ca
    usage = extension(end, x509.KeyUsage)
    assert usage.critical and usage.value.digital_signature and not usage.value.key_cert_sign
    assert set(extension(end, x509.ExtendedKeyUsage).value) == {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH}
    private = serialization.load_pem_private_key(key.read_bytes(), password=None)
    assert isinstance(private, ec.EllipticCurvePrivateKey) and private.curve.name == "secp256r1"
    assert private.public_key() == end.public_key()


def test_a_web_pki_verifier_takes_a_certificate_as_a_server_of_each_name_and_as_a_client(made):
    """What rustls checks too: the chain to the CA as the trust root, the name, the key usages."""
    _, ca, cert, _ = made
    policy = PolicyBuilder().store(Store([certificate(ca)]))
    end = certificate(cert)
    for name in (x509.DNSName("localhost"), x509.DNSName("router-0"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))):
        policy.build_server_verifier(name).verify(end, [])
    policy.build_client_verifier().verify(end, [])
    with pytest.raises(x509.verification.VerificationError):
        policy.build_server_verifier(x509.DNSName("router-1")).verify(end, [])


def test_a_subject_alternative_name_neither_dns_nor_ip_is_refused(tmp_path):
    make_ca(tmp_path)
    with pytest.raises(ValueError, match="DNS:NAME or IP:ADDRESS"):
        make_certificate(tmp_path, "router-0", ["URI:https://router-0"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ca-key.pem", "ca.pem"]


def test_a_certificate_of_another_ca_of_the_same_name_fails_its_signature(tmp_path):
    ca = make_ca(tmp_path / "ours")
    make_ca(tmp_path / "theirs")
    theirs, _ = make_certificate(tmp_path / "theirs", "router-0", SANS)
    assert certificate(theirs).issuer == certificate(ca).subject
    with pytest.raises(InvalidSignature):
        certificate(theirs).verify_directly_issued_by(certificate(ca))


def handshake(ca, server: tuple, client: tuple, server_name: str) -> tuple:
    """A TLS handshake on loopback, the server asking for the client's certificate (mTLS), both
    trusting only ``ca`` and the client checking the server's name ``server_name``; returns
    (what the server saw: the common name of the client's certificate, or the error that
    ended it; what the client read, or its error)."""
    server_context = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH, cafile=str(ca))
    server_context.verify_mode = ssl.CERT_REQUIRED
    server_context.load_cert_chain(*map(str, server))
    client_context = ssl.create_default_context(ssl.Purpose.SERVER_AUTH, cafile=str(ca))
    client_context.load_cert_chain(*map(str, client))
    seen = []
    with socket.create_server(("127.0.0.1", 0)) as listener:
        listener.settimeout(10)

        def serve():
            try:
                conn, _ = listener.accept()
                with server_context.wrap_socket(conn, server_side=True) as tls:
                    seen.append(dict(field for rdn in tls.getpeercert()["subject"] for field in rdn)["commonName"])
                    tls.sendall(b"hello")
            except (ssl.SSLError, OSError) as e:
                seen.append(e)

        thread = threading.Thread(target=serve)
        thread.start()
        try:
            with socket.create_connection(listener.getsockname(), timeout=10) as sock, \
                    client_context.wrap_socket(sock, server_hostname=server_name) as tls:
                read = tls.recv(5)
        except (ssl.SSLError, OSError) as e:
            read = e
        finally:
            thread.join(10)
    return seen[0], read


@pytest.mark.parametrize("server_name", ["localhost", "127.0.0.1"])
def test_a_server_and_a_client_of_the_ca_shake_hands_with_mtls(tmp_path, server_name):
    ca = make_ca(tmp_path)
    router = make_certificate(tmp_path, "router-0", ["DNS:localhost", "IP:127.0.0.1"])
    client = make_certificate(tmp_path, "client", ["DNS:client"])
    assert handshake(ca, router, client, server_name) == ("client", b"hello")


def test_a_client_with_a_certificate_of_another_ca_is_refused(tmp_path):
    ca = make_ca(tmp_path / "ours")
    router = make_certificate(tmp_path / "ours", "router-0", ["IP:127.0.0.1"])
    make_ca(tmp_path / "theirs")
    client = make_certificate(tmp_path / "theirs", "client", ["DNS:client"])
    server_saw, client_read = handshake(ca, router, client, "127.0.0.1")
    assert isinstance(server_saw, ssl.SSLCertVerificationError), server_saw
    assert isinstance(client_read, ssl.SSLError), client_read


def test_a_server_not_named_by_its_certificate_is_refused(tmp_path):
    ca = make_ca(tmp_path)
    router = make_certificate(tmp_path, "router-0", ["DNS:router-0"])
    client = make_certificate(tmp_path, "client", ["DNS:client"])
    server_saw, client_read = handshake(ca, router, client, "localhost")
    assert isinstance(client_read, ssl.SSLCertVerificationError) and "match" in str(client_read), client_read
    assert isinstance(server_saw, ssl.SSLError), server_saw
