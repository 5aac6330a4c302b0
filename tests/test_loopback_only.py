"""No service listens beyond 127.0.0.1 unless its configuration says so explicitly.

- Every service command's Zenoh configuration, as its own option parsing
  builds it (defaults, --zenoh, --listen, a config file with and without
  endpoints), listens on loopback endpoints only; Zenoh's own default (every
  interface) never leaks through.
- A config file whose listen or connect endpoints are not on loopback is
  refused without --zenoh-allow-remote, in list and by-mode form.
- Real processes: ``qhil run`` (embedded, sending MAVLink) and a ``qhil
  router`` listening on Zenoh with a navigator, its emulators and a recorder
  connected; every inet socket each one owns (from /proc/PID/fd and
  /proc/net/{tcp,tcp6,udp,udp6}) is bound to 127.0.0.1 or not bound at all.
"""
from __future__ import annotations

import argparse
import ipaddress
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from procs import kill_group, popen
from services.cli.commands import add_commands, zenoh_endpoint
from services.bus.connections import ConfigError, zenoh_config
from services.bus.zenoh_security import endpoints, is_loopback

ROOT = Path(__file__).resolve().parents[1]
QHIL = [sys.executable, "-m", "services.cli.app"]


def parse(argv: list[str]):
    parser = argparse.ArgumentParser()
    add_commands(parser.add_subparsers(dest="command", required=True))
    return parser.parse_args(argv)


def listen_endpoints(cfg) -> list[str]:
    return endpoints(json.loads(cfg.get_json("listen/endpoints")))


COMMANDS = [["navigator", "--can", "virtual:x"], ["navigator", "--can", "virtual:x", "--listen"],
            ["imu", "--can", "virtual:x"], ["imu", "--can", "virtual:x", "--zenoh-listen"],
            ["cold-atom"], ["cold-atom", "--zenoh-listen"], ["altimeter"], ["altimeter", "--zenoh-listen"],
            ["record", "x.mcap"], ["record", "x.mcap", "--zenoh-listen"],
            ["replay", "x.mcap", "--zenoh", "tcp/127.0.0.1:7447", "--zenoh-listen"], ["router"],
            ["view"], ["view", "--zenoh-listen"]]


@pytest.mark.parametrize("argv", COMMANDS, ids=[" ".join(a) for a in COMMANDS])
@pytest.mark.parametrize("file", [None, "empty", "peer-tls"])
def test_every_command_listens_on_loopback_only(argv, file, tmp_path):
    config = None
    if file == "empty":
        config = tmp_path / "empty.json5"
        config.write_text("{}")
    elif file == "peer-tls":
        config = tmp_path / "peer.json5"
        config.write_text('{mode: "peer", connect: {endpoints: ["tcp/127.0.0.1:7448"]}}')
    args = parse(argv + (["--zenoh-config", str(config)] if config else []))
    listen = getattr(args, "zenoh_listen", False)
    cfg = zenoh_config(zenoh_endpoint(args), listen, args.zenoh_config, args.zenoh_allow_remote)
    eps = listen_endpoints(cfg)
    assert all(is_loopback(e) for e in eps), eps
    endpoint = zenoh_endpoint(args)  # None when the file (which sets no listener) gives the endpoints
    assert eps == ([endpoint] if listen and endpoint else [])
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False


def test_embedded_session_has_no_listener():
    assert listen_endpoints(zenoh_config(None, True)) == []


@pytest.mark.parametrize("text", [
    '{listen: {endpoints: ["tcp/0.0.0.0:7447"]}}',
    '{listen: {endpoints: ["tcp/[::]:7447"]}}',
    '{listen: {endpoints: {router: ["tcp/127.0.0.1:7447"], peer: ["tcp/192.0.2.1:7447"]}}}',
    '{connect: {endpoints: ["tcp/10.0.0.1:7447"]}}',
], ids=["any-v4", "any-v6", "by-mode", "connect-remote"])
def test_non_loopback_endpoint_in_file_refused_unless_allowed(text, tmp_path):
    f = tmp_path / "remote.json5"
    f.write_text(text)
    with pytest.raises(ConfigError, match="only loopback endpoints") as err:
        zenoh_config(None, False, str(f))
    assert str(f) in str(err.value) and "\n" not in str(err.value)
    cfg = zenoh_config(None, False, str(f), allow_remote=True)  # said so explicitly
    # the file's own endpoints are kept as written (the remote one included), not replaced by loopback
    assert all(ep in str(cfg) for ep in re.findall(r'"(tcp/[^"]+)"', text)), str(cfg)


def inet_sockets(pid: int) -> list[tuple[str, str, int]]:
    """(protocol, local address, local port) of every inet socket the process owns."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            link = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if link.startswith("socket:["):
            inodes.add(link[8:-1])
    out = []
    for proto in ("tcp", "tcp6", "udp", "udp6"):
        with open(f"/proc/{pid}/net/{proto}") as f:
            for line in f.readlines()[1:]:
                parts = line.split()
                if parts[9] not in inodes:
                    continue
                addr, port = parts[1].split(":")
                raw = bytes.fromhex(addr)
                if len(raw) == 4:
                    ip = ipaddress.IPv4Address(raw[::-1])
                else:
                    ip = ipaddress.IPv6Address(b"".join(raw[i:i + 4][::-1] for i in range(0, 16, 4)))
                out.append((proto, str(ip), int(port, 16)))
    return out


def beyond_loopback(socks) -> list:
    bad = []
    for proto, ip, port in socks:
        addr = ipaddress.ip_address(ip)
        mapped = getattr(addr, "ipv4_mapped", None)
        if (mapped or addr).is_loopback or (addr.is_unspecified and port == 0):
            continue
        bad.append((proto, ip, port))
    return bad


def free_port(kind=socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_sockets(proc, want, timeout_s: float = 60.0) -> list:
    """The process's inet sockets once ``want(sockets)`` holds."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.stderr.read()
        socks = inet_sockets(proc.pid)
        if want(socks):
            return socks
        time.sleep(0.2)
    raise AssertionError(f"sockets not there within {timeout_s} s: {inet_sockets(proc.pid)}")


def stop_all(procs) -> None:
    """SIGINT to each process still running, 30 s for each to exit, then its process group killed (it, had it
    not exited, and anything it started)."""
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
    for p in procs:
        try:
            p.wait(30)
        except subprocess.TimeoutExpired:
            pass
        finally:
            kill_group(p)


def test_running_services_bind_only_loopback(tmp_path):
    zport, mport, rport = free_port(), free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_DGRAM)
    z = ["--zenoh", f"tcp/127.0.0.1:{zport}"]
    run = popen(QHIL + ["run", "--speed", "1", "--duration", "600", "--mavlink",
                        f"udpout:127.0.0.1:{mport}", "--out", str(tmp_path / "run")],
                stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, cwd=ROOT)
    router = popen(QHIL + ["router", *z], stderr=subprocess.PIPE, stdout=subprocess.DEVNULL,
                   text=True, cwd=ROOT)
    procs = [run, router]
    try:
        wait_sockets(router, lambda s: ("tcp", "127.0.0.1", zport) in s)
        for argv in (["navigator", "--can", "virtual:x", "--mavlink", f"udpout:127.0.0.1:{mport}"],
                     ["cold-atom"], ["altimeter"], ["imu", "--can", "virtual:x"],
                     ["record", str(tmp_path / "rec.mcap"), "--mavlink", f"udpin:127.0.0.1:{rport}"]):
            procs.append(popen(QHIL + argv + z, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL,
                               text=True, cwd=ROOT))
        # each client has its connection to the router; the recorder its MAVLink socket too
        for p in procs[2:]:
            wait_sockets(p, lambda s: any(proto.startswith("tcp") for proto, _, port in s))
        wait_sockets(procs[-1], lambda s: ("udp", "127.0.0.1", rport) in s)
        # the embedded run sends MAVLink (its udpout socket gets a port once bound)
        wait_sockets(run, lambda s: any(proto == "udp" and port not in (0, mport) for proto, _, port in s))
        for p in procs:
            socks = inet_sockets(p.pid)
            assert socks and not beyond_loopback(socks), (p.args[3], socks)
    finally:
        stop_all(procs)
