"""The shipped DBC, the codec's layout table and the codec's bytes agree (cantools as the independent decoder)."""

from __future__ import annotations

import zlib
from pathlib import Path

import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import protocols
from protocols import can_bus_load as bl, imu_can as ic, imu_can_classic as icc, imu_can_dbc as dbc

DBC_PATH = Path(protocols.__file__).parent / "qhil_imu.dbc"
BASE = 0x100


@pytest.fixture(scope="module")
def db():
    return cantools.database.load_file(str(DBC_PATH), strict=True)


def test_dbc_file_is_the_rendered_layout() -> None:
    assert DBC_PATH.read_text() == dbc.dbc_text(BASE)


def test_every_frame_and_signal_matches_layout(db) -> None:
    assert {m.frame_id for m in db.messages} == {BASE + f.id_offset for f in ic.FRAMES}
    assert db.dbc.attributes["BusType"].value == "CAN FD"
    for frame in ic.FRAMES:
        msg = db.get_message_by_frame_id(BASE + frame.id_offset)
        assert msg.name == frame.name
        assert msg.length == frame.length
        assert msg.is_fd is frame.is_fd
        assert not msg.is_extended_frame
        assert [s.name for s in msg.signals] == [s.name for s in frame.signals]
        for sig in frame.signals:
            dbc_sig = msg.get_signal_by_name(sig.name)
            assert dbc_sig.byte_order == "little_endian"
            assert dbc_sig.start == sig.start_bit
            assert dbc_sig.length == sig.length
            assert dbc_sig.is_signed is sig.signed
            assert dbc_sig.scale == sig.scale
            assert dbc_sig.offset == 0
            assert (dbc_sig.unit or "") == sig.unit


def _as_dbc(sig: ic.SignalLayout) -> tuple:
    return sig.name, sig.start_bit, sig.length, sig.signed, sig.scale, sig.unit, sig.comment


def _of_dbc(sig) -> tuple:
    return sig.name, sig.start, sig.length, sig.is_signed, sig.scale, sig.unit or "", sig.comment


def test_the_layout_helpers_called_again_give_the_shipped_dbc(db) -> None:
    """FRAMES is built once, at import, by helpers: the status bits, an increment, a field's byte.  Called
    again here, each gives the shipped DBC's signals (cantools: start bit, length, sign, scale, unit,
    comment), so a change to one shows here and not only in what the import left behind (mutation
    testing can switch a mutant on only after the import)."""
    for frame in ("IMU_FD", "IMU_C0"):  # the status word at bit 16, after the 16-bit sequence number
        msg = db.get_message_by_name(frame)
        status = ic._status_signals(16)
        assert [s.name for s in status] == [s.name for s in msg.signals[1:10]]
        assert [_as_dbc(s) for s in status] == [_of_dbc(s) for s in msg.signals[1:10]]
    increments = [s for m in db.messages for s in m.signals if s.name.startswith(("DeltaTheta", "DeltaVel"))]
    assert len(increments) == 12  # six in the FD frame, one in each classic frame
    for s in increments:
        assert _as_dbc(ic._incr(s.name, s.start)) == _of_dbc(s)
    for s in db.get_message_by_name("IMU_FD").signals:  # the byte a signal's lowest bit is in
        at = ic._byte(ic.FD_FRAME, s.name)
        assert type(at) is int and at == s.start // 8, s.name


def test_scales_are_the_icd_lsbs(db) -> None:
    fd = db.get_message_by_name("IMU_FD")
    assert fd.get_signal_by_name("DeltaThetaX").scale == 2.0 ** -33
    assert fd.get_signal_by_name("DeltaVelZ").scale == 2.0 ** -29
    assert db.get_message_by_name("IMU_C2").get_signal_by_name("TimeTagHi").scale == 2 ** 24


def test_classic_load_at_most_15_percent_for_dbc_lengths(db) -> None:
    lengths = [db.get_message_by_frame_id(BASE + k).length for k in range(6)]
    bits = sum(bl.classic_frame_bits(n) for n in lengths)
    assert 200 * bits / 1e6 <= 0.15


counts_st = st.builds(
    ic.ImuCounts, st.integers(0, 0xFFFF), st.integers(0, 2 ** 48 - 1),
    st.tuples(*[st.integers(-2 ** 31, 2 ** 31 - 1)] * 3), st.tuples(*[st.integers(-2 ** 31, 2 ** 31 - 1)] * 3),
    st.integers(0, 0xFFFF))

FLAG_NAMES = ("GyroValid", "AccelValid", "GyroSaturated", "AccelSaturated", "BitFail", "WarmUp",
              "TimeNotSynced", "FaultInjection")


def _check_common(raw: dict, c: ic.ImuCounts) -> None:
    for bit, name in enumerate(FLAG_NAMES):
        assert raw[name] == (c.status >> bit) & 1
    assert raw["StatusSpare"] == c.status >> 8


@settings(max_examples=150, deadline=None)
@given(counts_st)
def test_cantools_decodes_fd_frames_like_qhil(c: ic.ImuCounts) -> None:
    db = cantools.database.load_file(str(DBC_PATH))
    msg = db.get_message_by_name("IMU_FD")
    data = ic.encode_fd_counts(c)
    raw = msg.decode(data, scaling=False)
    assert raw["Seq"] == c.seq and raw["TimeTag"] == c.t_ns
    _check_common(raw, c)
    assert (raw["DeltaThetaX"], raw["DeltaThetaY"], raw["DeltaThetaZ"]) == c.dtheta
    assert (raw["DeltaVelX"], raw["DeltaVelY"], raw["DeltaVelZ"]) == c.dv
    assert raw["Crc32"] == zlib.crc32(data[:60])
    phys = msg.decode(data)
    s = ic.decode_fd(data)
    assert (phys["DeltaThetaX"], phys["DeltaThetaY"], phys["DeltaThetaZ"]) == s.dtheta
    assert (phys["DeltaVelX"], phys["DeltaVelY"], phys["DeltaVelZ"]) == s.dv


@settings(max_examples=150, deadline=None)
@given(counts_st)
def test_cantools_decodes_classic_frames_like_qhil(c: ic.ImuCounts) -> None:
    db = cantools.database.load_file(str(DBC_PATH))
    frames = icc.encode_classic_counts(c, BASE)
    raw = {}
    phys = {}
    for can_id, data in frames:
        msg = db.get_message_by_frame_id(can_id)
        decoded = msg.decode(data, scaling=False)
        raw.update({(msg.name, k): v for k, v in decoded.items()})
        phys.update({(msg.name, k): v for k, v in msg.decode(data).items()})
    assert raw[("IMU_C0", "Seq")] == c.seq
    assert all(raw[(f"IMU_C{k}", "SeqLo")] == c.seq & 0xFF for k in range(1, 6))
    _check_common({k[1]: v for k, v in raw.items() if k[0] == "IMU_C0"}, c)
    assert raw[("IMU_C1", "TimeTagLo")] + (raw[("IMU_C2", "TimeTagHi")] << 24) == c.t_ns
    assert phys[("IMU_C1", "TimeTagLo")] + phys[("IMU_C2", "TimeTagHi")] == c.t_ns
    assert (raw[("IMU_C0", "DeltaThetaX")], raw[("IMU_C1", "DeltaThetaY")], raw[("IMU_C2", "DeltaThetaZ")]) == c.dtheta
    assert (raw[("IMU_C3", "DeltaVelX")], raw[("IMU_C4", "DeltaVelY")], raw[("IMU_C5", "DeltaVelZ")]) == c.dv
    assert raw[("IMU_C5", "Crc16")] == ic.crc16_ccitt_false(b"".join(d for _, d in frames)[:39])
    s = c.to_sample()
    assert phys[("IMU_C1", "DeltaThetaY")] == s.dtheta[1] and phys[("IMU_C4", "DeltaVelY")] == s.dv[1]


@settings(max_examples=60, deadline=None)
@given(counts_st)
def test_frames_encoded_by_cantools_decode_in_qhil(c: ic.ImuCounts) -> None:
    db = cantools.database.load_file(str(DBC_PATH))
    values = {"Seq": c.seq, "TimeTag": c.t_ns, "StatusSpare": c.status >> 8, "Crc32": 0, "AuthProfile": 0, "Mac": 0}
    values.update({n: (c.status >> b) & 1 for b, n in enumerate(FLAG_NAMES)})
    values.update(zip(("DeltaThetaX", "DeltaThetaY", "DeltaThetaZ"), c.dtheta))
    values.update(zip(("DeltaVelX", "DeltaVelY", "DeltaVelZ"), c.dv))
    body = bytearray(db.get_message_by_name("IMU_FD").encode(values, scaling=False))
    body[60:64] = zlib.crc32(bytes(body[:60])).to_bytes(4, "little")
    assert ic.decode_fd_counts(bytes(body)) == c


def test_icd_table_matches_frame_layout() -> None:
    """The bit-layout table of protocols/IMU_CAN_ICD.md lists exactly the signals of FRAMES."""
    from pathlib import Path

    from protocols import imu_can as ic
    icd = (Path(ic.__file__).parent / "IMU_CAN_ICD.md").read_text()
    rows = set()
    for line in icd.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 9 and cells[0].startswith("IMU_"):
            rows.add((cells[0], int(cells[1].split()[0], 16), int(cells[2]), cells[3], int(cells[4]), int(cells[5]),
                      cells[6] == "int"))
    expected = {(f.name, ic.DEFAULT_BASE_ID + f.id_offset, f.length, s.name, s.start_bit, s.length, s.signed)
                for f in ic.FRAMES for s in f.signals}
    assert rows == expected
