"""A real ground station receives the navigator's MAVLink stream: MAVProxy, headless, writing a tlog.

``qhil run --mavlink udpout:127.0.0.1:PORT`` (embedded) sends to MAVProxy
listening on ``udpin:127.0.0.1:PORT``; the tlog is read back with pymavlink and
every GLOBAL_POSITION_INT must equal the navigator's solution of the same time
(``run_solutions.npz``) in wire units (lat/lon degE7, alt mm, cm/s, cdeg).
Skipped when MAVProxy is not installed (``pip install MAVProxy``).
"""
from __future__ import annotations

import errno
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import mavlink_expect
from ground_station import free_udp_port
from procs import kill_collect, kill_group, popen

MAVPROXY = shutil.which("mavproxy.py", path=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}")
pytestmark = pytest.mark.skipif(MAVPROXY is None, reason="MAVProxy not installed (pip install MAVProxy)")

DURATION_S = 60.0
TLOG_WAIT_S = 60.0  # for MAVProxy to write the last message it was sent


def udp_port_taken(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError as exc:
            return exc.errno == errno.EADDRINUSE
    return False


def home_height(duration_s: float) -> float:
    """The navigator's home (initial) ellipsoidal height, as NavigatorService computes it."""
    from hil import scenario
    from hil.trajectory import Trajectory
    scn = scenario.load(None)
    return float(Trajectory(scn.route, duration_s).state(0.0)["h"][0])


def read_tlog(path: Path, kind: str) -> list[dict]:
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil
    log = mavutil.mavlink_connection(str(path), dialect="common")
    out = []
    while (m := log.recv_match(type=kind)) is not None:
        out.append(m.to_dict())
    log.close()
    return out


def wait_for_tlog(path: Path, kind: str, count: int, timeout_s: float) -> None:
    """Wait until MAVProxy's tlog holds ``count`` messages of ``kind`` (it lags the sender on a busy machine);
    on timeout return, and let the comparison say what is missing."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists() and len(read_tlog(path, kind)) >= count:
            return
        time.sleep(0.5)


def test_mavproxy_tlog_positions_equal_navigator_solutions(tmp_path):
    port = free_udp_port()
    tlog = tmp_path / "run.tlog"
    gcs = popen([MAVPROXY, "--master", f"udpin:127.0.0.1:{port}", "--daemon", "--logfile", str(tlog),
                 "--state-basedir", str(tmp_path), "--default-modules", "",
                 # the tlog flushed on every packet, so the test can see it complete before stopping
                 # MAVProxy: its log writer is a daemon thread, and what is queued at SIGTERM is lost
                 "--cmd", "set flushlogs True"],
                cwd=tmp_path, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                text=True)
    try:
        deadline = time.monotonic() + 60
        while not udp_port_taken(port):
            assert gcs.poll() is None and time.monotonic() < deadline, "MAVProxy did not start listening"
            time.sleep(0.2)
        out = tmp_path / "run"
        # 5x: 50 solutions/s (200 messages/s); at 20x MAVProxy, a Python process sharing the 2 cores, dropped
        # datagrams from its full UDP buffer while the run's own threads held the CPU
        r = subprocess.run([sys.executable, "-m", "services.cli.app", "run", "--duration", str(DURATION_S), "--speed", "5",
                            "--mavlink", f"udpout:127.0.0.1:{port}", "--out", str(out)],
                           capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
        wait_for_tlog(tlog, "GLOBAL_POSITION_INT", int(DURATION_S * 10), TLOG_WAIT_S)
    finally:
        gcs.send_signal(signal.SIGTERM)
        try:
            gcs_out = gcs.communicate(timeout=20)[0]
        except subprocess.TimeoutExpired:
            gcs_out = kill_collect(gcs)[0]  # its process group killed, what it wrote read for at most 30 s
        kill_group(gcs)
    assert tlog.exists() and tlog.stat().st_size > 0, gcs_out
    sol = np.load(out / "run_solutions.npz")
    expected = mavlink_expect.global_position_ints(sol["t_ns"], sol["rows"], home_height(DURATION_S))
    got = read_tlog(tlog, "GLOBAL_POSITION_INT")
    assert len(expected) == int(DURATION_S * 10)
    assert [m["time_boot_ms"] for m in got] == [m["time_boot_ms"] for m in expected]
    cmp = mavlink_expect.compare(got, expected)
    assert cmp["differing"] == 0, cmp  # same process, same arithmetic: bit-equal
    assert len(read_tlog(tlog, "HEARTBEAT")) >= DURATION_S - 1
