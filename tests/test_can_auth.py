"""The authenticated IMU CAN profile (protocols/IMU_CAN_ICD.md section 6), host side.

The CMAC is checked against RFC 4493's own test vectors and against a second AES-CMAC written here
from the RFC's algorithm (on AES-ECB), so the truncated MAC of a frame is derived independently of
protocols/imu_can_auth.py.  The attack is the one of issue 14: a node that sends, ahead of each
genuine FD frame, one for the same (next) sequence number and time tag, prepared from the last
genuine frame, with a valid CRC and the increments plus a tilt.  Without the key it wins (the test
shows the threat, and the error it causes against a bound from the physics); with the key it never
does, and the solution is bit for bit the clean run's.  No guest (QEMU) test here.

Then real runs: an embedded ``qhil run`` with the key and a hostile node on its CAN bus (forged, unauthenticated
and repeated frames), recorded, its MAVLink read by pymavlink on udpin:127.0.0.1 as a ground station would:
every hostile frame rejected by its reason, the alarm in SYS_STATUS and one STATUSTEXT, and the recording
replayed with the key to the live run's counters and solutions bit for bit (without it: unverified, and said).
"""
from __future__ import annotations

import logging
import os
import subprocess
import sys
import threading
import zlib
from pathlib import Path

import can
import cantools
import numpy as np
import pytest
from cryptography.hazmat.primitives.ciphers import Cipher, algorithms, modes

from hil import earth, scenario
from hil.flight import Flight, initial_state, realisation_rngs
from hil.navigator import Navigator
from protocols import imu_can as ic, imu_can_auth as auth, imu_can_classic as icc
from protocols.imu_can_encoder import ImuEncoder
from protocols.nav_flags import NavFlags
from services.bus.common import LOCKSTEP, RunOptions
from services.navigator.gate_io import CanImuDecoder, Collector
from services.navigator.input_gate import AUTH_ALARM_HOLD_NS, InputGate

from ground_station import GroundStation
from hostile_can_node import TILT_COUNTS, HostileNode, forged_for

ROOT = Path(__file__).resolve().parents[1]
DBC_PATH = ROOT / "protocols" / "qhil_imu.dbc"
RFC_KEY = bytes.fromhex("2b7e151628aed2a6abf7158809cf4f3c")
KEY = bytes.fromhex("8f2b61d4a7c03e95b1e6d2a4f07c9b33")
OTHER_KEY = bytes.fromhex("8f2b61d4a7c03e95b1e6d2a4f07c9b34")
BASE = ic.DEFAULT_BASE_ID
IDS = ic.ImuCanIds.from_base(BASE)
DURATION_S = 30.0
FORGE_FROM, FORGE_TO = 1000, 5000  # the forger is active for samples 1000..4999 (5 s to 25 s)


# -- an AES-CMAC of our own, from RFC 4493 section 2.4 on AES-ECB -------------------------------------------
def _aes(key: bytes, block: bytes) -> bytes:
    return Cipher(algorithms.AES(key), modes.ECB()).encryptor().update(block)


def _dbl(b: bytes) -> bytes:
    n = int.from_bytes(b, "big") << 1
    if n >> 128:
        n = (n ^ 0x87) & ((1 << 128) - 1)
    return n.to_bytes(16, "big")


def cmac_reference(key: bytes, m: bytes) -> bytes:
    k1 = _dbl(_aes(key, bytes(16)))
    k2 = _dbl(k1)
    n = max(1, -(-len(m) // 16))
    complete = len(m) > 0 and len(m) % 16 == 0
    last = m[16 * (n - 1):]
    last = bytes(a ^ b for a, b in zip(last, k1)) if complete else \
        bytes(a ^ b for a, b in zip(last + b"\x80" + bytes(15 - len(last)), k2))
    x = bytes(16)
    for i in range(n - 1):
        x = _aes(key, bytes(a ^ b for a, b in zip(x, m[16 * i:16 * i + 16])))
    return _aes(key, bytes(a ^ b for a, b in zip(x, last)))


RFC4493 = [  # (message, tag), RFC 4493 section 4
    ("", "bb1d6929e95937287fa37d129b756746"),
    ("6bc1bee22e409f96e93d7e117393172a", "070a16b46b4d4144f79bdd9dd04a287c"),
    ("6bc1bee22e409f96e93d7e117393172aae2d8a571e03ac9c9eb76fac45af8e5130c81c46a35ce411",
     "dfa66747de9ae63030ca32611497c827"),
    ("6bc1bee22e409f96e93d7e117393172aae2d8a571e03ac9c9eb76fac45af8e5130c81c46a35ce411e5fbc1191a0a52ef"
     "f69f2445df4f9b17ad2b417be66c3710", "51f0bebf7e3b9d92fc49741779363cfe"),
]


@pytest.mark.parametrize("msg, tag", RFC4493)
def test_the_mac_is_aes128_cmac_as_rfc4493_says(msg, tag):
    m, t = bytes.fromhex(msg), bytes.fromhex(tag)
    assert auth.CanAuthKey(RFC_KEY).cmac(m) == t
    assert cmac_reference(RFC_KEY, m) == t  # the reference below is right too


def test_rfc_vectors_can_fail():
    assert auth.CanAuthKey(OTHER_KEY).cmac(b"") != bytes.fromhex(RFC4493[0][1])
    assert cmac_reference(RFC_KEY, b"\x00") != bytes.fromhex(RFC4493[0][1])


COUNTS = ic.ImuCounts(0x1234, 300_000_000_005, (858993, -2, 2 ** 31 - 1), (26317, -(2 ** 31), 0), 0x0083)


def test_fd_mac_is_the_first_64_bits_over_id_pdu_and_freshness_as_the_icd_says():
    plain = ic.encode_fd_counts(COUNTS)
    signed = auth.sign_fd(auth.CanAuthKey(KEY), IDS.fd, plain)
    # by hand from the ICD: byte 36 = 1, MAC in 40..47, CRC-32 over 0..59 in 60..63, the rest as before
    pdu = plain[:36] + b"\x01\x00\x00\x00"
    fv = (COUNTS.t_ns << 16) | COUNTS.seq
    tag = cmac_reference(KEY, IDS.fd.to_bytes(2, "big") + pdu + fv.to_bytes(8, "big"))
    body = pdu + tag[:8] + bytes(12)
    assert signed == body + zlib.crc32(body).to_bytes(4, "little")
    assert len(signed) == 64 and signed[:36] == plain[:36]
    assert ic.decode_fd_counts(signed) == COUNTS  # the CRC still holds and covers the MAC
    assert auth.verify_fd(auth.CanAuthKey(KEY), IDS.fd, signed) == auth.AUTH_OK
    assert auth.verify_fd(auth.CanAuthKey(OTHER_KEY), IDS.fd, signed) == auth.AUTH_BAD
    assert auth.verify_fd(auth.CanAuthKey(KEY), IDS.fd + 0x10, signed) == auth.AUTH_BAD  # another IMU's id
    assert auth.verify_fd(auth.CanAuthKey(KEY), IDS.fd, plain) == auth.AUTH_NONE


def test_classic_mac_is_the_first_64_bits_over_id_frames_and_freshness():
    frames = icc.encode_classic_counts(COUNTS, BASE)
    can_id, mac = auth.classic_auth_frame(auth.CanAuthKey(KEY), BASE, frames)
    raw = b"".join(d for _, d in frames)
    fv = (COUNTS.t_ns << 16) | COUNTS.seq
    assert can_id == BASE + 6 == IDS.auth
    assert mac == cmac_reference(KEY, (BASE + 6).to_bytes(2, "big") + raw + fv.to_bytes(8, "big"))[:8]
    assert auth.verify_classic(auth.CanAuthKey(KEY), BASE, raw, mac) == auth.AUTH_OK
    assert auth.verify_classic(auth.CanAuthKey(KEY), BASE, raw, None) == auth.AUTH_NONE
    assert auth.verify_classic(auth.CanAuthKey(OTHER_KEY), BASE, raw, mac) == auth.AUTH_BAD


def test_any_change_a_forger_makes_to_a_signed_frame_fails_its_mac():
    """Every single-bit change of bytes 0..47 (the CRC recomputed, as a forger would) fails: the MAC
    covers the sample, the profile byte, the reserved bytes and itself."""
    key = auth.CanAuthKey(KEY)
    signed = auth.sign_fd(key, IDS.fd, ic.encode_fd_counts(COUNTS))
    for bit in range(48 * 8):
        b = bytearray(signed)
        b[bit // 8] ^= 1 << (bit % 8)
        b[60:64] = zlib.crc32(bytes(b[:60])).to_bytes(4, "little")
        got = auth.verify_fd(key, IDS.fd, bytes(b))
        assert got == (auth.AUTH_NONE if bit == 36 * 8 else auth.AUTH_BAD), bit  # 36.0: profile 1 -> 0
    raw = b"".join(d for _, d in icc.encode_classic_counts(COUNTS, BASE))
    mac = auth.classic_auth_frame(key, BASE, icc.encode_classic_counts(COUNTS, BASE))[1]
    for bit in range(41 * 8):
        b = bytearray(raw)
        b[bit // 8] ^= 1 << (bit % 8)
        assert auth.verify_classic(key, BASE, bytes(b), mac) == auth.AUTH_BAD, bit


def test_without_a_key_the_frames_are_those_of_today():
    plain = ic.encode_fd_counts(COUNTS)
    assert plain[36:60] == bytes(24)
    assert [len(d) for _, d in icc.encode_classic_counts(COUNTS, BASE)] == [8, 8, 8, 5, 5, 7]


def test_cantools_decodes_authenticated_frames_with_the_dbc():
    db = cantools.database.load_file(str(DBC_PATH), strict=True)
    key = auth.CanAuthKey(KEY)
    signed = auth.sign_fd(key, IDS.fd, ic.encode_fd_counts(COUNTS))
    raw = db.get_message_by_frame_id(IDS.fd).decode(signed, scaling=False)
    assert raw["AuthProfile"] == 1 and raw["Mac"] == int.from_bytes(signed[40:48], "little")
    assert raw["Seq"] == COUNTS.seq and raw["TimeTag"] == COUNTS.t_ns
    assert (raw["DeltaThetaX"], raw["DeltaThetaY"], raw["DeltaThetaZ"]) == COUNTS.dtheta
    assert raw["Crc32"] == zlib.crc32(signed[:60])
    can_id, mac = auth.classic_auth_frame(key, BASE, icc.encode_classic_counts(COUNTS, BASE))
    ca = db.get_message_by_frame_id(can_id)
    assert ca.name == "IMU_CA" and not ca.is_fd and ca.decode(mac, scaling=False)["Mac"] == int.from_bytes(mac, "little")
    assert db.get_message_by_frame_id(IDS.fd).decode(ic.encode_fd_counts(COUNTS), scaling=False)["Mac"] == 0


def test_bus_load_with_the_authenticator_by_hand():
    """Classic: one more 8-byte frame per sample, 34 + 64 + 24 stuff + 13 = 135 bits; FD: the same 64 bytes."""
    from protocols import can_bus_load as bl
    assert bl.bus_load("classic", authenticated=True) == pytest.approx(200 * (3 * 135 + 2 * 105 + 125 + 135) / 1e6)
    assert bl.bus_load("classic", authenticated=True) == pytest.approx(0.175)
    assert bl.bus_load("classic", nominal_bitrate=500e3, authenticated=True) == pytest.approx(0.35)
    assert bl.bus_load("fd", data_bitrate=2e6, authenticated=True) == bl.bus_load("fd", data_bitrate=2e6)


# -- round trip over python-can's virtual bus ---------------------------------------------------------------
@pytest.mark.parametrize("framing", ["fd", "classic"])
def test_round_trip_over_a_virtual_bus(framing):
    key = auth.CanAuthKey(KEY)
    channel = f"qhil-auth-{os.getpid()}-{framing}"
    samples = [ic.ImuCounts(k & 0xFFFF, 1_000_000_000 + 5_000_000 * k, (k, -k, 3 * k), (7, 8, 9 * k), 3)
               for k in range(65530, 65546)]  # the counter wraps
    with can.Bus(interface="virtual", channel=channel, fd=True) as tx, \
            can.Bus(interface="virtual", channel=channel, fd=True) as rx:
        for c in samples:
            if framing == "fd":
                tx.send(can.Message(arbitration_id=IDS.fd, data=auth.sign_fd(key, IDS.fd, ic.encode_fd_counts(c)),
                                    is_fd=True, bitrate_switch=True, is_extended_id=False))
            else:
                frames = icc.encode_classic_counts(c, BASE)
                for can_id, data in frames + [auth.classic_auth_frame(key, BASE, frames)]:
                    tx.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
        g = InputGate(Collector(), 5_000_000, False, {"gyro": 1e-7, "accel": 1e-5}, authenticated=True)
        dec = CanImuDecoder(g, BASE, key)
        got = []
        while (msg := rx.recv(0.5)) is not None:
            s = dec.frame(msg.arbitration_id, bytes(msg.data), msg.is_error_frame)
            if s is not None:
                got.append(s)
                g.sample(s)
    assert [s.auth for s in got] == [auth.AUTH_OK] * len(samples)
    assert [(s.seq, s.t_ns, s.dtheta, s.dv, s.status) for s in got] == \
        [(x.seq, x.t_ns, x.dtheta, x.dv, x.status) for x in (c.to_sample() for c in samples)]
    assert g.counters.stream_counters() == {"imu.received": len(samples)}


def test_classic_sample_without_its_authenticator_frame_is_unauthenticated():
    key = auth.CanAuthKey(KEY)
    g = InputGate(Collector(), 5_000_000, False, {"gyro": 1e-7, "accel": 1e-5}, authenticated=True)
    dec = CanImuDecoder(g, BASE, key)
    out = []
    for k in range(1, 5):
        c = ic.ImuCounts(k, 5_000_000 * k, (k, 2, 3), (4, 5, 6 + k), 3)
        frames = icc.encode_classic_counts(c, BASE)
        if k != 2:  # sample 2 goes without its authenticator
            frames.append(auth.classic_auth_frame(key, BASE, frames))
        if k == 3:  # sample 3's authenticator from another key
            frames[-1] = auth.classic_auth_frame(auth.CanAuthKey(OTHER_KEY), BASE, frames[:6])
        for can_id, data in frames:
            s = dec.frame(can_id, data)
            if s is not None:
                out.append((s.seq, s.auth))
                g.sample(s)
    # an authenticator frame with no sample before it is dropped, not a sample
    assert dec.frame(IDS.auth, bytes(8)) is None
    assert out == [(1, "ok"), (2, "unauthenticated"), (3, "mac"), (4, "ok")]
    g.flush()
    c = g.counters.stream_counters()
    assert c["imu.received"] == 2 and c["imu.lost"] == 2  # samples 2 and 3 never believed: lost, bridged
    assert {k: v for k, v in c.items() if k.startswith("imu.rejected")} == {
        "imu.rejected": 2, "imu.rejected.unauthenticated": 1, "imu.rejected.mac": 1}


def test_classic_release_times_digests_and_dropped_authenticators(caplog):
    """The keyed classic decoder, frame by frame: a sample waiting for its authenticator is released by the
    next sample's frame 0 (that call returns it, unauthenticated), not by a later frame; each sample's digest
    is BLAKE2b-64 of its six frames' 41 bytes and its authenticator frame as received (services/navigator/gate_io.py,
    AuthenticatedSample), so two authenticators for one sample differ and a repeat does not; an
    authenticator with no sample waiting is a dropped frame, counted each time; at the end of the stream
    (flush) a sample still waiting is released unauthenticated."""
    import hashlib
    key = auth.CanAuthKey(KEY)
    g = InputGate(Collector(), 5_000_000, False, {"gyro": 1e-7, "accel": 1e-5}, authenticated=True)
    dec = CanImuDecoder(g, BASE, key)
    c1, c2 = (ic.ImuCounts(k, 5_000_000 * k, (k, 2, 3), (4, 5, 6), 3) for k in (1, 2))
    f1, f2 = icc.encode_classic_counts(c1, BASE), icc.encode_classic_counts(c2, BASE)
    assert [dec.frame(i, d) for i, d in f1] == [None] * 6  # complete, waiting for its authenticator
    released = dec.frame(*f2[0])
    assert released is not None and (released.seq, released.auth) == (1, auth.AUTH_NONE)
    raw1 = b"".join(d for _, d in f1)
    assert released.digest == hashlib.blake2b(raw1, digest_size=8).digest()
    assert [dec.frame(i, d) for i, d in f2[1:]] == [None] * 5
    a2 = auth.classic_auth_frame(key, BASE, f2)
    s2 = dec.frame(*a2)
    assert (s2.seq, s2.auth) == (2, auth.AUTH_OK)
    raw2 = b"".join(d for _, d in f2)
    assert s2.digest == hashlib.blake2b(raw2 + a2[1], digest_size=8).digest() and len(s2.digest) == 8
    other = CanImuDecoder(g, BASE, key)
    for i, d in f2 + [(a2[0], bytes(8))]:  # the same sample with another (forged) authenticator
        forged = other.frame(i, d)
    assert forged.auth == auth.AUTH_BAD and forged.digest != s2.digest
    again = CanImuDecoder(g, BASE, key)
    for i, d in f2 + [a2]:
        same = again.frame(i, d)
    assert same.digest == s2.digest  # the same frames: the same digest (a repeat, not a collision)
    assert dec.reassembler.dropped_frames == 0
    dec.frame(*a2)
    dec.frame(*a2)  # nothing waiting: dropped, twice
    assert dec.reassembler.dropped_frames == 2
    assert dec.flush() is None  # nothing waiting at the end of the stream
    last = CanImuDecoder(g, BASE, key)
    assert [last.frame(i, d) for i, d in f1] == [None] * 6
    end = last.flush()  # the stream ends before its authenticator: released, unauthenticated, once
    assert (end.seq, end.auth) == (1, auth.AUTH_NONE) and last.flush() is None
    bare = CanImuDecoder(InputGate(Collector(), 5_000_000, False, {"gyro": 1e-7, "accel": 1e-5}), BASE)
    with caplog.at_level(logging.WARNING, logger="qhil.input_gate"):
        assert bare.frame(*a2) is None
    assert any(f"classic authenticator frame at 0x{IDS.auth:03X}" in r.getMessage() for r in caplog.records)


def test_the_first_of_a_counter_is_told_once():
    from services.navigator.gate_io import Counters
    c = Counters()
    assert c.add_first("imu.auth.unverified") is True
    assert c.add_first("imu.auth.unverified") is False
    assert c.add_first("imu.auth.unverified", 3) is False
    assert c.snapshot()["imu.auth.unverified"] == 5  # 1 + 1 + 3: one event each by default


# -- a short flight through the navigator's decoder and gate --------------------------------------------------
@pytest.fixture(scope="module")
def flight_data():
    scn = scenario.load()
    flight = Flight(scn, DURATION_S)
    imu = flight.measured_imu(scn.imu.grade, scn.imu.noise_convention, realisation_rngs(1, 0))
    dth, dv, sat = ImuEncoder().quantise_batch(imu[:, :3], imu[:, 3:])
    assert not sat.any()
    counts = [ic.ImuCounts(k & 0xFFFF, int(t), tuple(int(x) for x in a), tuple(int(x) for x in b), int(ic.NOMINAL_STATUS))
              for k, (t, a, b) in enumerate(zip(flight.imu_t.tolist(), dth, dv))]
    alt_h = flight.altitude(realisation_rngs(1, 0)["altimeter"])
    return scn, flight, counts, alt_h


def genuine_frames(counts, key: auth.CanAuthKey | None) -> list[bytes]:
    out = [ic.encode_fd_counts(c) for c in counts]
    return [auth.sign_fd(key, IDS.fd, f) for f in out] if key is not None else out


def attacked(frames: list[bytes]) -> tuple[list[bytes], int]:
    """The bus with the forger: its frame for sample k goes ahead of the genuine one, for k in the forged range."""
    bus = []
    for k, f in enumerate(frames):
        if FORGE_FROM <= k < FORGE_TO:
            bus.append(forged_for(frames[k - 1], copy_mac=bool(k % 2)))
        bus.append(f)
    return bus, FORGE_TO - FORGE_FROM


def navigate(scn, flight, alt_h, bus: list[bytes], key: bytes | None, extra=None):
    """The frames through the navigator's decoder and gate, then the core: (solutions, gate)."""
    sink = Collector(0)
    gate = InputGate(sink, 5_000_000, False, {"gyro": scn.cold_atom.gyro_noise, "accel": scn.cold_atom.accel_noise},
                     authenticated=key is not None)
    dec = CanImuDecoder(gate, BASE, None if key is None else auth.CanAuthKey(key))
    for data in bus:
        s = dec.frame(IDS.fd, data)
        if s is not None:
            gate.sample(s)
        if extra is not None:
            extra(gate)
    gate.flush()
    nav = Navigator(scn.navigator_config(calibration="none", output_rate_hz=10.0), initial_state(scn.route, DURATION_S))
    return nav.run(sink.imu_t, sink.imu, None, flight.alt_t, alt_h), gate


def rejected(gate) -> dict:
    return {k.split(".", 2)[2]: v for k, v in gate.counters.snapshot().items() if k.startswith("imu.rejected.") and v}


@pytest.fixture(scope="module")
def clean(flight_data):
    scn, flight, counts, alt_h = flight_data
    sol, gate = navigate(scn, flight, alt_h, genuine_frames(counts, None), None)
    assert gate.counters.stream_counters() == {"imu.received": len(counts)}
    return sol


def test_without_the_key_a_forger_ahead_of_the_genuine_frames_wins(flight_data, clean):
    """The threat: every forged frame is accepted and every genuine one it precedes rejected as a duplicate,
    and the tilt reaches the solution.  A roll rate w = 0.4 mrad/s for T = 20 s tilts the attitude by up to
    w T = 8 mrad, which leans gravity into the horizontal: a position error of about g w T^3 / 6 = 5 m
    by the end of the attack; half of it is asserted."""
    scn, flight, counts, alt_h = flight_data
    bus, n = attacked(genuine_frames(counts, None))
    sol, gate = navigate(scn, flight, alt_h, bus, None)
    assert rejected(gate) == {"duplicate": n}
    assert gate.counters.snapshot()["imu.received"] == len(counts)  # as many samples, n of them forged
    acc_t, acc = gate.sink.imu_t, gate.sink.imu
    assert np.array_equal(acc_t, flight.imu_t)
    k = np.arange(FORGE_FROM, FORGE_TO)
    assert np.all(acc[k, 0] == np.array([counts[i - 1].dtheta[0] + TILT_COUNTS for i in k]) * ic.LSB_DTHETA_RAD)
    w = TILT_COUNTS * ic.LSB_DTHETA_RAD * 200.0
    T = (FORGE_TO - FORGE_FROM) / 200.0
    i_end = np.searchsorted(sol.t_ns, FORGE_TO * 5_000_000)
    err = earth.horizontal_error(sol.lat, sol.lon, sol.h, clean.lat, clean.lon)
    assert err[i_end] > 0.5 * 9.80665 * w * T ** 3 / 6
    assert err[np.searchsorted(sol.t_ns, FORGE_FROM * 5_000_000)] < 0.01  # the same flight until the attack


def test_with_the_key_the_forger_never_wins_and_the_solution_is_the_clean_one(flight_data, clean, caplog):
    scn, flight, counts, alt_h = flight_data
    key_obj = auth.CanAuthKey(KEY)
    ref, g0 = navigate(scn, flight, alt_h, genuine_frames(counts, key_obj), KEY)  # keyed, no forger
    assert g0.counters.stream_counters() == {"imu.received": len(counts)}
    assert np.array_equal(ref.t_ns, clean.t_ns) and np.array_equal(ref.rows, clean.rows)
    bus, n = attacked(genuine_frames(counts, key_obj))
    alarms = []
    with caplog.at_level(logging.WARNING, logger="qhil.input_gate"):
        sol, gate = navigate(scn, flight, alt_h, bus, KEY, extra=lambda g: alarms.append(g.auth_alarm_ns))
    assert rejected(gate) == {"unauthenticated": n // 2, "mac": n // 2}  # profile 0 / a copied MAC
    c = gate.counters.snapshot()
    assert c["imu.received"] == len(counts) and c["imu.auth.collisions"] == n
    assert np.array_equal(gate.sink.imu_t, flight.imu_t)
    assert np.array_equal(sol.t_ns, clean.t_ns) and np.array_equal(sol.rows, clean.rows)
    # the alarm: raised at the first collision, held AUTH_ALARM_HOLD_NS past the last one
    t_first = counts[FORGE_FROM - 1].t_ns
    assert gate.auth_alarm(t_first) and not gate.auth_alarm(t_first - 1)
    assert gate.auth_alarm(counts[FORGE_TO - 2].t_ns + AUTH_ALARM_HOLD_NS - 1)
    assert not gate.auth_alarm(counts[FORGE_TO - 1].t_ns + AUTH_ALARM_HOLD_NS)
    assert alarms[FORGE_FROM] == (-1, -1) and alarms[FORGE_FROM + 1][0] == t_first  # bus: 1000 genuine, forged, genuine
    warnings = [r.getMessage() for r in caplog.records if "forgery alarm" in r.getMessage()]
    assert len(warnings) == 1 and f"sequence {FORGE_FROM}" in warnings[0]


def test_replayed_authenticated_frames_are_rejected_as_stale(flight_data, clean):
    """A node records genuine frames and sends them again: every 25th sample it repeats the frame of 40
    samples before, and after the flight it sends the first 200 again; also the last frame at once."""
    scn, flight, counts, alt_h = flight_data
    frames = genuine_frames(counts, auth.CanAuthKey(KEY))
    bus, n = [], 0
    for k, f in enumerate(frames):
        bus.append(f)
        if k >= 40 and k % 25 == 0:
            bus.extend([frames[k - 40], frames[k]])
            n += 2
    bus += frames[:200]
    n += 200
    sol, gate = navigate(scn, flight, alt_h, bus, KEY)
    assert rejected(gate) == {"stale": n}
    c = gate.counters.snapshot()
    assert c.get("imu.auth.collisions", 0) == 0  # the same frames again: no collision
    assert c.get("imu.reordered", 0) == 0  # refused before the reorder buffer: a replay is no late frame
    assert np.array_equal(sol.rows, clean.rows)
    # the unkeyed gate rejects them too, but cannot say they are replays
    _, plain = navigate(scn, flight, alt_h, bus, None)
    assert "stale" not in rejected(plain) and sum(rejected(plain).values()) == n


def test_a_keyed_gate_rejects_an_unauthenticated_bus_and_says_so(flight_data, caplog):
    scn, flight, counts, alt_h = flight_data
    with caplog.at_level(logging.WARNING, logger="qhil.input_gate"):
        _, gate = navigate(scn, flight, alt_h, genuine_frames(counts[:400], None), KEY)
    assert rejected(gate) == {"unauthenticated": 400} and gate.counters.snapshot()["imu.received"] == 0
    assert sum("unauthenticated" in r.getMessage() and "--can-auth-key" in r.getMessage() for r in caplog.records) == 1
    _, gate = navigate(scn, flight, alt_h, genuine_frames(counts[:400], auth.CanAuthKey(OTHER_KEY)), KEY)
    assert rejected(gate) == {"mac": 400}


def test_the_gate_state_round_trip_keeps_the_authentication_state(flight_data):
    """A checkpoint taken during the attack and restored into a new gate gives the same decisions after it
    (the claims remembered: a genuine frame right after the restore still raises the collision alarm)."""
    import json
    scn, flight, counts, alt_h = flight_data
    bus, _ = attacked(genuine_frames(counts[:1200], auth.CanAuthKey(KEY)))
    cut = FORGE_FROM + 1  # after the forged frame for sample FORGE_FROM, before the genuine one
    sigma = {"gyro": scn.cold_atom.gyro_noise, "accel": scn.cold_atom.accel_noise}

    def gate():
        g = InputGate(Collector(), 5_000_000, False, sigma, authenticated=True)
        return g, CanImuDecoder(g, BASE, auth.CanAuthKey(KEY))

    a, da = gate()
    for data in bus:
        if (s := da.frame(IDS.fd, data)) is not None:
            a.sample(s)
    b, db = gate()
    for data in bus[:cut]:
        if (s := db.frame(IDS.fd, data)) is not None:
            b.sample(s)
    doc = json.loads(json.dumps(b.state()))
    c, dc = gate()
    c.restore(doc)
    assert json.loads(json.dumps(c.state())) == doc
    for data in bus[cut:]:
        if (s := dc.frame(IDS.fd, data)) is not None:
            c.sample(s)
    assert c.counters.snapshot() == a.counters.snapshot() and c.auth_alarm_ns == a.auth_alarm_ns
    assert a.counters.snapshot()["imu.auth.collisions"] == 1200 - FORGE_FROM


def test_a_flood_of_replays_and_far_sequences_cannot_make_the_gate_forget_a_forged_claim(flight_data):
    """The forger sends its frame for sample k ahead of the genuine one, then floods the bus with CRC-valid
    frames that each claim a sequence number the table had not seen: 500 genuine frames replayed from long
    ago (sequences 0-499, more than CLAIM_WINDOW behind the stream) and 300 forged frames whose sequence
    numbers run far ahead of it.  Each is rejected (stale; mac), and none may push the forged frame's claim
    out: when the genuine frame for k arrives the collision is noticed and the alarm raised.  (With the
    table bounded by insertion, 64 entries, the flood pushed the claim out and the collision went
    unalarmed.)"""
    from services.navigator.input_gate import CLAIM_WINDOW
    scn, flight, counts, alt_h = flight_data
    frames = genuine_frames(counts[:1200], auth.CanAuthKey(KEY))
    k = 600
    far = []
    for j in range(300):  # sequence numbers k + 100 ... k + 399, each its own
        c = ic.decode_fd_counts(frames[k])
        f = ic.encode_fd_counts(ic.ImuCounts((c.seq + 100 + j) & 0xFFFF, c.t_ns + (100 + j) * 5_000_000,
                                             c.dtheta, c.dv, c.status))
        far.append(auth.sign_fd(auth.CanAuthKey(OTHER_KEY), IDS.fd, f))  # signed, with the wrong key
    assert 100 > CLAIM_WINDOW and k - 500 > CLAIM_WINDOW
    bus = frames[:k] + [forged_for(frames[k - 1], copy_mac=True)] + frames[:500] + far + frames[k:]
    _, gate = navigate(scn, flight, alt_h, bus, KEY)
    c = gate.counters.snapshot()
    assert c["imu.auth.collisions"] == 1
    assert gate.auth_alarm(counts[k].t_ns)
    assert rejected(gate) == {"mac": 1 + 300, "stale": 500}
    assert c["imu.received"] == 1200
    assert len(gate._claims) <= 4 * CLAIM_WINDOW  # bounded however long the flood


# -- the navigator service: its flags and what it says --------------------------------------------------------
def _service(key: bytes | None):
    from services.navigator.service import NavigatorService
    return NavigatorService(scenario.load(), RunOptions(duration_s=DURATION_S), None, None, can_auth_key=key)


def test_the_navigator_raises_the_alarm_flag_on_a_collision(flight_data):
    _, _, counts, _ = flight_data
    nav = _service(KEY)
    frames = genuine_frames(counts[:600], auth.CanAuthKey(KEY))
    for k, data in enumerate(frames):
        if k == 500:
            s = nav.decoder.frame(IDS.fd, forged_for(frames[k - 1], copy_mac=True))
            nav._handle("imu", s)
        nav._handle("imu", nav.decoder.frame(IDS.fd, data))
    t = counts[499].t_ns
    assert nav._solution_flags(t) & NavFlags.IMU_AUTH_ALARM
    assert not nav._solution_flags(t - 5_000_000) & NavFlags.IMU_AUTH_ALARM
    assert not nav._solution_flags(t + AUTH_ALARM_HOLD_NS) & NavFlags.IMU_AUTH_ALARM
    c = nav.counters.snapshot()
    assert c["imu.auth.collisions"] == 1 and c["imu.rejected.mac"] == 1 and c["imu.received"] == 600


@pytest.mark.parametrize("framing", ["fd", "classic"])
def test_a_navigator_without_the_key_on_an_authenticated_bus_says_what_it_sees(flight_data, framing, caplog):
    _, _, counts, _ = flight_data
    nav = _service(None)
    key = auth.CanAuthKey(KEY)
    with caplog.at_level(logging.WARNING, logger="qhil.input_gate"):
        for c in counts[:300]:
            if framing == "fd":
                frames = [(IDS.fd, auth.sign_fd(key, IDS.fd, ic.encode_fd_counts(c)))]
            else:
                frames = icc.encode_classic_counts(c, BASE)
                frames.append(auth.classic_auth_frame(key, BASE, frames))
            for can_id, data in frames:
                if (s := nav.decoder.frame(can_id, data)) is not None:
                    nav._handle("imu", s)
    said = [r.getMessage() for r in caplog.records if "no --can-auth-key" in r.getMessage()]
    assert len(said) == 1 and "UNVERIFIED" in said[0]
    snap = nav.counters.snapshot()
    assert snap["imu.auth.unverified"] == 300 and snap["imu.received"] == 300
    # and a navigator on today's unauthenticated bus says nothing of the kind
    nav = _service(None)
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="qhil.input_gate"):
        for c in counts[:300]:
            nav._handle("imu", nav.decoder.frame(IDS.fd, ic.encode_fd_counts(c)))
    assert not caplog.records and "imu.auth.unverified" not in nav.counters.snapshot()


@pytest.mark.parametrize("framing", ["fd", "classic"])
def test_the_keyed_embedded_run_equals_the_unkeyed_one(framing):
    """``qhil run`` embedded (every service, python-can virtual bus): the IMU signs, the navigator verifies,
    and the solutions are bit for bit those of the run without the key."""
    from services.cli.pipeline import run_embedded
    scn = scenario.load()
    flight = Flight(scn, 10.0)
    runs = [run_embedded(scn, RunOptions(speed=LOCKSTEP, duration_s=10.0), None, framing=framing, flight=flight,
                         can_auth_key=k) for k in (None, KEY)]
    for r in runs:
        assert {k: v for k, v in r.counters.items() if k.startswith("imu") and v} == {"imu.received": 2000}
    assert np.array_equal(runs[0].calibrated.t_ns, runs[1].calibrated.t_ns)
    assert np.array_equal(runs[0].calibrated.rows, runs[1].calibrated.rows)


@pytest.mark.parametrize("framing", ["fd", "classic"])
def test_the_keyed_run_on_a_faulty_bus_equals_the_unkeyed_one_and_raises_no_alarm(framing):
    """Lost, bit-flipped, duplicated and reordered genuine frames (services/emulators/faults.py) are no forgery: the
    keyed navigator counts the same rejections (an FD frame sent twice is ``stale`` instead of ``duplicate``:
    a verified frame that is not fresh; the classic reassembler already calls a repeated frame a duplicate),
    no collision, and navigates the same."""
    from services.emulators.faults import FaultConfig
    from services.cli.pipeline import run_embedded
    scn = scenario.load()
    flight = Flight(scn, 20.0)
    faults = FaultConfig(imu_duplicate_rate=0.01, imu_reorder_rate=0.01, imu_flip_rate=0.01, imu_loss_rate=0.01)
    plain, keyed = [run_embedded(scn, RunOptions(speed=LOCKSTEP, duration_s=20.0, seed=2), None, framing=framing,
                                 flight=flight, faults=faults, can_auth_key=k) for k in (None, KEY)]
    a = {k: v for k, v in plain.counters.items() if k.startswith("imu") and v}
    b = {k: v for k, v in keyed.counters.items() if k.startswith("imu") and v}
    assert a["imu.rejected.duplicate"] > 0 and a["imu.rejected.crc"] > 0 and a["imu.reordered"] > 0 and a["imu.lost"] > 0
    if framing == "fd":
        a["imu.rejected.stale"] = a.pop("imu.rejected.duplicate")
    assert a == b  # no imu.auth.collisions, no mac or unauthenticated
    assert np.array_equal(plain.calibrated.rows, keyed.calibrated.rows)


@pytest.mark.parametrize("framing", ["fd", "classic"])
def test_a_live_navigator_without_the_key_on_an_authenticated_bus_says_so_in_its_status(framing, caplog):
    """The real IMU emulator with the key and the navigator service without it, on one python-can virtual bus and an
    in-process Zenoh session (the navigator expecting the IMU alone), in lockstep: every sample is accepted, but
    unverified, and the navigator says so: one warning, and ``imu.auth.unverified`` (one per authenticated FD frame,
    or per classic authenticator frame: one per sample) in the NavStatus it publishes on Zenoh."""
    from protocols import zenoh_messages as zm
    from services.bus.connections import open_can, open_zenoh
    from services.emulators.sensors import ImuEmulator
    from services.navigator.service import NavigatorService
    duration = 5.0
    n = int(duration * 200)
    scn, opts = scenario.load(), RunOptions(speed=LOCKSTEP, duration_s=duration)
    flight = Flight(scn, duration)
    channel = f"virtual:qhil-nokey-{os.getpid()}-{framing}"
    statuses: list = []
    stop = threading.Event()
    with open_zenoh(None, True) as session, open_can(channel) as tx, open_can(channel, receiver=True) as rx:
        sub = session.declare_subscriber(zm.VehicleKeys(opts.vehicle).nav_status, lambda smp: statuses.append(
            zm.decode(zm.NavStatus, bytes(smp.payload.to_bytes()))))
        imu = ImuEmulator(flight, opts, tx, session, framing, can_auth_key=KEY)
        nav = NavigatorService(scn, opts, rx, session, None, expect=("imu-emulator",))
        imu.backlog = nav.backlog
        sender = threading.Thread(target=imu.run, args=(stop,), daemon=True)
        try:
            with caplog.at_level(logging.WARNING, logger="qhil.input_gate"):
                sender.start()
                nav.run(stop)
        finally:
            stop.set()
            sender.join(5)
            sub.undeclare()
    said = [r.getMessage() for r in caplog.records if "no --can-auth-key" in r.getMessage()]
    assert len(said) == 1 and "UNVERIFIED" in said[0]
    last = statuses[-1].counters
    assert last["imu.received"] == n and last["imu.auth.unverified"] == n and last["imu.rejected"] == 0
    assert np.array_equal(nav.received_imu()[0], flight.imu_t)  # it navigates on them: it cannot tell


# -- key files --------------------------------------------------------------------------------------------------
def test_key_files_hex_or_raw():
    assert auth.parse_can_auth_key(KEY.hex() + "\n") == KEY
    assert auth.parse_can_auth_key("  " + KEY.hex().upper() + "\r\n") == KEY
    raw = bytes(range(0xE0, 0xF0))
    assert auth.parse_can_auth_key(raw) == raw
    for bad in (b"", KEY.hex()[:16].encode(), bytes(32).hex().encode(), bytes(16), (KEY * 2).hex().encode(), b"xyz"):
        with pytest.raises(ValueError):
            auth.parse_can_auth_key(bad)


def qhil(args, cwd: Path, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.cli.app", *map(str, args)], cwd=cwd, capture_output=True,
                          text=True, timeout=timeout, env={**os.environ, "PYTHONPATH": str(ROOT)})


@pytest.mark.parametrize("command, content, words", [
    (["imu", "--can", "virtual:qhil-bad-key"], None, ["--can-auth-key", "cannot read"]),
    (["navigator", "--can", "virtual:qhil-bad-key"], b"0123456789abcdef\n", ["--can-auth-key", "16 hexadecimal digits"]),
    (["run", "--mavlink", ""], (b"ab" * 32) + b"\n", ["--can-auth-key", "64 hexadecimal digits", "MAVLink"]),
    (["run", "--mavlink", ""], b"00" * 16, ["--can-auth-key", "all zeros"]),
    (["navigator", "--can", "virtual:qhil-bad-key"], b"", ["--can-auth-key", "0 bytes"]),
])
def test_bad_key_files_are_one_line_errors(tmp_path, command, content, words):
    key = tmp_path / "imu.key"
    if content is not None:
        key.write_bytes(content)
    p = qhil([*command, "--can-auth-key", key, "--duration", "1"], tmp_path)
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2, p.stderr[-2000:]
    assert "Traceback" not in p.stderr and len(lines) == 1, p.stderr
    for w in words:
        assert w in lines[0], (w, lines[0])
    assert not (tmp_path / "out").exists()


# -- real runs with the key: a hostile node on the CAN bus, MAVLink as a ground station sees it, replay -----------
RUN_S = 30.0
HOSTILE_FROM, HOSTILE_TO = 1000, 2400  # the hostile node answers the genuine frames of samples 1000..2399 (5 s to 12 s)
RUN_SPEED = 4.0  # paced: in lockstep the IMU sends in bursts of up to 2000 frames, too fast for any node to answer
# common.xml: MAV_SYS_STATUS_SENSOR_3D_GYRO 1, MAV_SYS_STATUS_SENSOR_3D_ACCEL 2; MAV_SEVERITY_CRITICAL 2
IMU_SENSOR_BITS, SEVERITY_CRITICAL = 1 | 2, 2


@pytest.fixture(scope="module")
def hostile_run(tmp_path_factory):
    """``qhil run`` embedded with the key, paced, recorded, MAVLink to a ground station on udpin:127.0.0.1 (pymavlink),
    the hostile node on its CAN bus: (run result, hostile node, recording path, MAVLink messages in receipt order)."""
    from services.cli.pipeline import run_embedded
    path = tmp_path_factory.mktemp("hostile") / "hostile.mcap"
    channel = f"qhil-hostile-{os.getpid()}"
    # the node of tests/hostile_can_node.py, mode keyed: forged (MAC copied), unauthenticated and repeated frames
    node = HostileNode(can.Bus(interface="virtual", channel=channel, fd=True), HOSTILE_FROM, HOSTILE_TO)
    with GroundStation(("STATUSTEXT", "SYS_STATUS", "HEARTBEAT", "GLOBAL_POSITION_INT")) as gcs:
        node.start()
        try:
            res = run_embedded(scenario.load(), RunOptions(speed=RUN_SPEED, duration_s=RUN_S),
                               f"udpout:127.0.0.1:{gcs.port}", record=str(path), can_auth_key=KEY,
                               can_channel=f"virtual:{channel}")
            gcs.wait_for("GLOBAL_POSITION_INT", int(RUN_S * 10))
        finally:
            node.close()
    got = gcs.got
    return res, node, path, got


def test_the_keyed_run_rejects_every_frame_of_a_hostile_node_by_its_reason(hostile_run):
    res, node, _, _ = hostile_run
    n = int(RUN_S * 200)
    assert min(node.sent.values()) > 0 and sum(node.sent.values()) <= HOSTILE_TO - HOSTILE_FROM
    c = {k: v for k, v in res.counters.items() if k.startswith("imu") and v}
    forged = node.sent["mac"] + node.sent["unauthenticated"]
    assert {k: v for k, v in c.items() if k != "imu.auth.collisions"} == {
        "imu.received": n, "imu.rejected": sum(node.sent.values()), "imu.rejected.mac": node.sent["mac"],
        "imu.rejected.unauthenticated": node.sent["unauthenticated"], "imu.rejected.stale": node.sent["stale"]}
    # each forged frame collides with the genuine one for its sequence (one collision each), the repeats do not
    assert c["imu.auth.collisions"] == forged
    a0, a1 = res.services["navigator"].gate.auth_alarm_ns
    t = lambda k: 5_000_000 * (k + 1)  # noqa: E731  the end of sample k's interval
    # from the first collision (the pair for sample HOSTILE_FROM + 1, once sample HOSTILE_FROM is in) to 10 s after the
    # last (at most HOSTILE_TO, seen within the gate's memory of CLAIM_WINDOW = 64 sequence numbers)
    assert t(HOSTILE_FROM) <= a0 <= t(HOSTILE_TO)
    assert a0 + AUTH_ALARM_HOLD_NS <= a1 <= t(HOSTILE_TO + 64) + AUTH_ALARM_HOLD_NS
    assert a1 < RUN_S * 1e9  # the alarm ended before the flight did


def test_the_alarm_shows_in_mavlink_as_a_ground_station_sees_it(hostile_run):
    """SYS_STATUS: the IMU (3D_GYRO | 3D_ACCEL) present and enabled, but unhealthy exactly while the alarm holds
    ([a0, a1): from the first collision to 10 s after the last); one STATUSTEXT at CRITICAL when it is raised,
    right before the first solution at or after a0; HEARTBEAT custom_mode carries bit 11 as long."""
    import json
    from services.recording import store as recording
    res, _, path, got = hostile_run
    a0, a1 = res.services["navigator"].gate.auth_alarm_ns
    rec = recording.read(path)
    flags = {s["t_ns"]: s["flags"] for s in (json.loads(d) for _, _, d in rec.of_topic("qhil/qhil1/nav/solution"))}
    alarmed = {t for t, f in flags.items() if f & NavFlags.IMU_AUTH_ALARM}
    # the solutions' flag is the rule's interval (a solution at exactly a0 may have gone out before the collision)
    assert {t for t in flags if a0 < t < a1} <= alarmed <= {t for t in flags if a0 <= t < a1}
    texts = [m for m in got if m.get_type() == "STATUSTEXT"]
    assert len(texts) == 1 and texts[0].severity == SEVERITY_CRITICAL and "forg" in texts[0].text.lower()
    i = got.index(texts[0])
    positions = [m for m in got if m.get_type() == "GLOBAL_POSITION_INT"]
    assert len(positions) == RUN_S * 10  # a ground station on loopback gets every solution
    first = next(m for m in got[i:] if m.get_type() == "GLOBAL_POSITION_INT")
    assert first.time_boot_ms * 1_000_000 == min(alarmed)  # said with the first alarmed solution
    assert all(m.time_boot_ms * 1_000_000 < min(alarmed) for m in got[:i] if m.get_type() == "GLOBAL_POSITION_INT")
    # SYS_STATUS and HEARTBEAT follow the solution of each whole second of data time
    t_ns, seen = None, []
    for m in got:
        if m.get_type() == "GLOBAL_POSITION_INT":
            t_ns = m.time_boot_ms * 1_000_000
        elif m.get_type() == "SYS_STATUS":
            seen.append((t_ns, m))
        elif m.get_type() == "HEARTBEAT" and t_ns is not None:
            assert bool(m.custom_mode & NavFlags.IMU_AUTH_ALARM) == (t_ns in alarmed)
    assert len(seen) >= RUN_S
    n_alarmed = sum(t in alarmed for t, _ in seen)
    assert n_alarmed >= 10 and len(seen) - n_alarmed >= 4  # both sides of the alarm are seen
    for t, m in seen:
        assert m.onboard_control_sensors_present & IMU_SENSOR_BITS == IMU_SENSOR_BITS
        assert m.onboard_control_sensors_enabled & IMU_SENSOR_BITS == IMU_SENSOR_BITS
        assert m.onboard_control_sensors_health & IMU_SENSOR_BITS == (0 if t in alarmed else IMU_SENSOR_BITS), t
    # the recording holds the same one STATUSTEXT (the navigator's own stream, tapped)
    names = [json.loads(d)["name"] for _, _, d in rec.of_topic("/mavlink")]
    assert names.count("STATUSTEXT") == 1


def test_the_sys_status_mapping_of_the_alarm():
    ok = int(NavFlags.SOLUTION_VALID | NavFlags.IMU_OK | NavFlags.ALTIMETER_OK)
    from protocols import mavlink_mapping as mm
    for flags, imu_healthy in ((ok, True), (ok | NavFlags.IMU_AUTH_ALARM, False), (ok & ~NavFlags.IMU_OK, False)):
        have, enabled, health = mm.sensor_bits(flags, ["imu", "altimeter"])
        assert have & IMU_SENSOR_BITS == enabled & IMU_SENSOR_BITS == IMU_SENSOR_BITS
        assert health & IMU_SENSOR_BITS == (IMU_SENSOR_BITS if imu_healthy else 0)
        assert health & 8 == 8  # ABSOLUTE_PRESSURE (common.xml 8): the altimeter's health is its own
    m = mm.auth_alarm_statustext()
    assert m.severity == SEVERITY_CRITICAL and len(mm.AUTH_ALARM_TEXT) <= 50


def test_a_keyed_recording_replays_with_the_key_as_the_live_run(hostile_run):
    """The recording, replayed with the key: the live run's accepted samples, counters by reason and solutions,
    to the last bit (the MAC of every recorded frame checked as the live navigator checked it)."""
    from services.recording import replayer
    res, _, path, _ = hostile_run
    nav = res.services["navigator"]
    rec = replayer.read(path)
    info = replayer.run_info(rec)
    inputs = replayer.decode_inputs(rec, info, can_auth_key=KEY)
    assert inputs.counters == nav.gate.counters.stream_counters()
    t_live, rows_live = nav.received_imu()
    assert np.array_equal(inputs.accepted_t, t_live) and np.array_equal(inputs.accepted, rows_live)
    with np.errstate(divide="ignore", invalid="ignore"):
        result = replayer.check(path, tolerances=(0.0, 0.0, 0.0), rec=rec, can_auth_key=KEY)
    assert result.passed, result.text()
    assert np.array_equal(result.replayed.t_ns, res.calibrated.t_ns) and np.array_equal(result.replayed.rows,
                                                                                        res.calibrated.rows)
    assert not any("differ from the live" in n or "cold-atom" in n for n in result.notes), result.notes
    assert any("verified with --can-auth-key" in n and "(forgery alarm)" in n for n in result.notes), result.notes


def test_a_keyed_recording_replayed_without_the_key_says_what_it_sees(hostile_run, caplog):
    """Without the key, replay decodes the frames as a live navigator without the key would: every frame that
    carries an authenticator (the genuine ones, the forgeries with a copied MAC, the repeats; not those of
    profile 0) counted ``imu.auth.unverified``, said once, and noted against the live navigator's counters."""
    from services.recording import replayer
    res, node, path, _ = hostile_run
    rec = replayer.read(path)
    with caplog.at_level(logging.WARNING, logger="qhil.input_gate"):
        inputs = replayer.decode_inputs(rec, replayer.run_info(rec))
        with np.errstate(divide="ignore", invalid="ignore"):
            result = replayer.check(path, tolerances=(0.0, 0.0, 0.0), rec=rec)
    assert inputs.counters["imu.auth.unverified"] == RUN_S * 200 + node.sent["mac"] + node.sent["stale"]
    assert "imu.rejected.mac" not in inputs.counters and "imu.rejected.unauthenticated" not in inputs.counters
    said = [r.getMessage() for r in caplog.records if "no --can-auth-key" in r.getMessage()]
    assert len(said) == 2 and all("UNVERIFIED" in s for s in said)  # once per replay: decode_inputs, then check
    assert any("UNVERIFIED" in n and "give the run's key" in n for n in result.notes), result.notes
    assert any("differ from the live navigator's" in n and "had the key" in n for n in result.notes), result.notes


def test_a_classic_keyed_recording_on_a_faulty_bus_replays_as_the_live_run(tmp_path):
    """Classic framing (six frames and the authenticator frame per sample), lockstep, lost, bit-flipped,
    duplicated and reordered frames: replay with the key gives the live counters by reason and its solutions;
    without the key, one ``imu.auth.unverified`` per authenticator frame the IMU sent (one per transmission)."""
    from services.recording import replayer
    from services.emulators.faults import FaultConfig
    from services.cli.pipeline import run_embedded
    path = tmp_path / "classic.mcap"
    faults = FaultConfig(imu_duplicate_rate=0.01, imu_reorder_rate=0.01, imu_flip_rate=0.01, imu_loss_rate=0.01)
    res = run_embedded(scenario.load(), RunOptions(speed=LOCKSTEP, duration_s=20.0, seed=2), None, framing="classic",
                       record=str(path), faults=faults, can_auth_key=KEY)
    nav = res.services["navigator"]
    live = nav.gate.counters.stream_counters()
    for k in ("imu.rejected.crc", "imu.rejected.duplicate", "imu.reordered", "imu.lost", "imu.bridged"):
        assert live.get(k, 0) > 0, f"{k}: the fault did not reach the gate, so the test shows nothing"
    rec = replayer.read(path)
    info = replayer.run_info(rec)
    inputs = replayer.decode_inputs(rec, info, can_auth_key=KEY)
    assert inputs.counters == live
    assert inputs.gaps == nav.gate.gap_log
    with np.errstate(divide="ignore", invalid="ignore"):
        result = replayer.check(path, tolerances=(0.0, 0.0, 0.0), rec=rec, can_auth_key=KEY)
    assert result.passed, result.text()
    assert np.array_equal(result.replayed.rows, res.calibrated.rows)
    plain = replayer.decode_inputs(rec, info)
    assert plain.counters["imu.auth.unverified"] == res.services["imu-emulator"].sent
    assert np.array_equal(replayer.navigate(plain, info).rows, res.calibrated.rows)  # no forger: the same samples


def test_qhil_replay_check_with_and_without_the_key(hostile_run, tmp_path):
    """The command line: ``qhil replay REC --check --can-auth-key FILE`` passes at zero tolerance and says what it
    verified; without the key it says, in one warning line on stderr and in a note, that the frames are unverified
    (and the forged frames accepted then move the solution: it fails); the key is refused for bus replay."""
    _, node, path, _ = hostile_run
    key = tmp_path / "imu.key"
    key.write_text(KEY.hex() + "\n")
    zero = ["--tol-position", "0", "--tol-velocity", "0", "--tol-attitude", "0"]
    p = qhil(["replay", path, "--check", "--can-auth-key", key, *zero], tmp_path, timeout=300)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "PASS" in p.stdout and "verified with --can-auth-key" in p.stdout
    assert f"IMU {int(RUN_S * 200)} accepted, {sum(node.sent.values())} rejected, 0 lost" in p.stdout
    assert "UNVERIFIED" not in p.stdout + p.stderr
    p = qhil(["replay", path, "--check", *zero], tmp_path, timeout=300)
    warned = [line for line in p.stderr.splitlines() if "no --can-auth-key" in line]
    assert len(warned) == 1 and "UNVERIFIED" in warned[0] and "Traceback" not in p.stderr
    assert "UNVERIFIED" in p.stdout
    p = qhil(["replay", path, "--can-auth-key", key, "--can", "virtual:qhil-replay-key"], tmp_path)
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and "--check" in p.stderr, p.stderr


GOLDEN_NOMINAL = ROOT / "recordings" / "nominal.mcap"


@pytest.mark.parametrize("command, content, words", [
    (["replay", GOLDEN_NOMINAL, "--check"], b"0123\n", ["--can-auth-key", "4 hexadecimal digits"]),
    (["replay", GOLDEN_NOMINAL, "--check"], b"00" * 16, ["--can-auth-key", "all zeros"]),
    (["navigator", "--can", "virtual:qhil-bad-key", "--duration", "1"], "a directory",
     ["--can-auth-key", "cannot read"]),
    (["run", "--mavlink", "", "--duration", "1"], bytes(range(15)), ["--can-auth-key", "15 bytes"]),
])
def test_bad_key_files_are_one_line_errors_in_replay_and_beyond(tmp_path, command, content, words):
    """More bad key files: replay's (checked before the recording is read), a directory, 15 raw bytes."""
    key = tmp_path / "imu.key"
    if content == "a directory":
        key.mkdir()
    else:
        key.write_bytes(content)
    p = qhil([*command, "--can-auth-key", key], tmp_path)
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2, p.stderr[-2000:]
    assert "Traceback" not in p.stderr and len(lines) == 1, p.stderr
    for w in words:
        assert w in lines[0], (w, lines[0])
    assert not (tmp_path / "out").exists() and not p.stdout
