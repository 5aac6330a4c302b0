"""The authenticated IMU CAN profile (protocols/IMU_CAN_ICD.md section 6), host side.

The CMAC is checked against RFC 4493's own test vectors and against a second AES-CMAC written here
from the RFC's algorithm (on AES-ECB), so the truncated MAC of a frame is derived independently of
protocols/imu_can_auth.py.  The attack is the one of issue 14: a node that sends, ahead of each
genuine FD frame, one for the same (next) sequence number and time tag, prepared from the last
genuine frame, with a valid CRC and the increments plus a tilt.  Without the key it wins (the test
shows the threat, and the error it causes against a bound from the physics); with the key it never
does, and the solution is bit for bit the clean run's.  No guest (QEMU) test here.
"""
from __future__ import annotations

import logging
import os
import subprocess
import sys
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
from services.common import LOCKSTEP, RunOptions
from services.gate_io import CanImuDecoder, Collector
from services.input_gate import AUTH_ALARM_HOLD_NS, InputGate

ROOT = Path(__file__).resolve().parents[1]
DBC_PATH = ROOT / "protocols" / "qhil_imu.dbc"
RFC_KEY = bytes.fromhex("2b7e151628aed2a6abf7158809cf4f3c")
KEY = bytes.fromhex("8f2b61d4a7c03e95b1e6d2a4f07c9b33")
OTHER_KEY = bytes.fromhex("8f2b61d4a7c03e95b1e6d2a4f07c9b34")
BASE = ic.DEFAULT_BASE_ID
IDS = ic.ImuCanIds.from_base(BASE)
DURATION_S = 30.0
FORGE_FROM, FORGE_TO = 1000, 5000  # the forger is active for samples 1000..4999 (5 s to 25 s)
TILT_COUNTS = int(2e-6 / ic.LSB_DTHETA_RAD)  # 2 urad per 5 ms sample about body x: a 0.4 mrad/s roll rate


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


def forged_for(genuine_prev: bytes, copy_mac: bool) -> bytes:
    """The forger's frame for the next sample, prepared from the last genuine one: next sequence, time tag
    one period on, the same increments with a tilt added about body x, a valid CRC-32; ``copy_mac``: with
    the genuine frame's profile byte and MAC copied (it has no key to make its own)."""
    c = ic.decode_fd_counts(genuine_prev)
    f = ic.encode_fd_counts(ic.ImuCounts((c.seq + 1) & 0xFFFF, c.t_ns + 5_000_000,
                                         (c.dtheta[0] + TILT_COUNTS, c.dtheta[1], c.dtheta[2]), c.dv, c.status))
    if copy_mac:
        body = f[:36] + genuine_prev[36:48] + f[48:60]
        f = body + zlib.crc32(body).to_bytes(4, "little")
    return f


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


# -- the navigator service: its flags and what it says --------------------------------------------------------
def _service(key: bytes | None):
    from services.navigator import NavigatorService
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
    from services.pipeline import run_embedded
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
    """Lost, bit-flipped, duplicated and reordered genuine frames (services/faults.py) are no forgery: the
    keyed navigator counts the same rejections (an FD frame sent twice is ``stale`` instead of ``duplicate``:
    a verified frame that is not fresh; the classic reassembler already calls a repeated frame a duplicate),
    no collision, and navigates the same."""
    from services.faults import FaultConfig
    from services.pipeline import run_embedded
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
    return subprocess.run([sys.executable, "-m", "services.cli", *map(str, args)], cwd=cwd, capture_output=True,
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
