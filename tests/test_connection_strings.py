"""Bad connection strings fail at start-up with exit code 2 and one line saying what to fix.

Each case is a command a user could type; the expected words in the message are what the user
must change (the interface, the address, the port), so a test fails if the message says nothing useful.
"""
import os
import subprocess
import sys

import pytest

CASES = [
    (["navigator", "--can", "vcan0"], "INTERFACE:CHANNEL"),
    (["navigator", "--can", "udp_multicast:224.0.0.1"], "udp_multicast"),
    (["navigator", "--can", "nosuchbus:x"], "unknown python-can interface"),
    (["navigator", "--can", "virtual:x", "--mavlink", "udpout:10.1.2.3:14550"], "127.0.0.1"),
    (["navigator", "--can", "virtual:x", "--mavlink", "udpbcast:127.0.0.1:14550"], "broadcast"),
    (["navigator", "--can", "virtual:x", "--mavlink", "udpout:127.0.0.1:99999"], "port"),
    (["navigator", "--can", "virtual:x", "--mavlink", "carrier-pigeon"], "expected udpout"),
    (["navigator", "--can", "virtual:x", "--zenoh", "tcp/192.0.2.7:7447"], "loopback"),
    (["navigator", "--can", "virtual:x", "--zenoh", "7447"], "tcp/127.0.0.1"),
    (["navigator", "--can", "virtual:x", "--mavlink-signing-key", "/nonexistent/key"], "cannot read"),
    (["run", "--speed", "0"], "--speed"),
    (["run", "--scenario", "/nonexistent.toml"], "nonexistent"),
    (["imu", "--can", "vcan0"], "INTERFACE:CHANNEL"),
    (["imu", "--can", "virtual:x", "--fault", "imu_bus_down_s=soon"], "imu_bus_down_s"),
    (["cold-atom", "--fault", "ca_lat_s=2"], "unknown fault"),
    (["router", "--zenoh", "tcp/0.0.0.0:7447"], "loopback"),
    (["run", "--can", "virtual:x", "--fault", "nope=1"], "unknown fault"),
]


@pytest.mark.parametrize("argv,words", CASES, ids=[" ".join(c[0][:3]) for c in CASES])
def test_bad_string_one_line(argv, words, tmp_path):
    p = subprocess.run([sys.executable, "-m", "services.cli.app", *argv], capture_output=True, text=True, timeout=60,
                       cwd=tmp_path)
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert p.returncode == 2, p.stderr
    assert len(lines) == 1, p.stderr
    assert words in lines[0]


def test_bad_signing_key_content(tmp_path):
    key = tmp_path / "key"
    key.write_text("not a key")
    p = subprocess.run([sys.executable, "-m", "services.cli.app", "navigator", "--can", "virtual:x",
                        "--mavlink-signing-key", str(key)], capture_output=True, text=True, timeout=60)
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert p.returncode == 2 and len(lines) == 1 and str(key) in lines[0], p.stderr


def test_a_receiving_socket_gets_the_larger_buffer():
    """The enlargement asked for on the navigator's and the recorder's socketcan sockets, on a real kernel
    socket (a UDP socket, never bound or connected: the option is the same SOL_SOCKET one).  The kernel
    reports twice what was granted (socket(7)); without CAP_NET_ADMIN the grant is capped by
    net.core.rmem_max, so the expectation is read from there."""
    import socket
    from types import SimpleNamespace
    from services.bus.connections import RX_BUFFER_BYTES, _enlarge_rx_buffer, _has_net_admin
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        before = s.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        got = _enlarge_rx_buffer(SimpleNamespace(socket=s))
        rmem_max = int(open("/proc/sys/net/core/rmem_max").read())
        can_force = _has_net_admin()
        expect = 2 * (RX_BUFFER_BYTES if can_force else min(RX_BUFFER_BYTES, rmem_max))
        assert got == expect and got >= before, (before, got, rmem_max)


def test_bus_down_fault_without_the_capability_is_refused_before_anything_slow(tmp_path):
    """``imu_bus_down`` on socketcan needs CAP_NET_ADMIN (``ip link set dev vcan0 down``).  Without it the
    IMU emulator says so in one line before it reads the scenario, builds the truth or imports the numerics
    (in the QEMU guest those take a minute): the scenario named here does not exist, so a refusal that
    came after loading it would name the scenario instead.  No interface is opened: vcan0 need not exist."""
    import shutil
    from services.bus.connections import _has_net_admin
    drop = (["setpriv", "--bounding-set=-net_admin"] if os.geteuid() == 0 and shutil.which("setpriv") else [])
    if not drop and _has_net_admin():
        pytest.skip("cannot drop CAP_NET_ADMIN here")
    p = subprocess.run([*drop, sys.executable, "-m", "services.cli.app", "imu", "--can", "socketcan:vcan0",
                        "--scenario", str(tmp_path / "missing.toml"), "--fault", "imu_bus_down_s=1"],
                       capture_output=True, text=True, timeout=60, cwd=tmp_path)
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert p.returncode == 2 and len(lines) == 1, p.stderr
    needs = "CAP_NET_ADMIN" if shutil.which("ip") else "iproute2"  # without ip(8) that is said first
    assert needs in lines[0] and "vcan0" in lines[0] and "missing" not in lines[0], lines[0]
