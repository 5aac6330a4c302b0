"""Connection strings for the three buses, parsed and opened in one place.

- CAN: python-can ``INTERFACE:CHANNEL`` (``socketcan:vcan0``, ``virtual:qhil``,
  ``pcan:PCAN_USBBUS1``, ... any interface python-can supports, except
  ``udp_multicast``, which would leave loopback).
- Zenoh: an endpoint ``tcp/127.0.0.1:7447`` (or ``tls/...``); ``listen`` makes
  this process the one that listens there, otherwise it connects.  A Zenoh
  JSON5 config file (TLS, credentials, access control; examples in
  ``services/zenoh-configs/``) may be given instead or in addition; qhil keeps
  what the file sets, turns scouting off, and refuses at start-up a file that
  enables multicast, names a non-loopback endpoint (unless allowed), or points
  at a missing or unreadable certificate, key or password file.
- MAVLink: any pymavlink connection string (``udpout:127.0.0.1:14550``,
  ``udpin:127.0.0.1:14551``, ``/dev/ttyUSB0,57600``, ``tcp:127.0.0.1:5760``);
  a loopback ``udpout`` socket is bound to 127.0.0.1 so that it takes no
  replies from other interfaces.  MAVLink 2 signing keys are read from a file
  (:func:`load_signing_key`).

Every bad string fails at start-up with one :class:`ConfigError` line saying what to fix.
"""
from __future__ import annotations

import json
import os
import re
from pathlib import Path

from services.bus import zenoh_security
from services.bus.common import ConfigError  # noqa: F401  (defined beside the start-up code; imported from here)


DEFAULT_ZENOH = "tcp/127.0.0.1:7447"
"""The Zenoh endpoint the services meet on unless told otherwise (loopback)."""
DEFAULT_MAVLINK = "udpout:127.0.0.1:14550"
"""Where ``qhil run`` sends its MAVLink unless told otherwise (loopback, the ground station's usual port)."""
DEFAULT_FOXGLOVE = "127.0.0.1:8765"
"""Where the Foxglove live view (``qhil view``, ``qhil run --foxglove``) serves unless told otherwise (loopback,
Foxglove's usual port)."""

CLIENT_CONNECT_TIMEOUT_MS = 30_000
"""How long a connecting session started before its router or listening peer keeps trying (ms)."""

_LOOPBACK = re.compile(r"^(tcp|tls|udp|quic)/(127\.\d+\.\d+\.\d+|localhost|\[::1\]):(\d+)$")
_LOOPBACK_HOST = re.compile(r"^(127\.\d{1,3}\.\d{1,3}\.\d{1,3}|localhost)$")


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


def check_can_interface(spec: str) -> None:
    """For ``socketcan:NAME``: that the network interface exists (before any service is started), else a
    one-line ConfigError saying how to make it.  Other interfaces are checked when they are opened."""
    interface, channel = parse_can(spec)
    if interface == "socketcan" and not Path("/sys/class/net", channel).exists():
        raise ConfigError(f"--can {spec}: no network interface {channel!r} on this machine; create it "
                          f"(e.g. ip link add dev {channel} type vcan && ip link set {channel} up) or name another")


RX_BUFFER_BYTES = 8 * 1024 * 1024
"""Socket receive buffer asked for on a receiving ``socketcan`` bus (the navigator's, the recorder's):
about 10000 CAN FD frames (the kernel charges ~800 bytes of buffer per frame), 50 s of the IMU at
200 Hz.  The default (``net.core.rmem_default``, 208 KiB: ~250 frames, about a second) overflows
when a busy reader falls a second behind, and the kernel drops what does not fit."""


def open_can(spec: str, fd: bool = True, receive_own_messages: bool = False, receiver: bool = False):
    """An open python-can bus for ``INTERFACE:CHANNEL``; a clear error if it cannot be opened.
    ``receiver``: a bus that takes in a stream (on ``socketcan``, its receive buffer is enlarged to
    :data:`RX_BUFFER_BYTES`, see :func:`_enlarge_rx_buffer`)."""
    import can
    interface, channel = parse_can(spec)
    kwargs = {"interface": interface, "channel": channel, "fd": fd}
    if interface == "virtual":
        kwargs["receive_own_messages"] = receive_own_messages
    try:
        bus = can.Bus(**kwargs)
    except (OSError, can.CanError, ValueError) as exc:
        raise ConfigError(f"--can {spec}: cannot open: {exc}") from None
    if receiver and interface == "socketcan":
        _enlarge_rx_buffer(bus)
    return bus


def _enlarge_rx_buffer(bus, size: int = RX_BUFFER_BYTES) -> int:
    """Ask for a ``size``-byte receive buffer on a socketcan bus's socket: SO_RCVBUFFORCE where this
    process may (CAP_NET_ADMIN), else SO_RCVBUF (capped by ``net.core.rmem_max``).  Returns what the
    kernel granted (bytes, as getsockopt reports it); a socket that refuses keeps its buffer."""
    import socket
    sock = getattr(bus, "socket", None)
    if sock is None:
        return 0
    force = getattr(socket, "SO_RCVBUFFORCE", 33)
    for opt in (force, socket.SO_RCVBUF):
        try:
            sock.setsockopt(socket.SOL_SOCKET, opt, size)
            break
        except OSError:
            continue
    return sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)


CAP_NET_ADMIN = 12


def _has_net_admin() -> bool:
    """Whether this process holds CAP_NET_ADMIN (needed to set a network interface down and up)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("CapEff:"):
                return bool(int(line.split()[1], 16) >> CAP_NET_ADMIN & 1)
    except OSError:
        pass
    return os.geteuid() == 0


def check_can_cycle(spec: str, what: str) -> None:
    """Fail with one line (:class:`ConfigError`) if :class:`CanLink` could not set the ``--can spec``
    interface down and up for the fault ``what``: on ``socketcan`` it needs the ``ip`` command and
    CAP_NET_ADMIN; other interfaces are cycled on this side only and need nothing.  Opens nothing, so a
    command can check it before any slow preparation."""
    import shutil
    interface, channel = parse_can(spec)
    if interface != "socketcan":
        return
    if shutil.which("ip") is None:
        raise ConfigError(f"{what} on --can {spec}: needs the 'ip' command (iproute2) to set "
                          f"{channel} down and up")
    if not _has_net_admin():
        raise ConfigError(f"{what} on --can {spec}: needs CAP_NET_ADMIN to set {channel} down "
                          "and up (run the IMU emulator as root, or give it the capability)")


class CanLink:
    """A CAN bus that can be taken down and brought up again: the IMU emulator's fault
    "the CAN interface goes down and up" (``services/emulators/faults.py``, ``imu_bus_down_*``).

    ``down()`` closes this process's bus and, on ``socketcan``, sets the interface itself
    down (``ip link set dev CHANNEL down``: every socket on it, the navigator's and the
    recorder's too, gets ENETDOWN and no frame passes); ``up()`` sets it up again and
    opens a new bus.  Other interfaces (``virtual``, real adapters through python-can)
    are closed and reopened on this side only.  ``bus`` is the current bus (None while down).
    """

    def __init__(self, spec: str, fd: bool = True):
        self.spec, self.fd = spec, fd
        self.interface, self.channel = parse_can(spec)
        self.bus = open_can(spec, fd)
        self.cycles = 0
        self.is_down = False

    @property
    def sets_interface(self) -> bool:
        """True when down/up acts on the kernel interface (socketcan), not only on this process's bus."""
        return self.interface == "socketcan"

    def check_can_cycle(self, what: str) -> None:
        """Fail at start-up, with one line, if ``down``/``up`` could not act on the interface."""
        check_can_cycle(self.spec, what)

    def _ip_link(self, state: str) -> None:
        import subprocess
        r = subprocess.run(["ip", "link", "set", "dev", self.channel, state], capture_output=True, text=True)
        if r.returncode != 0:
            raise OSError(f"ip link set dev {self.channel} {state}: {r.stderr.strip()}")

    def down(self) -> None:
        if self.bus is not None:
            self.bus.shutdown()
            self.bus = None
        if self.sets_interface:
            self._ip_link("down")
        self.is_down = True

    def up(self) -> None:
        if self.sets_interface:
            self._ip_link("up")
        self.is_down = False
        if self.bus is None:
            self.bus = open_can(self.spec, self.fd)
        self.cycles += 1

    def close(self) -> None:
        """Close the bus; an interface this link set down is set up again (a run stopped mid-fault)."""
        if self.bus is not None:
            self.bus.shutdown()
            self.bus = None
        if self.is_down and self.sets_interface:
            self._ip_link("up")
            self.is_down = False

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def check_zenoh_endpoint(endpoint: str, allow_remote: bool = False) -> str:
    """Validate a Zenoh endpoint; only loopback unless ``allow_remote``."""
    if not isinstance(endpoint, str) or "/" not in endpoint:
        raise ConfigError(f"--zenoh {endpoint!r}: expected an endpoint such as tcp/127.0.0.1:7447")
    if not allow_remote and not _LOOPBACK.match(endpoint):
        raise ConfigError(f"--zenoh {endpoint}: only loopback endpoints (tcp/127.0.0.1:PORT) are allowed "
                          "unless --zenoh-allow-remote is given")
    return endpoint


def check_foxglove(address: str, allow_remote: bool = False) -> tuple[str, int]:
    """``--foxglove HOST:PORT`` -> (host, port) for the Foxglove WebSocket server: a loopback address
    (127.x.x.x; ``localhost`` becomes 127.0.0.1) unless ``allow_remote``; port 0 lets the system choose."""
    host, sep, port = str(address).rpartition(":")
    if not sep or not host or not port.isdigit() or int(port) > 65535:
        raise ConfigError(f"--foxglove {address!r}: expected HOST:PORT, e.g. {DEFAULT_FOXGLOVE}")
    if not allow_remote and not _LOOPBACK_HOST.match(host):
        raise ConfigError(f"--foxglove {address}: only loopback addresses (127.0.0.1:PORT) are allowed "
                          "unless --foxglove-allow-remote is given")
    return ("127.0.0.1" if host == "localhost" else host), int(port)


def zenoh_config(endpoint: str | None, listen: bool, config_file: str | None = None, allow_remote: bool = False,
                 mode: str | None = None):
    """A ``zenoh.Config`` that stays on loopback: no multicast scouting, no gossip.

    Without ``config_file``: ``endpoint`` None gives a peer with no listener and no
    peers (the embedded, in-process default); otherwise a peer that listens on
    ``endpoint`` (``listen`` True) or a client that connects to it.

    With ``config_file`` (JSON5; TLS, credentials, access control; checked by
    :func:`services.bus.zenoh_security.check_loaded`): the file's ``mode`` is kept
    (peer if it sets none); ``endpoint`` None keeps the file's listen and connect
    endpoints (no listener if it sets none: Zenoh's default would listen on every
    interface); an ``endpoint`` replaces them as above.  Every endpoint, from the
    file or not, must be on loopback unless ``allow_remote``.  ``mode`` ("peer",
    "client", "router") overrides both (``qhil router``).
    """
    import zenoh
    if config_file:
        where = f"--zenoh-config {config_file}"
        if not Path(config_file).is_file():
            raise ConfigError(f"{where}: no such file")
        try:
            cfg = zenoh.Config.from_file(str(config_file))
        except Exception as exc:  # zenoh raises its own error types
            raise ConfigError(f"{where}: cannot load: {_first_line(exc)}") from None
        zenoh_security.check_loaded(cfg, where, allow_remote)
        if not zenoh_security.set_by_file(cfg, "mode"):
            cfg.insert_json5("mode", json.dumps("peer"))
        if not zenoh_security.set_by_file(cfg, "listen/endpoints"):
            cfg.insert_json5("listen/endpoints", "[]")
    else:
        cfg = zenoh.Config()
        # a session that only connects is a client of the one it connects to (a listening peer, or
        # ``qhil router``): peers behind a router would need gossip, which stays off, to find each other
        client = endpoint is not None and not listen
        cfg.insert_json5("mode", json.dumps("client" if client else "peer"))
        if client:  # started before what it connects to: keep trying for a while, then one line
            cfg.insert_json5("connect/timeout_ms", str(CLIENT_CONNECT_TIMEOUT_MS))
        cfg.insert_json5("listen/endpoints", "[]")
        cfg.insert_json5("connect/endpoints", "[]")
    if mode is not None:
        cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("scouting/gossip/enabled", "false")
    if endpoint is not None:
        check_zenoh_endpoint(endpoint, allow_remote)
        cfg.insert_json5("listen/endpoints", json.dumps([endpoint] if listen else []))
        cfg.insert_json5("connect/endpoints", json.dumps([] if listen else [endpoint]))
    final = [zenoh_security.endpoints(zenoh_security.get(cfg, f"{k}/endpoints")) for k in ("listen", "connect")]
    if config_file:
        zenoh_security.check_tls_roles(zenoh_security.get(cfg, zenoh_security.TLS) or {}, *final, where)
    elif any(e.startswith("tls/") for e in final[0] + final[1]):
        raise ConfigError(f"--zenoh {endpoint}: a tls/ endpoint needs a --zenoh-config file with the "
                          "certificates (transport/link/tls; see services/zenoh-configs/)")
    return cfg


def _first_line(exc: BaseException) -> str:
    """Zenoh's error as one short line (its invalid-configuration error dumps the whole config)."""
    text = str(exc).strip().splitlines()
    line = text[0] if text else type(exc).__name__
    if line.startswith("Invalid configuration"):
        return ("Zenoh rejected the configuration as invalid (e.g. transport/auth/usrpwd needs both user and "
                "password)")
    line = line.split(" at /root/.cargo/")[0].split(" at /")[0]
    return line if len(line) <= 300 else line[:297] + "..."


def open_zenoh(endpoint: str | None, listen: bool, config_file: str | None = None, allow_remote: bool = False,
               mode: str | None = None):
    """An open Zenoh session (use it as a context manager so its threads end)."""
    import zenoh
    cfg = zenoh_config(endpoint, listen, config_file, allow_remote, mode)
    try:
        return zenoh.open(cfg)
    except Exception as exc:
        where = f"--zenoh {endpoint}" if endpoint else f"--zenoh-config {config_file}" if config_file else "zenoh"
        raise ConfigError(f"{where}: cannot open a session: {_first_line(exc)}") from None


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
        import importlib.util
        device = spec.split(",", 1)[0]
        if spec.startswith("/dev/") and not Path(device).exists():
            raise ConfigError(f"--mavlink {spec}: no serial device {device}")
        if importlib.util.find_spec("serial") is None:
            raise ConfigError(f"--mavlink {spec}: a serial link needs pyserial (pip install pyserial)")
        return spec
    raise ConfigError(f"--mavlink {spec!r}: expected udpout:127.0.0.1:PORT, udpin:127.0.0.1:PORT, "
                      "tcp:127.0.0.1:PORT or a serial device such as /dev/ttyUSB0,57600")


LISTENER_SYSTEM_ID = 255
"""MAVLink system id of a listening end (the recorder's tap, a test's ground station): 255, the
ground-control-station convention, distinct from the navigator's
:data:`protocols.mavlink_mapping.DEFAULT_SYSTEM_ID`."""
LISTENER_COMPONENT_ID = 190
"""MAVLink component id of a listening end: ``MAV_COMP_ID_MISSIONPLANNER`` (190)."""


def open_mavlink(spec: str, system_id: int, component_id: int, allow_remote: bool = False):
    """An open pymavlink connection speaking MAVLink 2."""
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil
    check_mavlink(spec, allow_remote)
    device = spec.split(",")[0]
    baud = int(spec.split(",")[1]) if "," in spec else 57600
    try:
        conn = mavutil.mavlink_connection(device, baud=baud, source_system=system_id,
                                          source_component=component_id, dialect="common")
    except Exception as exc:
        raise ConfigError(f"--mavlink {spec}: cannot open: {exc}") from None
    host = device.split(":")[1] if device.startswith("udpout:") else ""
    if host.startswith("127.") or host == "localhost":
        # pymavlink leaves a udpout socket unbound, so the kernel binds it to 0.0.0.0 at the first
        # send and replies would be accepted from any interface; bind it to loopback first.
        try:
            conn.port.bind(("127.0.0.1", 0))
        except OSError as exc:
            conn.close()
            raise ConfigError(f"--mavlink {spec}: cannot bind to 127.0.0.1: {exc.strerror}") from None
    return conn


def _load_key(path: str | None, option: str, parse) -> bytes | None:
    """The key ``parse`` finds in the file ``path``; None for None; a one-line ConfigError naming ``option``."""
    if path is None:
        return None
    try:
        return parse(Path(path).read_bytes())
    except OSError as exc:
        raise ConfigError(f"{option} {path}: cannot read: {exc.strerror}") from None
    except ValueError as exc:
        raise ConfigError(f"{option} {path}: {exc}") from None


def load_signing_key(path: str | None) -> bytes | None:
    """The 32-byte MAVLink 2 signing key in the file ``path`` (64 hex digits or 32 raw bytes); None for None."""
    from protocols.mavlink_mapping import parse_signing_key
    return _load_key(path, "--mavlink-signing-key", parse_signing_key)


def load_can_auth_key(path: str | None) -> bytes | None:
    """The 16-byte AES-128 key of the authenticated IMU CAN profile in the file ``path`` (32 hex digits or
    16 raw bytes, ``protocols/IMU_CAN_ICD.md`` section 6); None for None."""
    from protocols.imu_can_auth import parse_can_auth_key
    return _load_key(path, "--can-auth-key", parse_can_auth_key)
