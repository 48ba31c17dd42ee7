"""A swarm's certificates: one CA, and a certificate and key for each identity
(docs/security.md).

Made with the ``cryptography`` package (X.509 and ECDSA P-256 keys, which rustls, Zenoh's
TLS, accepts), not by shelling out to ``openssl``: no external tool, the same result
everywhere, and errors as Python exceptions.  Pure files: no Zenoh here.

Every file holding a private key is created readable by its owner only (0600), in a
directory of mode 0700; certificates are 0644.
"""

from __future__ import annotations

import datetime as _dt
import ipaddress
import os
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

__all__ = ["CertAuthority", "write_private", "write_public", "make_dir_private",
           "common_name_of", "DEFAULT_DAYS"]

DEFAULT_DAYS = 365


def make_dir_private(path: Path) -> None:
    """Create ``path`` (and parents) with mode 0700 for the last level."""
    path.mkdir(parents=True, exist_ok=True, mode=0o700)
    os.chmod(path, 0o700)


def write_private(path: Path, data: bytes) -> None:
    """Write a key file readable by its owner only (0600 from its creation on)."""
    _write_mode(path, data, 0o600)


def write_public(path: Path, data: bytes) -> None:
    """Write a certificate (public: 0644)."""
    _write_mode(path, data, 0o644)


def _write_mode(path: Path, data: bytes, mode: int) -> None:
    """Write ``data`` to a file that has ``mode`` from its creation on (whatever the umask
    or an older file's mode)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    try:
        os.fchmod(fd, mode)
        os.write(fd, data)
    finally:
        os.close(fd)


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM,
                             serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def common_name_of(cert_pem: bytes) -> str:
    """The subject's common name of a PEM certificate."""
    cert = x509.load_pem_x509_certificate(cert_pem)
    attrs = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(attrs[0].value) if attrs else ""


@dataclass
class CertAuthority:
    """A self-signed CA that signs the swarm's certificates."""

    key: ec.EllipticCurvePrivateKey
    cert: x509.Certificate

    @classmethod
    def create(cls, name: str = "swarm CA", days: int = DEFAULT_DAYS) -> CertAuthority:
        key = ec.generate_private_key(ec.SECP256R1())
        subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name),
                             x509.NameAttribute(NameOID.ORGANIZATION_NAME, "swarm-shapes")])
        now = _dt.datetime.now(_dt.UTC)
        cert = (x509.CertificateBuilder()
                .subject_name(subject).issuer_name(subject)
                .public_key(key.public_key())
                .serial_number(x509.random_serial_number())
                .not_valid_before(now - _dt.timedelta(minutes=5))
                .not_valid_after(now + _dt.timedelta(days=days))
                .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
                .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True,
                                             crl_sign=True, content_commitment=False,
                                             key_encipherment=False, data_encipherment=False,
                                             key_agreement=False, encipher_only=False,
                                             decipher_only=False), critical=True)
                .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()),
                               critical=False)
                .sign(key, hashes.SHA256()))
        return cls(key, cert)

    @classmethod
    def load(cls, cert_path: Path, key_path: Path) -> CertAuthority:
        key = serialization.load_pem_private_key(Path(key_path).read_bytes(), None)
        if not isinstance(key, ec.EllipticCurvePrivateKey):
            raise ValueError(f"{key_path}: not an EC private key")
        return cls(key, x509.load_pem_x509_certificate(Path(cert_path).read_bytes()))

    def cert_pem(self) -> bytes:
        return self.cert.public_bytes(serialization.Encoding.PEM)

    def key_pem(self) -> bytes:
        return _key_pem(self.key)

    def issue(self, common_name: str, days: int = DEFAULT_DAYS, server: bool = False,
              addresses: list[str] | None = None) -> tuple[bytes, bytes]:
        """A new key and a certificate for ``common_name`` (PEM bytes: cert, key).

        Every certificate may authenticate a client (mutual TLS); ``server`` adds the
        server role and a subjectAltName for each of ``addresses`` (IP addresses or DNS
        names: a client checks the hub's certificate against the address it dials).
        """
        key = ec.generate_private_key(ec.SECP256R1())
        now = _dt.datetime.now(_dt.UTC)
        usages = [ExtendedKeyUsageOID.CLIENT_AUTH] + (
            [ExtendedKeyUsageOID.SERVER_AUTH] if server else [])
        b = (x509.CertificateBuilder()
             .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)]))
             .issuer_name(self.cert.subject)
             .public_key(key.public_key())
             .serial_number(x509.random_serial_number())
             .not_valid_before(now - _dt.timedelta(minutes=5))
             .not_valid_after(now + _dt.timedelta(days=days))
             .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
             .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=False,
                                          crl_sign=False, content_commitment=False,
                                          key_encipherment=False, data_encipherment=False,
                                          key_agreement=False, encipher_only=False,
                                          decipher_only=False), critical=True)
             .add_extension(x509.ExtendedKeyUsage(usages), critical=False)
             .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(
                 self.key.public_key()), critical=False))
        if server:
            names: list[x509.GeneralName] = []
            for a in addresses or []:
                try:
                    names.append(x509.IPAddress(ipaddress.ip_address(a)))
                except ValueError:
                    names.append(x509.DNSName(a))
            if names:
                b = b.add_extension(x509.SubjectAlternativeName(names), critical=False)
        cert = b.sign(self.key, hashes.SHA256())
        return cert.public_bytes(serialization.Encoding.PEM), _key_pem(key)
