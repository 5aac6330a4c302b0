"""The CAN side of the input gate (services/navigator/gate_io.py): what a received frame becomes, and how the
frames that are not this IMU's are counted.

Expected values come from the ICD (protocols/IMU_CAN_ICD.md): an IMU owns the 16 identifiers of
its block ``B .. B + 15`` (FD frame, classic frames ``B .. B + 5``, authenticator ``B + 6``), so a
foreign 11-bit identifier is counted under its block, ``id & 0x7F0``; identifiers above 0x7FF are
29-bit.  Mutation testing (benchmarks/mutation.sh) found no test of these counts, of the error-frame
path or of the decoder's messages; each test names what it stands against.
"""
from __future__ import annotations

import logging

import numpy as np

from hil import kernel as kn
from protocols import imu_can, imu_can_auth as auth, imu_can_classic as icc
from services.navigator.gate_io import Collector, Counters, CanImuDecoder, RejectCounter, count_other_frames, other_can_key
from services.navigator.input_gate import InputGate

P = 5_000_000
SIGMA = {"gyro": 1e-7, "accel": 1e-5}
SAMPLE = imu_can.ImuSample(7, 7 * P, (1e-5, -2e-5, 3e-5), (0.01, -0.02, 0.049), int(imu_can.NOMINAL_STATUS))


def _gate() -> InputGate:
    return InputGate(Collector(0), P, True, SIGMA)


def test_a_foreign_identifier_is_counted_under_its_16_identifier_block():
    assert other_can_key(0x000) == "other.can.0x000" and other_can_key(0x00F) == "other.can.0x000"
    assert other_can_key(0x118) == "other.can.0x110"
    assert other_can_key(0x7FF) == "other.can.0x7F0" and other_can_key(0x7F0) == "other.can.0x7F0"
    assert other_can_key(0x800) == "other.can.extended" and other_can_key(0x1FFFFFFF) == "other.can.extended"


def test_many_foreign_frames_at_once_are_counted_as_one_at_a_time():
    """Replay's bulk count equals :func:`other_can_key` frame by frame, at both ends of the 11-bit
    range and just past it."""
    ids = [0x000, 0x00F, 0x118, 0x7F0, 0x7FF, 0x7FF, 0x800, 0x1FFFFFFF, 0x110]
    bulk = Counters()
    count_other_frames(bulk, np.array(ids))
    expect: dict[str, int] = {}
    for i in ids:
        expect[other_can_key(i)] = expect.get(other_can_key(i), 0) + 1
    assert expect == {"other.can.0x000": 2, "other.can.0x110": 2, "other.can.0x7F0": 3, "other.can.extended": 2}
    assert {k: v for k, v in bulk.snapshot().items() if k.startswith("other.")} == expect


def test_the_decoder_counts_foreign_frames_in_the_gates_counters_and_needs_none():
    """Another IMU's FD frame (base 0x110) on this IMU's bus (base 0x100) is ignored and counted
    under its block; a gate without counters (the recorder's :class:`RejectCounter`) takes the frame
    just as quietly."""
    g = _gate()
    dec = CanImuDecoder(g, 0x100)
    assert dec.frame(0x110 + 15, imu_can.encode_fd(SAMPLE)) is None
    assert g.counters.snapshot()["other.can.0x110"] == 1
    quiet = RejectCounter()
    assert CanImuDecoder(quiet, 0x100).frame(0x118, imu_can.encode_fd(SAMPLE)) is None and quiet.counts == {}


def test_an_error_frame_is_rejected_as_such_and_said(caplog):
    g = _gate()
    with caplog.at_level(logging.WARNING, logger="qhil"):
        assert CanImuDecoder(g).frame(0, b"", is_error_frame=True) is None
    assert g.counters.snapshot()["imu.rejected.error_frame"] == 1
    assert "imu: rejected input (error_frame): CAN error frame" in caplog.records[0].getMessage()


def test_a_bad_fd_frame_is_rejected_by_its_reason_and_the_log_says_what_was_wrong(caplog):
    g = _gate()
    bad = bytearray(imu_can.encode_fd(SAMPLE))
    bad[5] ^= 0x01
    with caplog.at_level(logging.WARNING, logger="qhil"):
        assert CanImuDecoder(g).frame(imu_can.ImuCanIds.from_base().fd, bytes(bad)) is None
    assert g.counters.snapshot()["imu.rejected.crc"] == 1
    msg = caplog.records[0].getMessage()
    assert "(crc)" in msg and "CRC" in msg.split("(crc):")[1]


def test_classic_reassembly_failures_are_each_counted_once_by_reason(caplog):
    """Frames 0..5 of one sample with frame 3 left out, twice: the reassembler gives up on each
    sample once (``incomplete``), and each is counted once, not once per frame seen since; the log
    line gives the reassembler's own account (which sample, where it ended)."""
    g = _gate()
    dec = CanImuDecoder(g)
    with caplog.at_level(logging.WARNING, logger="qhil"):
        for seq in (1, 2):
            s = imu_can.ImuSample(seq, seq * P, SAMPLE.dtheta, SAMPLE.dv, SAMPLE.status)
            for n, (arb, data) in enumerate(icc.encode_classic(s)):
                if n != 3:
                    dec.frame(arb, data)
    (msg,) = [r.getMessage() for r in caplog.records]
    assert "(incomplete): " in msg and "sample 1 " in msg.split("(incomplete): ")[1]
    good = imu_can.ImuSample(3, 3 * P, SAMPLE.dtheta, SAMPLE.dv, SAMPLE.status)
    out = [dec.frame(arb, data) for arb, data in icc.encode_classic(good)]
    assert out[-1] is not None and out[-1].seq == 3
    rejected = {k: v for k, v in g.counters.snapshot().items() if k.startswith("imu.rejected.") and v}
    assert rejected == {"imu.rejected.incomplete": 2}


def test_a_keyless_decoder_says_an_authenticated_fd_frame_is_taken_unverified(caplog):
    g = _gate()
    fd_id = imu_can.ImuCanIds.from_base().fd
    data = auth.sign_fd(auth.CanAuthKey(bytes(range(16))), fd_id, imu_can.encode_fd(SAMPLE))
    with caplog.at_level(logging.WARNING, logger="qhil"):
        assert CanImuDecoder(g).frame(fd_id, data).seq == 7
    assert g.counters.snapshot()["imu.auth.unverified"] == 1
    assert "FD frame seq=7 has AuthProfile 1" in caplog.records[0].getMessage()


def test_the_recorders_reject_counter_counts_by_reason():
    r = RejectCounter()
    for reason in ("crc", "length", "crc"):
        r.reject("imu", reason, "detail")
    assert r.counts == {"crc": 2, "length": 1}


def test_the_replay_sink_files_each_window_under_its_own_sensor():
    """A gyro window fills the gyro slots of its row, an accel window the accel slots
    (:func:`hil.navigator.set_window_row`), each with its integral and valid flag."""
    c = Collector(0)
    c.add_cold_atom("gyro", 0, 10, (1.0, 2.0, 3.0), (0.1,) * 3, True)
    c.add_cold_atom("accel", 0, 10, (4.0, 5.0, 6.0), (0.2,) * 3, True)
    row = c.windows[(0, 10)]
    assert row[kn.W_VALID_G] == 1.0 and row[kn.W_VALID_G + 1] == 1.0
    assert row[kn.W_GYRO:kn.W_GYRO + 3].tolist() == [1.0, 2.0, 3.0]
    assert row[kn.W_GYRO + 3:kn.W_GYRO + 6].tolist() == [4.0, 5.0, 6.0]
