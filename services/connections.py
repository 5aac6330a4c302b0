"""Connection strings for the three buses, parsed and opened in one place.

- CAN: python-can ``INTERFACE:CHANNEL`` (``socketcan:vcan0``, ``virtual:qhil``,
  ``pcan:PCAN_USBBUS1``, ... any interface python-can supports, except
  ``udp_multicast``, which would leave loopback).
- Zenoh: an endpoint ``tcp/127.0.0.1:7447`` (or ``tls/...``); ``listen`` makes
  this process the one that listens there, otherwise it connects.  A Zenoh
  JSON5 config file (TLS, credentials, access control) may be given instead
  or in addition; qhil then only adds what the file leaves out, and refuses a
  file that enables multicast scouting.
- MAVLink: any pymavlink connection string (``udpout:127.0.0.1:14550``,
  ``udpin:127.0.0.1:14551``, ``/dev/ttyUSB0,57600``, ``tcp:127.0.0.1:5760``).

Every bad string fails at start-up with one :class:`ConfigError` line saying what to fix.
"""
from __future__ import annotations

import json
import os
import re
from pathlib import Path


class ConfigError(ValueError):
    """A connection string or config file that cannot be used; the message says what to fix."""


_LOOPBACK = re.compile(r"^(tcp|tls|udp|quic)/(127\.\d+\.\d+\.\d+|localhost|\[::1\]):(\d+)$")


def parse_can(spec: str) -> tuple[str, str]:
    """(interface, channel) from ``INTERFACE:CHANNEL``."""
    import can
    if not isinstance(spec, str) or ":" not in spec:
        raise ConfigError(f"--can {spec!r}: expected INTERFACE:CHANNEL, e.g. socketcan:vcan0 or virtual:qhil")
    interface, channel = spec.split(":", 1)
    if interface == "udp_multicast":
        raise ConfigError("--can udp_multicast is not allowed: it sends beyond loopback; use socketcan or virtual")
    if interface not in can.interfaces.VALID_INTERFACES:
        raise ConfigError(f"--can {spec!r}: unknown python-can interface {interface!r}; "
                          f"known: {', '.join(sorted(can.interfaces.VALID_INTERFACES))}")
    if not channel:
        raise ConfigError(f"--can {spec!r}: empty channel")
    return interface, channel


def open_can(spec: str, fd: bool = True, receive_own_messages: bool = False):
    """An open python-can bus for ``INTERFACE:CHANNEL``; a clear error if it cannot be opened."""
    import can
    interface, channel = parse_can(spec)
    kwargs = {"interface": interface, "channel": channel, "fd": fd}
    if interface == "virtual":
        kwargs["receive_own_messages"] = receive_own_messages
    try:
        return can.Bus(**kwargs)
    except (OSError, can.CanError, ValueError) as exc:
        raise ConfigError(f"--can {spec}: cannot open: {exc}") from None


def check_zenoh_endpoint(endpoint: str, allow_remote: bool = False) -> str:
    """Validate a Zenoh endpoint; only loopback unless ``allow_remote``."""
    if not isinstance(endpoint, str) or "/" not in endpoint:
        raise ConfigError(f"--zenoh {endpoint!r}: expected an endpoint such as tcp/127.0.0.1:7447")
    if not allow_remote and not _LOOPBACK.match(endpoint):
        raise ConfigError(f"--zenoh {endpoint}: only loopback endpoints (tcp/127.0.0.1:PORT) are allowed "
                          "unless --zenoh-allow-remote is given")
    return endpoint


def zenoh_config(endpoint: str | None, listen: bool, config_file: str | None = None, allow_remote: bool = False):
    """A ``zenoh.Config`` that stays on loopback: peer mode, no multicast scouting, no gossip.

    ``endpoint`` None: a session with no listener and no peers (the embedded,
    in-process default).  ``listen`` True: listen on ``endpoint``, else connect to it.
    """
    import zenoh
    if config_file:
        path = Path(config_file)
        try:
            cfg = zenoh.Config.from_file(str(path))
        except Exception as exc:  # zenoh raises its own error types
            raise ConfigError(f"--zenoh-config {config_file}: cannot load: {exc}") from None
        try:
            multicast = json.loads(cfg.get_json("scouting/multicast/enabled"))
        except Exception:
            multicast = None
        if multicast is True:
            raise ConfigError(f"--zenoh-config {config_file}: scouting/multicast/enabled is true; "
                              "it must be false on these machines")
    else:
        cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps("peer"))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("scouting/gossip/enabled", "false")
    if endpoint is None:
        cfg.insert_json5("listen/endpoints", "[]")
        cfg.insert_json5("connect/endpoints", "[]")
    else:
        check_zenoh_endpoint(endpoint, allow_remote)
        cfg.insert_json5("listen/endpoints", json.dumps([endpoint] if listen else []))
        cfg.insert_json5("connect/endpoints", json.dumps([] if listen else [endpoint]))
    return cfg


def open_zenoh(endpoint: str | None, listen: bool, config_file: str | None = None, allow_remote: bool = False):
    """An open Zenoh session (use it as a context manager so its threads end)."""
    import zenoh
    cfg = zenoh_config(endpoint, listen, config_file, allow_remote)
    try:
        return zenoh.open(cfg)
    except Exception as exc:
        raise ConfigError(f"--zenoh {endpoint}: cannot open a session: {exc}") from None


def check_mavlink(spec: str, allow_remote: bool = False) -> str:
    """Validate a pymavlink connection string: UDP/TCP on loopback only unless ``allow_remote``."""
    if not isinstance(spec, str) or not spec:
        raise ConfigError("--mavlink: empty connection string; e.g. udpout:127.0.0.1:14550")
    m = re.match(r"^(udpout|udpin|udp|tcp|tcpin|udpbcast):([^:]+):(\d+)$", spec)
    if m:
        if m.group(1) == "udpbcast":
            raise ConfigError(f"--mavlink {spec}: broadcast leaves loopback; use udpout:127.0.0.1:PORT")
        host = m.group(2)
        if not allow_remote and not (host.startswith("127.") or host == "localhost"):
            raise ConfigError(f"--mavlink {spec}: only 127.0.0.1 is allowed unless --mavlink-allow-remote is given")
        if not 0 < int(m.group(3)) < 65536:
            raise ConfigError(f"--mavlink {spec}: port out of range")
        return spec
    if spec.startswith("/dev/") or re.match(r"^COM\d+", spec):
        return spec
    raise ConfigError(f"--mavlink {spec!r}: expected udpout:127.0.0.1:PORT, udpin:127.0.0.1:PORT, "
                      "tcp:127.0.0.1:PORT or a serial device such as /dev/ttyUSB0,57600")


def open_mavlink(spec: str, system_id: int, component_id: int, allow_remote: bool = False):
    """An open pymavlink connection speaking MAVLink 2."""
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil
    check_mavlink(spec, allow_remote)
    device = spec.split(",")[0]
    baud = int(spec.split(",")[1]) if "," in spec else 57600
    try:
        return mavutil.mavlink_connection(device, baud=baud, source_system=system_id,
                                          source_component=component_id, dialect="common")
    except Exception as exc:
        raise ConfigError(f"--mavlink {spec}: cannot open: {exc}") from None
