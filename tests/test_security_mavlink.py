"""MAVLink 2 signing by configuration, end to end over real UDP links on 127.0.0.1.

- ``qhil run --mavlink-signing-key FILE`` (the real navigator service and its
  pymavlink udpout link) signs every packet; a separate receiver process
  configured with the key (tests/mavlink_receiver.py) accepts them, and the
  same receiver drops what an attacker sends it on the same port: unsigned
  packets, packets signed with another key, a signed packet whose payload was
  altered (CRC recomputed, so only the signature can catch it) and a replayed
  signed packet.  A receiver holding the wrong key accepts none of the
  navigator's packets.
- The other direction: the navigator-side connection (``open_mavlink`` on
  udpout, signing configured) takes a ground station's signed packets and
  drops unsigned and forged ones sent to its port.
"""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402
from pymavlink.generator.mavcrc import x25crc  # noqa: E402

from procs import kill_group, popen  # noqa: E402
from protocols import mavlink_mapping as mm  # noqa: E402
from services.bus.connections import open_mavlink  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
QHIL = [sys.executable, "-m", "services.cli.app"]
FORGED_LAT = 123456789   # the marker every forged packet carries
CONTROL_LAT = 111111111  # the marker of the one genuine packet the test itself sends


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def position(lat: int):
    return mavlink.MAVLink_global_position_int_message(1000, lat, -1000000, 100000, 50000, 0, 0, 0, 0)


def tamper(packet: bytes) -> bytes:
    """Change one payload byte of a signed MAVLink 2 packet and recompute its CRC (the signature is kept)."""
    buf = bytearray(packet)
    assert buf[0] == 0xFD and buf[2] & 0x01  # MAVLink 2, signed
    length = buf[1]
    buf[10 + 4] ^= 0x01  # a byte of lat (payload offset 4)
    crc = x25crc(bytes(buf[1:10 + length]))
    crc.accumulate([mavlink.MAVLink_global_position_int_message.crc_extra])
    buf[10 + length:12 + length] = crc.crc.to_bytes(2, "little")
    return bytes(buf)


def forged_packets(key: bytes) -> dict[str, bytes]:
    """Packets impersonating the navigator (system 1, component 191) that a keyed receiver must drop."""
    wrong = bytes(reversed(key))
    signed = mm.MavlinkPacker(signing_key=key, link_id=9).pack(position(FORGED_LAT ^ 0x01))
    return {"unsigned": mm.MavlinkPacker().pack(position(FORGED_LAT)),
            "wrong key": mm.MavlinkPacker(signing_key=wrong).pack(position(FORGED_LAT)),
            "tampered": tamper(signed)}


RX_DRAIN_S = 60.0       # how long the test waits for that exit once the navigator has finished
RX_BUFFER_BYTES = 8 << 20  # 20 s at 5x is ~4,000 packets: a receiver descheduled for seconds still loses none


def start_receiver(tmp_path: Path, port: int, key_file: Path, name: str):
    out, ready = tmp_path / f"{name}.jsonl", tmp_path / f"{name}.ready"
    proc = popen([sys.executable, str(ROOT / "tests" / "mavlink_receiver.py"), "--url",
                  f"udpin:127.0.0.1:{port}", "--out", str(out), "--ready", str(ready),
                  "--signing-key", str(key_file),
                  "--rcvbuf", str(RX_BUFFER_BYTES)], stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30
        while not ready.exists():
            assert proc.poll() is None, proc.stderr.read()
            assert time.monotonic() < deadline, "TIMEOUT: the MAVLink receiver did not bind its port within 30 s"
            time.sleep(0.05)
    except BaseException:
        kill_group(proc)  # not handed to the test: nothing else would stop it
        raise
    return proc, out


def drain_receiver(proc) -> None:
    """Tell the receiver to drain (SIGUSR1: exit once its socket has been quiet 2 s, so it has read every
    packet the kernel queued for it) and wait; stop it and fail, saying so, when it has not exited within RX_DRAIN_S."""
    proc.send_signal(signal.SIGUSR1)
    try:
        _, err = proc.communicate(timeout=RX_DRAIN_S)
    except subprocess.TimeoutExpired:
        stop_receiver(proc)
        pytest.fail(f"TIMEOUT: the MAVLink receiver still reading {RX_DRAIN_S:.0f} s after the navigator finished")
    assert proc.returncode == 0, err


def stop_receiver(proc) -> None:
    """Stop a receiver the test gave up on (the test has already failed): SIGINT, 30 s to exit, then its
    process group killed (also after a receiver that exited by itself)."""
    try:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        pass  # killed just below; the failure that brought the test here is the one reported
    finally:
        kill_group(proc)


def qhil_run(tmp_path: Path, port: int, key_file: Path) -> int:
    """Run the embedded pipeline for 20 s of flight at 5x with signed MAVLink to ``port``; the solution count."""
    out = tmp_path / "run"
    p = subprocess.run(QHIL + ["run", "--duration", "20", "--speed", "5", "--mavlink", f"udpout:127.0.0.1:{port}",
                               "--mavlink-signing-key", str(key_file), "--out", str(out)],
                       capture_output=True, text=True, timeout=240, cwd=ROOT)
    assert p.returncode == 0, p.stderr
    return len(np.load(out / "run_solutions.npz")["t_ns"])


@pytest.fixture
def keys(tmp_path):
    key = os.urandom(32)
    good, wrong = tmp_path / "nav.key", tmp_path / "wrong.key"
    good.write_text(key.hex() + "\n")
    wrong.write_bytes(bytes(b ^ 0x5A for b in key))  # 32 raw bytes, another key
    return key, good, wrong


def test_navigator_signs_and_keyed_receiver_drops_forgeries(tmp_path, keys):
    key, key_file, _ = keys
    port = free_udp_port()
    rx, out = start_receiver(tmp_path, port, key_file, "rx")
    try:
        control = mm.MavlinkPacker(signing_key=key, link_id=7).pack(position(CONTROL_LAT))
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as attacker:
            attacker.bind(("127.0.0.1", 0))
            for pkt in forged_packets(key).values():
                attacker.sendto(pkt, ("127.0.0.1", port))
            attacker.sendto(control, ("127.0.0.1", port))
            attacker.sendto(control, ("127.0.0.1", port))  # a replay: same signature timestamp
        n_solutions = qhil_run(tmp_path, port, key_file)
        drain_receiver(rx)
    finally:
        stop_receiver(rx)
    got = [json.loads(line) for line in out.read_text().splitlines()]
    counters = json.loads((tmp_path / "rx.jsonl.signing.json").read_text())
    pos = [m for m in got if m["type"] == "GLOBAL_POSITION_INT"]
    assert [m["lat"] for m in pos].count(CONTROL_LAT) == 1  # the genuine one once, its replay dropped
    assert not [m for m in pos if m["lat"] in (FORGED_LAT, FORGED_LAT ^ 0x01, FORGED_LAT ^ 0x0101)]
    nav = [m for m in pos if m["lat"] != CONTROL_LAT]
    # one GLOBAL_POSITION_INT per solution; loopback UDP into a drained, large buffer loses none
    assert len(nav) == n_solutions > 0
    assert all(m["signed"] for m in got)
    # wrong key, tampered, replay fail the signature check (pymavlink counts no unsigned packet
    # when there is no allow-unsigned callback: it is BAD_DATA, checked above by its absence)
    assert counters["badsig_count"] >= 3, counters


def test_receiver_with_wrong_key_accepts_nothing_from_navigator(tmp_path, keys):
    _, key_file, wrong_file = keys
    port = free_udp_port()
    rx, out = start_receiver(tmp_path, port, wrong_file, "wrong")
    try:
        n_solutions = qhil_run(tmp_path, port, key_file)
        drain_receiver(rx)
    finally:
        stop_receiver(rx)
    counters = json.loads((tmp_path / "wrong.jsonl.signing.json").read_text())
    assert out.read_text() == ""
    assert counters["badsig_count"] >= n_solutions > 0, counters


def recv_through_control(conn, timeout_s: float = 30.0) -> list:
    """What ``conn`` accepts up to and including the control position (sent last, after every forgery, into one
    loopback socket's queue: once it is read, so is everything sent before it)."""
    got, deadline = [], time.monotonic() + timeout_s
    while not any(m.get_type() == "GLOBAL_POSITION_INT" and m.lat == CONTROL_LAT for m in got):
        assert time.monotonic() < deadline, f"TIMEOUT: the ground station's signed position not accepted in {timeout_s} s"
        msg = conn.recv_match(blocking=True, timeout=0.1)
        if msg is not None and msg.get_type() != "BAD_DATA":
            got.append(msg)
    return got


def test_navigator_link_takes_only_signed_packets_from_ground(tmp_path, keys):
    key = keys[0]
    port = free_udp_port()
    gcs = open_mavlink(f"udpin:127.0.0.1:{port}", 255, 190)
    nav = open_mavlink(f"udpout:127.0.0.1:{port}", 1, 191)
    try:
        mm.configure_signing(gcs, key, link_id=2)
        mm.configure_signing(nav, key, link_id=1)
        assert nav.port.getsockname()[0] == "127.0.0.1"  # bound to loopback, not 0.0.0.0
        nav.mav.send(mm.heartbeat(0))
        hb = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=5)
        assert hb is not None and hb.get_signed()
        nav_addr = nav.port.getsockname()
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as attacker:
            attacker.bind(("127.0.0.1", 0))
            for pkt in forged_packets(key).values():
                attacker.sendto(pkt, nav_addr)
        gcs.mav.send(position(CONTROL_LAT))  # genuine, signed by the ground station
        got = recv_through_control(nav)
        assert [m.lat for m in got if m.get_type() == "GLOBAL_POSITION_INT"] == [CONTROL_LAT]
        assert all(m.get_signed() for m in got)
        assert nav.mav.signing.badsig_count >= 2  # wrong key, tampered
    finally:
        nav.close()
        gcs.close()
