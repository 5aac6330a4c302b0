"""Checks on a Zenoh JSON5 config file before a session is opened with it.

A ``--zenoh-config`` file carries what qhil does not set itself: TLS
(``transport/link/tls``), user/password authentication
(``transport/auth/usrpwd``) and access control (``access_control``); see
``services/zenoh-configs/README.md`` for worked examples.  Zenoh reports a bad
file late (a session that times out) or in many lines, so :func:`check_loaded`
finds the usual mistakes first and raises one :class:`ConfigError` line each:

- multicast scouting enabled (it would leave loopback);
- a listen or connect endpoint in the file that is not on loopback, unless
  remote endpoints are allowed explicitly (``--zenoh-allow-remote``);
- a certificate, key or password file that is missing, unreadable or not PEM;
- a ``tls/`` listen endpoint without a certificate and key, a ``tls/`` connect
  endpoint without a root CA, mutual TLS without the connecting side's
  certificate and key, or a connect certificate that would be ignored because
  ``enable_mtls`` is not set (Zenoh then sends no certificate at all);
- a user without a password (or the reverse), a password dictionary whose
  lines are not ``user:password``.
"""
from __future__ import annotations

import json
import re

from services.bus.common import ConfigError

TLS = "transport/link/tls"
USRPWD = "transport/auth/usrpwd"
_CERT_KEYS = ("root_ca_certificate", "listen_certificate", "connect_certificate")
_KEY_KEYS = ("listen_private_key", "connect_private_key")
LOOPBACK = re.compile(r"^(tcp|tls|udp|quic)/(127\.\d+\.\d+\.\d+|localhost|\[::1\]):(\d+)(#.*)?$")


def get(cfg, key: str):
    """The JSON value at ``key`` of a ``zenoh.Config`` (None when unset or unknown)."""
    try:
        return json.loads(cfg.get_json(key))
    except Exception:
        return None


def set_by_file(cfg, key: str) -> bool:
    """Whether ``cfg`` holds a value at ``key`` other than Zenoh's default."""
    import zenoh
    return get(cfg, key) != get(zenoh.Config(), key)


def endpoints(value) -> list[str]:
    """The endpoints of a ``listen/endpoints`` or ``connect/endpoints`` value (a list, or a dict by mode)."""
    if value is None:
        return []
    if isinstance(value, str):
        return [value]
    if isinstance(value, dict):
        return [e for v in value.values() for e in endpoints(v)]
    return [e for v in value for e in endpoints(v)]


def is_loopback(endpoint: str) -> bool:
    """True for ``tcp/127.0.0.1:PORT`` and the like (tcp, tls, udp, quic on 127.x, localhost or [::1])."""
    return bool(LOOPBACK.match(endpoint))


def _readable(where: str, key: str, path, kind: str) -> None:
    if not isinstance(path, str) or not path:
        raise ConfigError(f"{where}: {key} must be a file path")
    try:
        with open(path, "rb") as f:
            head = f.read(1 << 16)
    except OSError as exc:
        raise ConfigError(f"{where}: {key} {path}: cannot read: {exc.strerror}") from None
    if kind == "cert" and b"-----BEGIN CERTIFICATE-----" not in head:
        raise ConfigError(f"{where}: {key} {path}: not a PEM certificate (no BEGIN CERTIFICATE)")
    if kind == "key" and not re.search(rb"-----BEGIN (RSA |EC |ENCRYPTED )?PRIVATE KEY-----", head):
        raise ConfigError(f"{where}: {key} {path}: not a PEM private key (no BEGIN PRIVATE KEY)")
    if kind == "key" and b"ENCRYPTED PRIVATE KEY" in head:
        raise ConfigError(f"{where}: {key} {path}: the key is encrypted; Zenoh needs an unencrypted PEM key")


def check_loaded(cfg, where: str, allow_remote: bool = False) -> None:
    """Raise one :class:`ConfigError` line for the first problem in a loaded config file.

    ``where`` names the file in the message (``--zenoh-config FILE``).
    """
    if get(cfg, "scouting/multicast/enabled") is True:
        raise ConfigError(f"{where}: scouting/multicast/enabled is true; it must be false on these machines")
    listen = endpoints(get(cfg, "listen/endpoints")) if set_by_file(cfg, "listen/endpoints") else []
    connect = endpoints(get(cfg, "connect/endpoints"))
    for kind, eps in (("listen", listen), ("connect", connect)):
        for ep in eps:
            if not allow_remote and not is_loopback(ep):
                raise ConfigError(f"{where}: {kind}/endpoints has {ep}; only loopback endpoints (tcp/127.0.0.1:PORT) "
                                  "are allowed unless --zenoh-allow-remote is given")
    tls = get(cfg, TLS) or {}
    for key in _CERT_KEYS:
        if tls.get(key) is not None:
            _readable(where, f"{TLS}/{key}", tls[key], "cert")
    for key in _KEY_KEYS:
        if tls.get(key) is not None:
            _readable(where, f"{TLS}/{key}", tls[key], "key")
    usr = get(cfg, USRPWD) or {}
    if (usr.get("user") is None) != (usr.get("password") is None):
        raise ConfigError(f"{where}: {USRPWD} needs both user and password (one is missing)")
    if usr.get("dictionary_file") is not None:
        check_dictionary(where, usr["dictionary_file"])
    acl = get(cfg, "access_control") or {}
    if acl.get("enabled") and not acl.get("rules"):
        raise ConfigError(f"{where}: access_control is enabled with no rules")


def check_tls_roles(tls: dict, listen: list[str], connect: list[str], where: str) -> None:
    """The TLS settings each side needs for the ``tls/`` endpoints it uses (checked on the final endpoints)."""
    if any(e.startswith("tls/") for e in listen):
        for key in ("listen_certificate", "listen_private_key"):
            if tls.get(key) is None:
                raise ConfigError(f"{where}: a tls/ listen endpoint needs {TLS}/{key}")
        if tls.get("enable_mtls") and tls.get("root_ca_certificate") is None:
            raise ConfigError(f"{where}: enable_mtls on a listener needs {TLS}/root_ca_certificate "
                              "(the CA that signed the clients' certificates)")
    if any(e.startswith("tls/") for e in connect):
        if tls.get("root_ca_certificate") is None:
            raise ConfigError(f"{where}: a tls/ connect endpoint needs {TLS}/root_ca_certificate "
                              "(the CA that signed the listener's certificate)")
        has_cert = tls.get("connect_certificate") is not None or tls.get("connect_private_key") is not None
        if has_cert and not tls.get("enable_mtls"):
            raise ConfigError(f"{where}: {TLS}/connect_certificate is ignored unless {TLS}/enable_mtls is true")
        if tls.get("enable_mtls"):
            for key in ("connect_certificate", "connect_private_key"):
                if tls.get(key) is None:
                    raise ConfigError(f"{where}: enable_mtls on a connecting side needs {TLS}/{key}")


def check_dictionary(where: str, path) -> None:
    """A usrpwd dictionary file: readable, one ``user:password`` a line."""
    key = f"{USRPWD}/dictionary_file"
    if not isinstance(path, str) or not path:
        raise ConfigError(f"{where}: {key} must be a file path")
    try:
        with open(path, encoding="utf-8") as f:
            lines = f.read().splitlines()
    except OSError as exc:
        raise ConfigError(f"{where}: {key} {path}: cannot read: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{where}: {key} {path}: not UTF-8 text") from None
    for n, line in enumerate(lines, 1):
        if line.strip() and (":" not in line or not line.split(":", 1)[0] or not line.split(":", 1)[1]):
            raise ConfigError(f"{where}: {key} {path} line {n}: expected user:password")
    if not any(line.strip() for line in lines):
        raise ConfigError(f"{where}: {key} {path}: no user:password lines")
