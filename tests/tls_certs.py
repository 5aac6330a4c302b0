"""Throwaway X.509 material for the Zenoh TLS tests, made with the ``cryptography`` package.

:func:`make_pki` writes, under a folder: a CA (``ca.pem``, ``ca.key``), a server
certificate for ``localhost`` and ``127.0.0.1`` (``server.pem``, ``server.key``),
a client certificate signed by the same CA (``client.pem``, ``client.key``) and a
second, unrelated CA with a client certificate of its own (``rogue-ca.pem``,
``rogue.pem``, ``rogue.key``) for the cases that must be refused.  Keys are
EC P-256, PKCS#8 PEM; certificates are valid from an hour ago for a day.
"""
from __future__ import annotations

import datetime as dt
import ipaddress
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID


def _key():
    return ec.generate_private_key(ec.SECP256R1())


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _write(folder: Path, stem: str, cert: x509.Certificate, key=None) -> None:
    (folder / f"{stem}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    if key is not None:
        (folder / f"{stem}.key").write_bytes(key.private_bytes(serialization.Encoding.PEM,
                                                               serialization.PrivateFormat.PKCS8,
                                                               serialization.NoEncryption()))


def _ca(cn: str):
    key = _key()
    now = dt.datetime.now(dt.timezone.utc)
    cert = (x509.CertificateBuilder().subject_name(_name(cn)).issuer_name(_name(cn)).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(hours=1)).not_valid_after(now + dt.timedelta(days=1))
            .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                         content_commitment=False, key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))
    return cert, key


def _leaf(ca_cert, ca_key, cn: str, server: bool, ips: tuple[str, ...] = ("127.0.0.1",)):
    key = _key()
    now = dt.datetime.now(dt.timezone.utc)
    b = (x509.CertificateBuilder().subject_name(_name(cn)).issuer_name(ca_cert.subject).public_key(key.public_key())
         .serial_number(x509.random_serial_number())
         .not_valid_before(now - dt.timedelta(hours=1)).not_valid_after(now + dt.timedelta(days=1))
         .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
         .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH if server
                                               else ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
         .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False))
    if server:
        b = b.add_extension(x509.SubjectAlternativeName([x509.DNSName("localhost")]
                                                        + [x509.IPAddress(ipaddress.ip_address(a)) for a in ips]),
                            critical=False)
    else:
        b = b.add_extension(x509.SubjectAlternativeName([x509.DNSName(cn)]), critical=False)
    return b.sign(ca_key, hashes.SHA256()), key


def make_pki(folder: Path) -> Path:
    """Write the CA, server, client and rogue material into ``folder``; returns ``folder``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    ca, ca_key = _ca("qhil test CA")
    _write(folder, "ca", ca, ca_key)
    _write(folder, "server", *_leaf(ca, ca_key, "localhost", server=True))
    _write(folder, "client", *_leaf(ca, ca_key, "qhil-navigator", server=False))
    rogue_ca, rogue_key = _ca("rogue CA")
    _write(folder, "rogue-ca", rogue_ca, rogue_key)
    _write(folder, "rogue", *_leaf(rogue_ca, rogue_key, "rogue", server=False))
    return folder


def make_host_pki(folder: Path, nav_ips: tuple[str, ...]) -> Path:
    """The certificates of a three-host rig (services/zenoh-configs/hosts/): a CA, the navigator host's router
    certificate for ``nav_ips`` (its link addresses, and 127.0.0.1), the IMU and cold-atom hosts' routers'
    client certificates (``nav-host``, ``imu-host``, ``ca-host``), and a rogue CA's client (``rogue``)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    ca, ca_key = _ca("qhil rig CA")
    _write(folder, "ca", ca, ca_key)
    _write(folder, "nav-host", *_leaf(ca, ca_key, "nav-host", server=True, ips=("127.0.0.1", *nav_ips)))
    for host in ("imu-host", "ca-host"):
        _write(folder, host, *_leaf(ca, ca_key, host, server=False))
    rogue_ca, rogue_key = _ca("rogue CA")
    _write(folder, "rogue", *_leaf(rogue_ca, rogue_key, "imu-host", server=False))
    return folder
