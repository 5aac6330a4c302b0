"""Bad security configuration fails at start-up with exit code 2 and one line saying what to fix.

Zenoh config files (missing or non-PEM certificate, unreadable key, multicast
on, a remote endpoint, TLS roles without their files, half credentials, a bad
password dictionary) and MAVLink signing keys, as a user would give them to
``qhil navigator`` / ``qhil run``.  The expected words name the key or file to fix.
"""
from __future__ import annotations

import subprocess
import sys

import pytest

from tls_certs import make_pki

TLS = "transport: {link: {tls: {%s}}}"
CASES = {
    "multicast": ("{scouting: {multicast: {enabled: true}}}", [], "scouting/multicast/enabled is true"),
    "remote listen": ('{listen: {endpoints: ["tcp/0.0.0.0:7447"]}}', [], "tcp/0.0.0.0:7447"),
    "missing cert": ("{%s}" % TLS % 'root_ca_certificate: "nope/ca.pem"', [], "nope/ca.pem: cannot read"),
    "key is a folder": ("{%s}" % TLS % 'listen_private_key: "pki"', [], "listen_private_key pki: cannot read"),
    "key not PEM": ("{%s}" % TLS % 'listen_private_key: "pki/ca.pem"', [], "not a PEM private key"),
    "cert not PEM": ("{%s}" % TLS % 'listen_certificate: "pki/server.key"', [], "not a PEM certificate"),
    "tls listen, no cert": ("{}", ["--zenoh", "tls/127.0.0.1:7447", "--listen"], "needs transport/link/tls/listen_certificate"),
    "tls connect, no CA": ("{}", ["--zenoh", "tls/127.0.0.1:7447"], "needs transport/link/tls/root_ca_certificate"),
    "cert without mtls": ("{%s}" % TLS % 'root_ca_certificate: "pki/ca.pem", connect_certificate: "pki/client.pem", '
                          'connect_private_key: "pki/client.key"', ["--zenoh", "tls/127.0.0.1:7447"], "enable_mtls"),
    "user, no password": ('{transport: {auth: {usrpwd: {user: "nav"}}}}', [], "needs both user and password"),
    "bad dictionary": ('{transport: {auth: {usrpwd: {dictionary_file: "users.txt"}}}}', [], "line 2: expected user:password"),
    "unknown key": ("{bogus: 1}", [], "unknown field `bogus`"),
}


@pytest.fixture
def folder(tmp_path):
    make_pki(tmp_path / "pki")
    (tmp_path / "users.txt").write_text("nav:secret\njust-a-name\n")
    return tmp_path


def qhil(argv, cwd):
    p = subprocess.run([sys.executable, "-m", "services.cli.app", *argv], capture_output=True, text=True, timeout=60, cwd=cwd)
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    return p.returncode, lines, p.stderr


@pytest.mark.parametrize("name", list(CASES))
def test_bad_zenoh_config_one_line(name, folder):
    text, extra, words = CASES[name]
    (folder / "z.json5").write_text(text)
    rc, lines, err = qhil(["navigator", "--can", "virtual:x", "--zenoh-config", "z.json5", *extra], folder)
    assert rc == 2 and len(lines) == 1, err
    assert words in lines[0] and "z.json5" in lines[0], lines[0]


def test_missing_zenoh_config_file(folder):
    rc, lines, err = qhil(["cold-atom", "--zenoh-config", "absent.json5"], folder)
    assert rc == 2 and len(lines) == 1 and "absent.json5: no such file" in lines[0], err


def test_tls_endpoint_without_config_file(folder):
    rc, lines, err = qhil(["altimeter", "--zenoh", "tls/127.0.0.1:7447"], folder)
    assert rc == 2 and len(lines) == 1 and "needs a --zenoh-config" in lines[0], err


@pytest.mark.parametrize("argv,words", [
    (["run", "--mavlink-signing-key", "/nonexistent/key"], "cannot read"),
    (["run", "--mavlink", "", "--mavlink-signing-key", "key"], "needs a --mavlink output"),
    (["run", "--mavlink-signing-key", "short"], "expected exactly 32 raw bytes or 64 hexadecimal digits"),
], ids=["missing", "no output", "short"])
def test_bad_run_signing_key_one_line(argv, words, folder):
    (folder / "key").write_text("ab" * 32)
    (folder / "short").write_text("ab" * 20)
    rc, lines, err = qhil(argv, folder)
    assert rc == 2 and len(lines) == 1 and words in lines[0], err
