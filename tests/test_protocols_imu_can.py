"""IMU CAN codec: wire layout from the ICD, round trips, fuzzing, reassembly, remainder carry, bus load."""

from __future__ import annotations

import random
import zlib
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocols import can_bus_load as bl, imu_can as ic, imu_can_classic as icc, imu_can_encoder as ice
from protocols.errors import ProtocolError, Reason

BASE = 0x100

seqs = st.integers(0, 0xFFFF)
times = st.integers(0, 2 ** 48 - 1)
i32 = st.integers(-2 ** 31, 2 ** 31 - 1)
counts_st = st.builds(ic.ImuCounts, seqs, times, st.tuples(i32, i32, i32), st.tuples(i32, i32, i32), seqs)


def le(value: int, n: int) -> bytes:
    return (value % (1 << (8 * n))).to_bytes(n, "little")


def crc16_reference(data: bytes) -> int:
    """Bitwise CRC-16/CCITT-FALSE straight from its definition (poly 0x1021, init 0xFFFF)."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def fd_by_hand(c: ic.ImuCounts) -> bytes:
    """The FD payload assembled from the ICD's byte table."""
    body = (le(c.seq, 2) + le(c.status, 2) + le(c.t_ns, 6) + b"\0\0"
            + b"".join(le(v, 4) for v in c.dtheta + c.dv) + bytes(24))
    return body + le(zlib.crc32(body), 4)


def classic_by_hand(c: ic.ImuCounts) -> list[tuple[int, bytes]]:
    """The six classic payloads assembled from the ICD's frame tables."""
    lo = bytes([c.seq & 0xFF])
    t = c.t_ns
    f = [le(c.seq, 2) + le(c.status, 2) + le(c.dtheta[0], 4),
         lo + le(c.dtheta[1], 4) + le(t & 0xFFFFFF, 3),
         lo + le(c.dtheta[2], 4) + le(t >> 24, 3),
         lo + le(c.dv[0], 4),
         lo + le(c.dv[1], 4),
         lo + le(c.dv[2], 4)]
    f[5] += le(crc16_reference(b"".join(f)), 2)
    return [(BASE + k, p) for k, p in enumerate(f)]


EXAMPLE = ic.ImuCounts(0x1234, 300_000_000_005, (858993, -2, 2 ** 31 - 1), (26317, -(2 ** 31), 0), 0x0083)


def test_crc_check_values() -> None:
    assert ic.crc16_ccitt_false(b"123456789") == 0x29B1
    assert crc16_reference(b"123456789") == 0x29B1
    assert ic.crc32(b"123456789") == 0xCBF43926


def test_fd_bytes_match_icd() -> None:
    assert ic.encode_fd_counts(EXAMPLE) == fd_by_hand(EXAMPLE)
    assert ic.decode_fd_counts(fd_by_hand(EXAMPLE)) == EXAMPLE


def test_classic_bytes_match_icd() -> None:
    assert icc.encode_classic_counts(EXAMPLE, BASE) == classic_by_hand(EXAMPLE)
    r = icc.ClassicReassembler(BASE)
    got = [r.feed_counts(i, d) for i, d in classic_by_hand(EXAMPLE)]
    assert got[:5] == [None] * 5 and got[5] == EXAMPLE


def test_physical_units() -> None:
    s = ic.decode_fd(ic.encode_fd_counts(EXAMPLE))
    assert s.dtheta == (858993 / 2 ** 33, -2 / 2 ** 33, (2 ** 31 - 1) / 2 ** 33)
    assert s.dv == (26317 / 2 ** 29, -(2 ** 31) / 2 ** 29, 0.0)
    assert s.t_ns == 300_000_000_005 and s.seq == 0x1234 and s.status == 0x83
    assert ic.ImuStatus(s.status) == (ic.ImuStatus.GYRO_VALID | ic.ImuStatus.ACCEL_VALID
                                      | ic.ImuStatus.FAULT_INJECTION_ACTIVE)


@settings(max_examples=300, deadline=None)
@given(counts_st)
def test_round_trip_counts_both_framings(c: ic.ImuCounts) -> None:
    assert ic.decode_fd_counts(ic.encode_fd_counts(c)) == c
    frames = icc.encode_classic_counts(c, 0x340)
    assert icc.decode_classic_counts([d for _, d in frames]) == c
    r = icc.ClassicReassembler(0x340)
    assert [r.feed_counts(i, d) for i, d in frames][-1] == c


@settings(max_examples=200, deadline=None)
@given(counts_st)
def test_round_trip_physical_exact_to_the_lsb(c: ic.ImuCounts) -> None:
    s = c.to_sample()
    assert ic.decode_fd(ic.encode_fd(s)) == s
    r = icc.ClassicReassembler()
    assert [r.feed(i, d) for i, d in icc.encode_classic(s)][-1] == s
    assert s.to_counts() == c


@pytest.mark.parametrize("bad", [
    ic.ImuCounts(65536, 0, (0, 0, 0), (0, 0, 0), 0),
    ic.ImuCounts(0, 2 ** 48, (0, 0, 0), (0, 0, 0), 0),
    ic.ImuCounts(0, -1, (0, 0, 0), (0, 0, 0), 0),
    ic.ImuCounts(0, 0, (2 ** 31, 0, 0), (0, 0, 0), 0),
    ic.ImuCounts(0, 0, (0, 0, 0), (0, 0, -(2 ** 31) - 1), 0),
    ic.ImuCounts(0, 0, (0, 0, 0), (0, 0, 0), 1 << 16),
])
def test_encode_refuses_unrepresentable(bad: ic.ImuCounts) -> None:
    for enc in (ic.encode_fd_counts, icc.encode_classic_counts):
        with pytest.raises(ProtocolError) as e:
            enc(bad)
        assert e.value.reason is Reason.RANGE


def test_float_sample_needs_finite_values() -> None:
    with pytest.raises(ProtocolError) as e:
        ic.encode_fd(ic.ImuSample(0, 0, (float("nan"), 0.0, 0.0), (0.0, 0.0, 0.0), 0))
    assert e.value.reason is Reason.VALUE


# ---------------------------------------------------------------- fuzzing

@settings(max_examples=500, deadline=None)
@given(st.binary(max_size=80))
def test_fd_random_bytes_only_protocol_error(data: bytes) -> None:
    try:
        ic.decode_fd(data)
    except ProtocolError as e:
        assert e.reason in (Reason.LENGTH, Reason.CRC)


def test_fd_truncation_and_extension() -> None:
    good = ic.encode_fd_counts(EXAMPLE)
    for n in range(64):
        with pytest.raises(ProtocolError) as e:
            ic.decode_fd(good[:n])
        assert e.value.reason is Reason.LENGTH
    for extra in (b"\0", b"\0" * 8):
        with pytest.raises(ProtocolError):
            ic.decode_fd(good + extra)


def test_fd_every_single_bit_flip_detected() -> None:
    good = bytearray(ic.encode_fd_counts(EXAMPLE))
    for bit in range(64 * 8):
        bad = bytearray(good)
        bad[bit // 8] ^= 1 << (bit % 8)
        with pytest.raises(ProtocolError) as e:
            ic.decode_fd(bytes(bad))
        assert e.value.reason is Reason.CRC


def fd_fields_by_hand(data: bytes) -> tuple[int, int, int, tuple[int, ...], bool]:
    """(seq, status, t_ns, six counts, CRC passes) read from the ICD's FD byte table, whatever the CRC says."""
    signed = [int.from_bytes(data[12 + 4 * k:16 + 4 * k], "little", signed=True) for k in range(6)]
    return (int.from_bytes(data[0:2], "little"), int.from_bytes(data[2:4], "little"),
            int.from_bytes(data[4:10], "little"), tuple(signed),
            zlib.crc32(data[:60]) == int.from_bytes(data[60:64], "little"))


def _crc32_rows_by_hand(rows):
    """zlib.crc32 of each row of an (n, 60) uint8 array: the row function replay passes, written plainly."""
    assert rows.dtype == np.uint8 and rows.ndim == 2 and rows.shape[1] == 60
    return np.array([zlib.crc32(r.tobytes()) for r in rows], np.uint32)


@pytest.mark.parametrize("crc32_rows", [None, _crc32_rows_by_hand], ids=["zlib per frame", "row function"])
def test_fd_batch_matches_scalar_decoder_and_icd(crc32_rows) -> None:
    """decode_fd_batch reads every frame as the ICD and decode_fd_counts do, and flags exactly the corrupted
    ones, with its own CRC loop and with a row function (replay's compiled one, here written by hand)."""
    rnd = random.Random(11)
    frames = []
    for seq in range(2000):
        c = ic.ImuCounts(rnd.randrange(2 ** 16), rnd.randrange(2 ** 48),
                         tuple(rnd.randrange(-2 ** 31, 2 ** 31) for _ in range(3)),
                         tuple(rnd.randrange(-2 ** 31, 2 ** 31) for _ in range(3)), rnd.randrange(2 ** 16))
        data = bytearray(fd_by_hand(c))
        if seq % 3 == 0:                      # one flipped bit anywhere, the CRC field included
            bit = rnd.randrange(64 * 8)
            data[bit // 8] ^= 1 << (bit % 8)
        elif seq % 7 == 0:                    # garbage with a correct CRC: decodes as whatever it says
            data[:60] = rnd.randbytes(60)
            data[60:] = le(zlib.crc32(bytes(data[:60])), 4)
        frames.append(bytes(data))
    seq, status, t_ns, counts, crc_ok = ic.decode_fd_batch(b"".join(frames), crc32_rows)
    assert counts.shape == (2000, 6) and 600 < int((~crc_ok).sum()) <= 667
    for k, data in enumerate(frames):
        s, st_, t, cnt, ok = fd_fields_by_hand(data)
        assert (int(seq[k]), int(status[k]), int(t_ns[k]), tuple(int(v) for v in counts[k]), bool(crc_ok[k])) \
            == (s, st_, t, cnt, ok)
        if ok:
            assert ic.decode_fd_counts(data) == ic.ImuCounts(s, t, cnt[:3], cnt[3:], st_)
        else:
            with pytest.raises(ProtocolError) as e:
                ic.decode_fd_counts(data)
            assert e.value.reason is Reason.CRC


def test_fd_batch_length() -> None:
    seq, status, t_ns, counts, crc_ok = ic.decode_fd_batch(b"")
    assert len(seq) == len(status) == len(t_ns) == len(crc_ok) == 0 and counts.shape == (0, 6)
    good = ic.encode_fd_counts(EXAMPLE)
    for n in (1, 63, 65, 127):
        with pytest.raises(ProtocolError) as e:
            ic.decode_fd_batch((good * 2)[:n])
        assert e.value.reason is Reason.LENGTH


def test_classic_every_single_bit_flip_detected() -> None:
    good = icc.encode_classic_counts(EXAMPLE)
    nxt = icc.encode_classic_counts(ic.ImuCounts(EXAMPLE.seq + 1, EXAMPLE.t_ns + 5_000_000, (1, 2, 3),
                                                (4, 5, 6), 3))
    n_bits = sum(len(d) for _, d in good) * 8
    assert n_bits == 41 * 8
    for bit in range(n_bits):
        r = icc.ClassicReassembler()
        frames = [(i, bytearray(d)) for i, d in good]
        pos = bit // 8
        for k, (_, d) in enumerate(frames):
            if pos < len(d):
                d[pos] ^= 1 << (bit % 8)
                break
            pos -= len(d)
        before = r.rejected_total
        out = [r.feed_counts(i, bytes(d)) for i, d in frames]
        assert out == [None] * 6, f"bit {bit} flip accepted"
        assert r.rejected_total == before + 1
        assert [r.feed_counts(i, d) for i, d in nxt][-1] is not None
        assert r.accepted == 1


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(st.integers(BASE - 2, BASE + 9), st.binary(max_size=10)), max_size=40))
def test_reassembler_never_raises_and_recovers(frames) -> None:
    r = icc.ClassicReassembler()
    for can_id, data in frames:
        r.feed(can_id, data)
    got = [r.feed_counts(i, d) for i, d in icc.encode_classic_counts(EXAMPLE)]
    assert got[-1] == EXAMPLE


# ---------------------------------------------------------------- reassembly

def _sample(seq: int) -> list[tuple[int, bytes]]:
    c = ic.ImuCounts(seq, 5_000_000 * seq, (seq, -seq, 7), (1000 + seq, 2, -3), 3)
    return icc.encode_classic_counts(c)


def _run(frames, expect_reason: Reason | None, expect_accepted: int) -> icc.ClassicReassembler:
    r = icc.ClassicReassembler()
    out = [r.feed_counts(i, d) for i, d in frames]
    final = [r.feed_counts(i, d) for i, d in _sample(99)]
    assert final[-1] is not None and final[-1].seq == 99, "the next good sample must decode"
    assert r.accepted == expect_accepted + 1
    assert sum(1 for o in out if o is not None) == expect_accepted
    if expect_reason is None:
        assert r.rejected_total == 0
    else:
        assert r.rejected[expect_reason] == 1 and r.rejected_total == 1, r.counters()
        assert r.last_error is not None and r.last_error.reason is expect_reason
    return r


def test_reassembler_good_stream() -> None:
    _run(_sample(1) + _sample(2) + _sample(3), None, 3)


def test_reassembler_wraps_sequence() -> None:
    _run(_sample(65535) + _sample(0), None, 2)


def test_reassembler_incomplete() -> None:
    a = _sample(1)
    _run(a[:3] + a[4:] + _sample(2), Reason.INCOMPLETE, 1)
    _run(a[:5] + _sample(2), Reason.INCOMPLETE, 1)
    _run(a[1:] + _sample(2), Reason.INCOMPLETE, 1)


def test_reassembler_duplicate() -> None:
    a = _sample(1)
    _run(a[:3] + a[2:] + _sample(2), Reason.DUPLICATE, 1)
    _run(a[:1] + a + _sample(2), Reason.DUPLICATE, 1)
    _run(a + a + _sample(2), Reason.DUPLICATE, 2)
    _run(a + a[4:5] + _sample(2), Reason.DUPLICATE, 2)


def test_reassembler_out_of_order() -> None:
    a = _sample(1)
    _run([a[0], a[2], a[1], a[3], a[4], a[5]] + _sample(2), Reason.OUT_OF_ORDER, 1)
    _run([a[0], a[1], a[2], a[3], a[5], a[4]] + _sample(2), Reason.OUT_OF_ORDER, 1)


def test_reassembler_mixed() -> None:
    a, b = _sample(1), _sample(2)
    _run(a[:3] + b[3:] + _sample(3), Reason.MIXED, 1)


def test_reassembler_mixed_same_low_byte_caught_by_crc() -> None:
    a, b = _sample(1), _sample(257)
    _run(a[:3] + b[3:] + _sample(3), Reason.CRC, 1)


def test_reassembler_crc() -> None:
    a = _sample(1)
    bad = bytearray(a[3][1])
    bad[2] ^= 0x10
    _run(a[:3] + [(a[3][0], bytes(bad))] + a[4:] + _sample(2), Reason.CRC, 1)


def test_reassembler_length() -> None:
    a = _sample(1)
    _run(a[:4] + [(a[4][0], a[4][1][:4])] + a[5:] + _sample(2), Reason.LENGTH, 1)
    _run(a[:4] + [(a[4][0], a[4][1] + b"\0")] + a[5:] + _sample(2), Reason.LENGTH, 1)


def test_reassembler_ignores_other_ids() -> None:
    a = _sample(1)
    r = _run(a[:2] + [(0x7FF, b"\1\2"), (BASE + 8, bytes(64)), (BASE + 6, b"")] + a[2:], None, 1)
    assert r.ignored_frames == 3


def test_reassembler_flush() -> None:
    r = icc.ClassicReassembler()
    for i, d in _sample(4)[:2]:
        r.feed(i, d)
    r.flush()
    assert r.rejected[Reason.INCOMPLETE] == 1


def test_base_id_rules() -> None:
    ids = ic.ImuCanIds.from_base(0x100)
    assert ids.classic == (0x100, 0x101, 0x102, 0x103, 0x104, 0x105) and ids.fd == 0x108
    assert all(i & ids.filter_mask == ids.filter_id for i in ids.classic + (ids.fd,))
    for bad in (0x101, -16, 0x800, 0x7F8):
        with pytest.raises(ProtocolError):
            ic.ImuCanIds.from_base(bad)


# ---------------------------------------------------------------- remainder carry

def _exact_errors(values: np.ndarray, counts: np.ndarray, lsb: float) -> tuple[Fraction, Fraction]:
    """(min, max) of (sum of sent counts) - (exact sum of true increments / LSB), over every prefix."""
    pairs = [(float(v) / lsb).as_integer_ratio() for v in values]
    k = max(d.bit_length() - 1 for _, d in pairs)
    true_scaled = np.cumsum(np.array([n << (k - d.bit_length() + 1) for n, d in pairs], dtype=object))
    sent_scaled = np.cumsum(counts).astype(object) * (1 << k)
    err = sent_scaled - true_scaled
    return Fraction(int(err.min()), 1 << k), Fraction(int(err.max()), 1 << k)


def test_carry_checker_can_fail() -> None:
    values = np.full(1000, 0.3 * 2.0 ** -33)
    naive = np.round(values / 2.0 ** -33).astype(np.int64)
    lo, hi = _exact_errors(values, naive, 2.0 ** -33)
    assert lo < Fraction(-1, 2)


def test_carry_constant_input_1e6() -> None:
    n = 10 ** 6
    gyro = np.array([7.2921159e-5 * 0.005, -1e-9, 0.3 * 2.0 ** -33])
    accel = np.array([0.0123456789, -9.80665 * 0.005, 0.49 * 2.0 ** -29])
    enc = ice.ImuEncoder()
    dt, dv, sat = enc.quantise_batch(np.tile(gyro, (n, 1)), np.tile(accel, (n, 1)))
    assert not sat.any()
    for axis in range(3):
        for x, counts, lsb in ((gyro[axis], dt[:, axis], 2.0 ** -33), (accel[axis], dv[:, axis], 2.0 ** -29)):
            num, den = (float(x) / lsb).as_integer_ratio()
            sent = np.cumsum(counts).astype(object) * den
            true = np.arange(1, n + 1).astype(object) * num
            err = sent - true
            assert -den <= 2 * int(err.min()) and 2 * int(err.max()) <= den


def test_carry_random_input_1e6_on_grid() -> None:
    n = 10 ** 6
    rng = np.random.default_rng(20221)
    grid = 2 ** 20
    num = rng.integers(-2 ** 38, 2 ** 38, size=(n, 6))
    num[:, 3:] += 26_317 * grid
    values = num / grid
    enc = ice.ImuEncoder()
    dt, dv, _ = enc.quantise_batch(values[:, :3] * 2.0 ** -33, values[:, 3:] * 2.0 ** -29)
    counts = np.concatenate((dt, dv), axis=1)
    err = np.cumsum(counts, axis=0) * grid - np.cumsum(num, axis=0)
    assert np.abs(err).max() <= grid // 2
    assert np.abs(err[-1]).max() <= grid // 2


def test_carry_arbitrary_doubles_scalar_and_batch_agree() -> None:
    rng = np.random.default_rng(7)
    n = 4000
    dt = rng.normal(0.0, 1e-6, (n, 3))
    dv = rng.normal(0.049, 1e-4, (n, 3))
    dt[::97, 0] = 3e-14
    dv[::89, 2] = -7.5e-300
    dt[1234, 1] = 5e-324
    scalar = ice.ImuEncoder()
    rows = [scalar.quantise(a, b) for a, b in zip(dt, dv)]
    sdt = np.array([r[0] for r in rows])
    sdv = np.array([r[1] for r in rows])
    batch = ice.ImuEncoder()
    parts = [batch.quantise_batch(dt[i:i + 1000], dv[i:i + 1000]) for i in range(0, n, 1000)]
    assert (np.concatenate([p[0] for p in parts]) == sdt).all()
    assert (np.concatenate([p[1] for p in parts]) == sdv).all()
    for axis in range(3):
        for vals, cnt, lsb in ((dt[:, axis], sdt[:, axis], 2.0 ** -33), (dv[:, axis], sdv[:, axis], 2.0 ** -29)):
            lo, hi = _exact_errors(vals, cnt, lsb)
            assert Fraction(-1, 2) <= lo and hi <= Fraction(1, 2)
    fast = ice.ImuEncoder()
    smooth_dt, smooth_dv = np.round(dt * 2 ** 50) / 2 ** 50, dv
    a = fast.quantise_batch(smooth_dt, smooth_dv)
    b = ice.ImuEncoder()
    rows = [b.quantise(x, y) for x, y in zip(smooth_dt, smooth_dv)]
    assert (a[0] == np.array([r[0] for r in rows])).all() and fast.residual_lsb == b.residual_lsb


def test_encoder_saturates_and_flags() -> None:
    enc = ice.ImuEncoder()
    c = enc.encode(3, 15_000_000, (1.0, 0.0, -1.0), (0.0, -10.0, 1.0))
    assert c.dtheta == (2 ** 31 - 1, 0, -(2 ** 31)) and c.dv == (0, -(2 ** 31), 2 ** 29)
    st_ = ic.ImuStatus(c.status)
    assert ic.ImuStatus.GYRO_SATURATED in st_ and ic.ImuStatus.ACCEL_SATURATED in st_
    assert ic.ImuStatus.GYRO_VALID in st_
    # the saturated sample goes on the wire as it is: full-scale counts and both flags, CRC-valid
    assert ic.decode_fd_counts(ic.encode_fd_counts(c)) == c
    back = ic.decode_fd(ic.encode_fd_counts(c))
    assert back.dtheta == ((2 ** 31 - 1) * 2.0 ** -33, 0.0, -(2 ** 31) * 2.0 ** -33)
    assert back.dv == (0.0, -(2 ** 31) * 2.0 ** -29, 2 ** 29 * 2.0 ** -29)
    dt, dv, sat = ice.ImuEncoder().quantise_batch(np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]),
                                                 np.zeros((2, 3)))
    assert sat.tolist() == [0, int(ic.ImuStatus.GYRO_SATURATED)] and dt[1, 0] == 2 ** 31 - 1
    with pytest.raises(ProtocolError):
        enc.quantise((float("inf"), 0.0, 0.0), (0.0, 0.0, 0.0))


def test_encoder_scalar_constant_run() -> None:
    enc = ice.ImuEncoder()
    x = 0.1 * 2.0 ** -29
    sent = 0
    for i in range(1, 20001):
        _, dv, _ = enc.quantise((0.0, 0.0, 0.0), (x, 0.0, 0.0))
        sent += dv[0]
        assert abs(Fraction(sent) - i * Fraction(x / 2.0 ** -29)) <= Fraction(1, 2)
    assert sent == 2000


# ---------------------------------------------------------------- bus load

def test_frame_bits_by_hand() -> None:
    # Classic, 11-bit ID, s data bytes: 34 + 8s bits SOF..CRC, floor((33 + 8s)/4) stuff bits, 10 tail, 3 IFS.
    assert bl.classic_frame_bits(8) == 34 + 64 + 24 + 10 + 3 == 135
    assert bl.classic_frame_bits(5) == 34 + 40 + 18 + 13 == 105
    assert bl.classic_frame_bits(7) == 34 + 56 + 22 + 13 == 125
    assert bl.classic_frame_bits(8, extended=True) == 54 + 64 + 29 + 13 == 160
    # FD, 64 bytes: nominal 17 + 4 stuff + 13; data 1 + 4 + 512 + (133 - 4) + 4 + 21 + 7.
    assert bl.fd_frame_bits(64) == (34, 678)
    # FD, 8 bytes: stuff total floor((17 + 69 - 1)/4) = 21; CRC-17 with 6 fixed stuff bits.
    assert bl.fd_frame_bits(8) == (34, 69 + 17 + 4 + 17 + 6)


def test_bus_load_by_hand() -> None:
    classic = 200 * (3 * 135 + 2 * 105 + 125) / 1e6
    assert classic == pytest.approx(0.148, abs=1e-12) and bl.bus_load("classic") == pytest.approx(classic)
    assert bl.bus_load("classic") <= 0.15
    assert bl.bus_load("fd", data_bitrate=5e6) == pytest.approx(200 * (34e-6 + 678 / 5e6))
    assert bl.bus_load("fd", data_bitrate=5e6) == pytest.approx(0.03392)
    assert bl.bus_load("fd", data_bitrate=2e6) == pytest.approx(0.0746)
    assert bl.bus_load("fd") == pytest.approx(200 * 712e-6)
    assert bl.bus_load("classic", nominal_bitrate=500e3) == pytest.approx(0.296)


def test_sequence_of_random_samples_through_both_framings() -> None:
    rnd = random.Random(3)
    r = icc.ClassicReassembler(0x7F0)
    for seq in range(300):
        c = ic.ImuCounts(seq, rnd.randrange(2 ** 48), tuple(rnd.randrange(-2 ** 31, 2 ** 31) for _ in range(3)),
                         tuple(rnd.randrange(-2 ** 31, 2 ** 31) for _ in range(3)), rnd.randrange(2 ** 16))
        assert [r.feed_counts(i, d) for i, d in icc.encode_classic_counts(c, 0x7F0)][-1] == c
        assert ic.decode_fd_counts(ic.encode_fd_counts(c)) == c


def test_moved_names_still_reachable_from_imu_can() -> None:
    """Callers' ``imu_can.X`` keeps working for the names that moved to the companion modules."""
    from protocols import imu_can_dbc
    assert ic.ClassicReassembler is icc.ClassicReassembler and ic.encode_classic_counts is icc.encode_classic_counts
    assert ic.ImuEncoder is ice.ImuEncoder and ic.bus_load is bl.bus_load and ic.dbc_text is imu_can_dbc.dbc_text
    with pytest.raises(AttributeError):
        ic.no_such_name


# -- what mutation testing (benchmarks/mutation.sh) found unguarded -------------------------------
def test_codec_errors_say_what_is_wrong_in_one_line() -> None:
    # the project's rule: a failure is one line naming what to fix (here: the byte count, the CRC,
    # the sample that does not fit)
    good = ic.encode_fd_counts(ic.ImuCounts(7, 5_000_000, (1, 2, 3), (4, 5, 6), int(ic.NOMINAL_STATUS)))
    cases = [(lambda: ic.decode_fd(good[:63]), Reason.LENGTH, ("63 bytes", "64")),
             (lambda: ic.decode_fd(good[:-1] + bytes([good[-1] ^ 1])), Reason.CRC, ("CRC-32",)),
             (lambda: ic.decode_fd_batch(good + b"\0"), Reason.LENGTH, ("65 bytes", "multiple of 64")),
             (lambda: ic.encode_fd_counts(ic.ImuCounts(7, 1 << 48, (0,) * 3, (0,) * 3, 0)), Reason.RANGE,
              ("seq=7", f"t_ns={1 << 48}", "does not fit"))]
    for call, reason, words in cases:
        with pytest.raises(ProtocolError) as e:
            call()
        assert e.value.reason is reason
        assert isinstance(e.value.detail, str) and "\n" not in e.value.detail
        assert all(w in e.value.detail for w in words), e.value.detail
    # the RANGE error also says why (struct's own message), not an empty "()"
    with pytest.raises(ProtocolError) as e:
        ic.encode_fd_counts(ic.ImuCounts(1, 0, (2 ** 31,) * 3, (0,) * 3, 0))
    assert "()" not in e.value.detail and "(None)" not in e.value.detail


def test_encode_fd_takes_counts_as_they_are_and_samples_rounded() -> None:
    c = ic.ImuCounts(9, 45_000_000, (-5, 0, 2 ** 31 - 1), (3, -(2 ** 31), 1), int(ic.NOMINAL_STATUS))
    assert ic.encode_fd(c) == ic.encode_fd_counts(c)
    s = ic.sample_of(9, 45_000_000, -5, 0, 2 ** 31 - 1, 3, -(2 ** 31), 1, int(ic.NOMINAL_STATUS))
    assert ic.encode_fd(s) == ic.encode_fd_counts(c)


def test_batch_decoder_returns_integers_as_documented() -> None:
    # int64 everywhere: a float64 array would round counts above 2^53 and time tags near 2^48 ns
    c = ic.ImuCounts(65535, (1 << 48) - 1, (2 ** 31 - 1, -(2 ** 31), 1), (-1, 0, 2 ** 30), 0xFFFF)
    seq, status, t_ns, counts, ok = ic.decode_fd_batch(ic.encode_fd_counts(c) * 2)
    for a in (seq, status, t_ns, counts):
        assert a.dtype == np.int64
    assert ok.dtype == bool and ok.all()
    assert seq.tolist() == [65535] * 2 and status.tolist() == [0xFFFF] * 2 and t_ns.tolist() == [(1 << 48) - 1] * 2
    assert counts[0].tolist() == [2 ** 31 - 1, -(2 ** 31), 1, -1, 0, 2 ** 30]


def test_names_that_moved_are_still_reachable_and_others_are_not() -> None:
    from protocols import imu_can_classic as icc
    for name in ("encode_classic", "decode_classic_counts"):
        vars(ic).pop(name, None)  # as on first use (the module keeps what it looked up once)
    assert ic.encode_classic is icc.encode_classic and ic.decode_classic_counts is icc.decode_classic_counts
    with pytest.raises(AttributeError, match="no_such_name"):
        ic.no_such_name  # noqa: B018


def test_base_id_range_ends_are_both_usable_and_its_error_names_the_rule() -> None:
    # the ICD: an 11-bit identifier, a multiple of 16, at most 0x7F0 (0x7F0 + 5 = 0x7F5 fits 11 bits)
    assert ic.ImuCanIds.from_base(0).classic == (0, 1, 2, 3, 4, 5)
    assert ic.ImuCanIds.from_base(0x7F0).classic[-1] == 0x7F5
    for bad in (-16, 0x800, 0x101, 1.0 * 0x100):
        with pytest.raises(ProtocolError) as e:
            ic.ImuCanIds.from_base(bad)
        assert e.value.reason is Reason.RANGE and "multiple of 0x10" in e.value.detail


def test_a_non_finite_increment_is_refused_with_its_reason() -> None:
    with pytest.raises(ProtocolError) as e:
        ic.ImuSample(1, 0, (float("nan"), 0.0, 0.0), (0.0,) * 3, 0).to_counts()
    assert e.value.reason is Reason.VALUE and "finite" in e.value.detail


# -- decode_classic_counts: a sample already grouped (the ICD's lengths and counters, its CRC-16) --------------

ICD_CLASSIC_LENGTHS = (8, 8, 8, 5, 5, 7)  # IMU_CAN_ICD.md, classic framing: frames 0..5


@given(counts_st)
@settings(max_examples=100, deadline=None)
def test_decode_classic_counts_equals_the_reassembler(c: ic.ImuCounts) -> None:
    """Two decoders of one layout: the grouped-sample decoder and the live reassembler give the same sample."""
    frames = icc.encode_classic_counts(c, BASE)
    r = icc.ClassicReassembler(BASE)
    assert [r.feed_counts(i, d) for i, d in frames][-1] == icc.decode_classic_counts([d for _, d in frames]) == c


def test_decode_classic_counts_refuses_what_the_icd_does_not_allow() -> None:
    p = [d for _, d in classic_by_hand(EXAMPLE)]
    assert tuple(map(len, p)) == ICD_CLASSIC_LENGTHS

    def reason(payloads) -> tuple[Reason, str]:
        with pytest.raises(ProtocolError) as e:
            icc.decode_classic_counts(payloads)
        return e.value.reason, str(e.value)

    # five frames, seven, frame 4 a byte long, frame 0 a byte short, frames 2 and 3 swapped (8 and 5 bytes)
    for bad in (p[:5], p + [p[5]], p[:4] + [p[4] + b"\0"] + p[5:], [p[0][:7]] + p[1:], p[:2] + [p[3], p[2]] + p[4:]):
        assert reason(bad) == (Reason.LENGTH, "length: classic IMU sample needs six frames of 8, 8, 8, 5, 5, 7 bytes")
    for k in range(1, 6):  # any frame 1..5 whose counter byte is not frame 0's low sequence byte
        q = list(p)
        q[k] = bytes([q[k][0] ^ 0x01]) + q[k][1:]
        assert reason(q) == (Reason.MIXED, "mixed: classic IMU frames carry different sample counters")
    q = list(p)
    q[0] = bytes([q[0][0], q[0][1] ^ 0x01]) + q[0][2:]  # the high sequence byte: only the CRC-16 sees it
    assert reason(q) == (Reason.CRC, "crc: classic IMU sample CRC-16 mismatch")
    assert reason(p[:3] + [p[4], p[3]] + p[5:])[0] is Reason.CRC  # frames 3 and 4: same lengths and counters


# -- the reassembler's length rule, counters and messages --------------------------------------------------------

def test_reassembler_bad_length_frame_0_while_assembling_ends_that_sample_too() -> None:
    """A frame 0 of the wrong length while sample 1 is being assembled: sample 1 is INCOMPLETE (it stopped
    after frame 2) and the bad frame is rejected for its LENGTH; sample 2's frames 1..5 are dropped
    uncounted as rejections, and sample 3 decodes."""
    a, b = _sample(1), _sample(2)
    r = icc.ClassicReassembler()
    out = [r.feed_counts(i, d) for i, d in a[:3] + [(b[0][0], b[0][1][:7])] + b[1:] + _sample(3)]
    assert [o.seq for o in out if o is not None] == [3]
    assert r.rejected[Reason.INCOMPLETE] == 1 and r.rejected[Reason.LENGTH] == 1 and r.rejected_total == 2
    assert r.dropped_frames == 5 and r.accepted == 1
    assert str(r.last_error) == f"length: frame 0 has 7 bytes, expected {ICD_CLASSIC_LENGTHS[0]}"


def test_reassembler_bad_length_names_the_frame_the_sample_and_the_icd_length() -> None:
    a = _sample(1)
    r = icc.ClassicReassembler()
    for i, d in a[:4] + [(a[4][0], a[4][1][:4])] + a[5:]:
        assert r.feed_counts(i, d) is None
    assert str(r.last_error) == f"length: sample 1: frame 4 has 4 bytes, expected {ICD_CLASSIC_LENGTHS[4]}"
    assert r.rejected_total == 1 and r.dropped_frames == 1  # frame 5 of the broken sample
    r = icc.ClassicReassembler()  # idle: a bad frame 0 alone
    assert r.feed_counts(a[0][0], a[0][1] + b"\0") is None
    assert str(r.last_error) == "length: frame 0 has 9 bytes, expected 8" and r.rejected_total == 1
    for i, d in a[1:]:  # the rest of its sample: dropped, not rejected again
        assert r.feed_counts(i, d) is None
    assert r.rejected_total == 1 and r.dropped_frames == 5


def test_reassembler_flush_names_the_sample_and_its_last_frame() -> None:
    r = icc.ClassicReassembler()
    for i, d in _sample(4)[:2]:
        r.feed(i, d)
    r.flush()
    assert str(r.last_error) == "incomplete: sample 4 ended after frame 1"
    r.flush()  # idle now: nothing more to reject
    assert r.rejected_total == 1
    assert [r.feed_counts(i, d) for i, d in _sample(5)][-1].seq == 5  # a new sample after the flush


def test_reassembler_says_what_it_rejected_and_counts_every_rejection() -> None:
    """Each rejection's message names the frame and sample (what an operator reads in the log), and a
    second rejection of a kind counts twice.  Expected texts follow the ICD's frame numbering (0..5)."""
    a, b = _sample(1), _sample(257)  # 257: the same counter low byte (1) as sample 1

    def last_error(frames) -> str:
        r = icc.ClassicReassembler()
        for i, d in frames:
            r.feed_counts(i, d)
        return str(r.last_error)

    assert last_error(a[:3] + _sample(2)[3:4]) == "mixed: frame 3 has counter low byte 2, sample 1 has 1"
    assert last_error(a[:3] + a[2:3]) == "duplicate: frame 2 of sample 1 arrived twice"
    assert last_error(a[:1] + a[:1]) == "duplicate: frame 0 of sample 1 arrived twice"
    assert last_error(a + a[:1]) == "duplicate: sample 1 arrived twice"
    assert last_error(a + a[4:5]) == "duplicate: frame 4 repeats a frame of finished sample 1"
    assert last_error([a[0], a[2], a[1]]) == "out_of_order: frame 1 of sample 1 arrived after frame 2"
    assert last_error(a[2:3]) == "incomplete: frame 2 (counter low byte 1) arrived without its frame 0"
    assert last_error(a[:3] + b[:1]) == "incomplete: sample 1 ended after frame 2"  # 257 is another sample
    assert last_error(b[:1] + b[:1]) == "duplicate: frame 0 of sample 257 arrived twice"  # both bytes of frame 0
    bad = bytearray(a[3][1])
    bad[2] ^= 0x10
    crc_bad = a[:3] + [(a[3][0], bytes(bad))] + a[4:]
    assert last_error(crc_bad) == "crc: sample 1: classic IMU sample CRC-16 mismatch"
    r = icc.ClassicReassembler()
    for i, d in crc_bad + _sample(2) + crc_bad:
        r.feed_counts(i, d)
    assert r.rejected[Reason.CRC] == 2 and r.accepted == 1


def test_reassembler_after_a_crc_failure_the_sample_is_not_a_finished_one() -> None:
    """A sample that failed its CRC was never accepted: its frames seen again are a new start (frame 0) or
    frames without their frame 0, not repeats of a finished sample."""
    a = _sample(1)
    bad = bytearray(a[3][1])
    bad[2] ^= 0x10
    r = icc.ClassicReassembler()
    for i, d in a[:3] + [(a[3][0], bytes(bad))] + a[4:] + a[4:5]:
        r.feed_counts(i, d)
    assert str(r.last_error) == "incomplete: frame 4 (counter low byte 1) arrived without its frame 0"
    r = icc.ClassicReassembler()
    out = [r.feed_counts(i, d) for i, d in a[:3] + [(a[3][0], bytes(bad))] + a[4:] + a]
    assert out[-1] is not None and out[-1].seq == 1 and r.rejected_total == 1  # sent again whole: accepted


def test_reassembler_sequence_zero_and_a_stray_frame_before_any_sample() -> None:
    z = _sample(0)
    r = icc.ClassicReassembler()
    for i, d in z + z[2:3]:  # sample 0 is a finished sample like any other
        r.feed_counts(i, d)
    assert str(r.last_error) == "duplicate: frame 2 repeats a frame of finished sample 0"
    s255 = _sample(255)
    r = icc.ClassicReassembler()
    r.feed_counts(*s255[1])  # before any sample, a frame whose counter byte is 255: no sample to repeat
    assert str(r.last_error) == "incomplete: frame 1 (counter low byte 255) arrived without its frame 0"


def test_reassembler_flush_after_frame_0_and_a_repeat_after_the_flush() -> None:
    a = _sample(4)
    r = icc.ClassicReassembler()
    r.feed_counts(*a[0])
    r.flush()
    assert str(r.last_error) == "incomplete: sample 4 ended after frame 0"
    r = icc.ClassicReassembler()
    for i, d in a:
        r.feed_counts(i, d)
    r.flush()  # nothing being assembled: the finished sample stays the last one
    assert r.rejected_total == 0
    assert [r.feed_counts(i, d) for i, d in a][-1] is None and str(r.last_error) == "duplicate: sample 4 arrived twice"


def test_decode_classic_counts_frame_0_counter_against_the_rest() -> None:
    p = [d for _, d in classic_by_hand(EXAMPLE)]
    q = [bytes([p[0][0] ^ 0x01]) + p[0][1:]] + p[1:]  # frame 0's low sequence byte alone differs
    with pytest.raises(ProtocolError) as e:
        icc.decode_classic_counts(q)
    assert e.value.reason is Reason.MIXED


def test_encode_classic_takes_counts_or_a_sample_and_the_base_identifier() -> None:
    assert icc.encode_classic(EXAMPLE, 0x340) == icc.encode_classic_counts(EXAMPLE, 0x340)
    frames = icc.encode_classic(ic.sample_of(*(EXAMPLE.seq, EXAMPLE.t_ns, *EXAMPLE.dtheta, *EXAMPLE.dv,
                                                EXAMPLE.status)), 0x340)
    assert [i for i, _ in frames] == list(ic.ImuCanIds.from_base(0x340).classic)
    assert frames == icc.encode_classic_counts(EXAMPLE, 0x340)


def test_classic_encoder_says_which_field_does_not_fit() -> None:
    """The time tag has 48 bits (ICD); a count is an int32: the RANGE error says which limit was hit."""
    with pytest.raises(ProtocolError) as e:
        icc.encode_classic_counts(ic.ImuCounts(1, 2 ** 48, (1, 2, 3), (4, 5, 6), 0))
    assert e.value.reason is Reason.RANGE and str(e.value).endswith("(time tag outside 0..2^48-1 ns)")
    with pytest.raises(ProtocolError) as e:
        icc.encode_classic_counts(ic.ImuCounts(1, 5, (2 ** 31, 2, 3), (4, 5, 6), 0))
    assert e.value.reason is Reason.RANGE and "2147483647" in str(e.value)  # the int32 bound, from struct


def test_reassembler_counters_by_name() -> None:
    r = icc.ClassicReassembler()
    assert r.last_error is None and r.counters() == {
        "accepted": 0, **{f"rejected.{x.value}": 0 for x in icc._SAMPLE_REASONS}, "ignored_frames": 0,
        "dropped_frames": 0}
    a = _sample(1)
    # frame 2 lost (3..5 still in order): sample 1 is incomplete when sample 2's frame 0 comes; then a
    # repeat of sample 2's frame 5 rejected, and sample 3's frames after a frame 0 of the wrong length dropped
    s2 = _sample(2)
    for i, d in a[:2] + [(0x7FF, b"")] + a[3:] + s2 + s2[5:] + [(s2[0][0], b"\0")] + _sample(3)[1:]:
        r.feed_counts(i, d)
    assert r.counters() == {"accepted": 1, "rejected.length": 1, "rejected.crc": 0, "rejected.incomplete": 1,
                            "rejected.duplicate": 1, "rejected.out_of_order": 0, "rejected.mixed": 0,
                            "ignored_frames": 1, "dropped_frames": 5}
