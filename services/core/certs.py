"""A lab certificate authority and one certificate per identity, as PEM bytes (no files, no shell).

Identities are the services' names with ``/`` as ``-`` (``plant``, ``controller-mrac``,
``precomp-pre``), plus ``operator`` (``adaptlab get/set``, foxglove), ``supervisor`` (``up``'s
watch: its events on ``run/supervisor``) and ``router`` (the only
server certificate: its SAN lists the addresses clients dial, which TLS checks on connect).
The router's access control (services/core/acl.py) matches the certificates' common names.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

CA = "ca"
ROUTER = "router"
OPERATOR = "operator"
SUPERVISOR = "supervisor"  # `up`: watches the run and puts run/supervisor (the operator puts nothing)
DAYS = 365


@dataclass(frozen=True)
class Pem:
    cert: bytes
    key: bytes


def identity(service: str) -> str:
    """The certificate common name of a service (``controller/mrac`` -> ``controller-mrac``)."""
    return service.replace("/", "-")


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "adaptlab"),
                      x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _san(hosts: Iterable[str]) -> x509.SubjectAlternativeName:
    names: list[x509.GeneralName] = []
    for h in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            names.append(x509.DNSName(h))
    return x509.SubjectAlternativeName(names)


def make_ca(cn: str = "adaptlab lab CA", days: int = DAYS) -> Pem:
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.UTC)
    cert = (x509.CertificateBuilder()
            .subject_name(_name(cn)).issuer_name(_name(cn))
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                         content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False,
                                         encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))
    return Pem(cert.public_bytes(serialization.Encoding.PEM), _key_pem(key))


def issue(ca: Pem, cn: str, hosts: Sequence[str] = (), days: int = DAYS) -> Pem:
    """A certificate for ``cn`` signed by ``ca``; with ``hosts`` it is also a server certificate."""
    ca_cert = x509.load_pem_x509_certificate(ca.cert)
    ca_key = serialization.load_pem_private_key(ca.key, password=None)
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.UTC)
    usages = [ExtendedKeyUsageOID.CLIENT_AUTH] + ([ExtendedKeyUsageOID.SERVER_AUTH] if hosts else [])
    b = (x509.CertificateBuilder()
         .subject_name(_name(cn)).issuer_name(ca_cert.subject)
         .public_key(key.public_key()).serial_number(x509.random_serial_number())
         .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
         .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
         .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=False, crl_sign=False,
                                      content_commitment=False, key_encipherment=False,
                                      data_encipherment=False, key_agreement=True,
                                      encipher_only=False, decipher_only=False), critical=True)
         .add_extension(x509.ExtendedKeyUsage(usages), critical=False)
         .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_cert.public_key()),
                        critical=False))
    if hosts:
        b = b.add_extension(_san(hosts), critical=False)
    cert = b.sign(ca_key, hashes.SHA256())
    return Pem(cert.public_bytes(serialization.Encoding.PEM), _key_pem(key))


def lab_certs(identities: Iterable[str], hosts: Sequence[str] = ("127.0.0.1", "localhost")
              ) -> dict[str, Pem]:
    """``{"ca": ..., "router": ..., identity: ...}``: everything one deployment needs."""
    ca = make_ca()
    out = {CA: ca, ROUTER: issue(ca, ROUTER, hosts)}
    for ident in identities:
        if ident in out:
            raise ValueError(f"identity {ident!r} is reserved or given twice")
        out[ident] = issue(ca, ident)
    return out


def write_certs(directory: Path, certs: dict[str, Pem]) -> list[Path]:
    """``<id>.pem`` and ``<id>.key`` per entry, keys mode 0600 (``ca.key`` signs new identities:
    copy only ``ca.pem``, a host's own pair and nothing else to each host)."""
    directory.mkdir(parents=True, exist_ok=True)
    written = []
    for ident, pem in certs.items():
        cert = directory / f"{ident}.pem"
        cert.write_bytes(pem.cert)
        key = directory / f"{ident}.key"
        key.touch(mode=0o600)
        key.chmod(0o600)  # touch keeps the mode of an existing file
        key.write_bytes(pem.key)
        written += [cert, key]
    return written
