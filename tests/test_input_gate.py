"""The input gate (services/navigator/input_gate.py): its rules one by one, its state round trip, and the
live service and replay agreeing on a stream that carries every fault kind.

Expected values come from the rules as the module docstring states them (a 200 Hz stream, 5 ms
apart, consecutive 16-bit sequence numbers; REORDER_NS = 4 periods; a bridged row is the last
accepted row scaled to its interval), worked out by hand here, never from the gate's own output.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from protocols import imu_can, zenoh_messages as zm
from services.navigator.gate_io import Collector
from services.navigator.imu_reorder import REORDER_NS
from services.navigator.input_gate import LONG_GAP_NS, RESYNC_SAMPLES, TROUBLE_HOLD_NS, InputGate

P = 5_000_000
OK = int(imu_can.NOMINAL_STATUS)
SIGMA = {"gyro": 1e-7, "accel": 1e-5}


def row(k: int) -> tuple:
    """A distinct, noisy-looking increment row for sample k (rad x3, m/s x3)."""
    return (1e-6 * k + 1e-9, 2e-6, -3e-6 + 1e-12 * k, 0.01 + 1e-9 * k, -0.02, 0.049 + 1e-9 * k)


def gate(use_cold_atom: bool = True) -> tuple[InputGate, Collector]:
    sink = Collector(0)
    return InputGate(sink, P, use_cold_atom, SIGMA, keep_log=True), sink


def feed(g: InputGate, ks, status=OK, rows=None) -> None:
    for k in ks:
        g.imu(k & 0xFFFF, k * P, status, rows[k] if rows else row(k))


def window(sensor: str, t0_s: float, t1_s: float, sigma=None, valid=True) -> zm.ColdAtomMeasurement:
    s = SIGMA[sensor] if sigma is None else sigma
    return zm.ColdAtomMeasurement(sensor, 0, 0, int(t0_s * 1e9), int(t1_s * 1e9), (1e-8, 2e-8, 3e-8), (s, s, s), valid)


def rejected(g: InputGate, stream: str = "imu") -> dict:
    pre = f"{stream}.rejected."
    return {k[len(pre):]: v for k, v in g.counters.snapshot().items() if k.startswith(pre) and v}


# -- IMU rules --------------------------------------------------------------------------
def test_clean_stream_passes_unchanged():
    g, sink = gate()
    feed(g, range(1, 101))
    assert list(sink.imu_t) == [k * P for k in range(1, 101)]
    assert [tuple(r) for r in sink.imu] == [row(k) for k in range(1, 101)]
    assert g.counters.stream_counters() == {"imu.received": 100}


def test_a_sample_older_than_the_reorder_window_is_rejected_as_out_of_order():
    g, sink = gate()
    feed(g, range(1, 11))
    # sample 3 again, but with another sequence number: 7 periods (35 ms > REORDER_NS) old, so it is
    # released at once and must fail the order rule (t <= last accepted), not the duplicate rule
    assert 7 * P > REORDER_NS
    g.imu(500, 3 * P, OK, row(3))
    # same time tag as the last accepted sample, another sequence number: "order" too (t == last is not after)
    g.imu(501, 10 * P, OK, row(77))
    assert rejected(g) == {"order": 2}
    assert len(sink.imu_t) == 10


def test_an_increment_beyond_the_sensor_range_is_rejected_whatever_its_crc():
    g, sink = gate()
    feed(g, range(1, 4))
    # the ICD: +-500 deg/s and +-50 g per axis, over one 5 ms period: 0.0436 rad and 2.452 m/s
    lim_th, lim_dv = 500.0 * np.pi / 180.0 * 0.005, 50.0 * 9.80665 * 0.005
    full_scale = imu_can.decode_fd(imu_can.encode_fd_counts(imu_can.ImuCounts(4, 4 * P, (2**31 - 1,) * 3,
                                                                              (2**31 - 1,) * 3, OK)))
    g.imu(4, 4 * P, OK, (*full_scale.dtheta, *full_scale.dv))   # about 50 rad/s and 800 m/s^2
    g.imu(5, 5 * P, OK, (0.0, 1.01 * lim_th, 0.0, 0.0, 0.0, 0.0))
    g.imu(6, 6 * P, OK, (0.0, 0.0, 0.0, 0.0, 0.0, -1.01 * lim_dv))
    g.imu(7, 7 * P, OK, (0.99 * lim_th, 0.0, 0.0, 0.99 * lim_dv, 0.0, 0.0))  # inside: a real (violent) sample
    g.imu(8, 8 * P, OK, (float("nan"), 0.0, 0.0, 0.0, 0.0, 0.0))
    feed(g, range(9, 15))
    assert rejected(g) == {"range": 4}
    assert 7 * P in sink.imu_t.tolist() and g.imu_trouble(8 * P + TROUBLE_HOLD_NS - 1)


def test_repeat_of_the_last_sample_is_a_duplicate():
    g, _ = gate()
    feed(g, range(1, 6))
    g.imu(5, 5 * P, OK, row(5))
    assert rejected(g) == {"duplicate": 1}


def test_frozen_increments_are_stuck_and_mark_the_imu_unhealthy():
    g, sink = gate()
    rows = {k: row(k) for k in range(1, 40)}
    for k in range(20, 30):
        rows[k] = row(19)  # the sensor froze after sample 19 but still counts and stamps its samples
    feed(g, range(1, 40), rows=rows)
    assert rejected(g) == {"stuck": 10}
    # 20..29 rejected; sample 30 accepted after a 55 ms gap: 10 bridged rows, each row 19 (one period each)
    assert g.counters.snapshot()["imu.bridged"] == 10
    bridged = sink.imu[19:29]
    assert np.array_equal(bridged, np.array([row(19)] * 10))
    assert list(sink.imu_t[19:29]) == [k * P for k in range(20, 30)]
    # unhealthy for TROUBLE_HOLD_NS after the last stuck sample (29) and after the 55 ms gap that ends at 30
    assert 11 * P > LONG_GAP_NS
    assert g.imu_trouble(30 * P + TROUBLE_HOLD_NS - 1) and not g.imu_trouble(30 * P + TROUBLE_HOLD_NS)


def test_saturated_and_invalid_samples_are_rejected_by_their_reason():
    g, _ = gate()
    feed(g, range(1, 4))
    feed(g, [4], status=OK | int(imu_can.ImuStatus.ACCEL_SATURATED))
    feed(g, [5], status=int(imu_can.ImuStatus.GYRO_VALID))
    feed(g, range(6, 9))
    assert rejected(g) == {"saturated": 1, "invalid": 1}
    assert g.counters.snapshot()["imu.lost"] == 2  # sequence 4 and 5 never accepted
    assert g.imu_trouble(4 * P + TROUBLE_HOLD_NS - 1) and not g.imu_trouble(4 * P + TROUBLE_HOLD_NS)


def test_a_gap_is_counted_lost_and_bridged_with_the_last_increment_scaled():
    g, sink = gate()
    feed(g, [1, 2, 3, 7, 8])  # 4, 5, 6 lost: 7 waits for them until REORDER_NS of newer data has come
    assert len(sink.imu_t) == 3
    feed(g, [9, 10, 11])
    assert 11 * P - 7 * P >= REORDER_NS
    c = g.counters.snapshot()
    assert c["imu.lost"] == 3 and c["imu.bridged"] == 3
    assert list(sink.imu_t) == [k * P for k in range(1, 12)]
    assert np.array_equal(sink.imu[3:6], np.array([row(3)] * 3))
    assert g.gap_log == [(3 * P, 7 * P, 3)]
    assert g.gap_bridged(7 * P, 100_000_000)
    assert not g.imu_trouble(7 * P)  # 20 ms is not a long gap
    # an interval of 1.4 periods (under 1.5) is not a gap; 12 periods is a long one
    g2, s2 = gate()
    g2.imu(1, P, OK, row(1))
    g2.imu(2, P + 7 * P // 5, OK, row(2))
    assert len(s2.imu_t) == 2
    g2.imu(14, P + 7 * P // 5 + 12 * P, OK, row(3))  # 11 samples lost
    g2.flush()  # (nothing newer comes to release it from the reorder buffer)
    assert 12 * P > LONG_GAP_NS and g2.imu_trouble(P + 7 * P // 5 + 12 * P)


def test_a_restart_bridges_its_gap_without_counting_loss_and_drops_windows_over_it():
    g, sink = gate()
    feed(g, range(1, 101))
    g.cold_atom(window("gyro", 0.1, 0.35))
    g.cold_atom(window("accel", 0.1, 0.35))
    g.restart()
    seen = []
    g.on_resync = lambda *a: seen.append(a)
    assert g.cold_atom(window("gyro", 0.6, 0.85)) == "resync"  # no IMU yet since the restart
    feed(g, range(301, 306))  # 200 samples missed while down; 301 released once 305 (REORDER_NS newer) is in
    assert seen == [(100 * P, 301 * P, 200)]
    assert g.counters.snapshot()["imu.bridged"] == 200 and g.counters.snapshot()["imu.lost"] == 0
    assert g.cold_atom(window("gyro", 1.0, 1.25)) == "resync"  # starts inside the gap (before 1.505 s)
    assert g.cold_atom(window("gyro", 1.6, 1.85)) == "accepted"
    assert rejected(g, "cold_atom_gyro") == {"resync": 2}


def test_one_time_tag_far_ahead_is_rejected_and_does_not_lock_the_stream_out():
    g, sink = gate()
    feed(g, range(1, 11))
    g.imu(11, 10 ** 14, OK, row(11))  # CRC-valid, but 10^14 ns ahead of sample 10 where seq says 5 ms
    feed(g, range(11, 31))            # the genuine samples go on
    assert rejected(g) == {"time_tag": 1}
    assert list(sink.imu_t) == [k * P for k in range(1, 31)]
    assert "imu.bridged" not in g.counters.snapshot()


def test_a_time_tag_that_disagrees_with_its_sequence_number_is_rejected():
    g, sink = gate()
    feed(g, range(1, 11))
    g.imu(11, 17 * P, OK, row(11))  # seq says one period after sample 10, the time tag says seven
    g.imu(12, 12 * P + P // 2 + 1, OK, row(12))  # more than half a period off
    feed(g, range(11, 20))
    assert rejected(g) == {"time_tag": 2}
    assert len(sink.imu_t) == 19 and "imu.lost" not in g.counters.stream_counters()


def test_a_sensor_that_restarts_its_counter_is_followed_after_resync_samples():
    g, sink = gate()
    feed(g, range(1, 101))
    # from sample 101 on the counter restarts at 0 while the time tags go on (a sensor reset)
    for j, k in enumerate(range(101, 131)):
        g.imu(j, k * P, OK, row(k))
    c = g.counters.snapshot()
    assert c["imu.rejected.time_tag"] == RESYNC_SAMPLES - 1
    assert c["imu.resynchronised"] == 1 and c.get("imu.lost", 0) == 0
    # the rejected samples' periods are bridged from sample 100; every period up to 130 is there once
    assert c["imu.bridged"] == RESYNC_SAMPLES - 1
    assert list(sink.imu_t) == [k * P for k in range(1, 131)]


# -- cold-atom and altimeter rules ------------------------------------------------------
def test_windows_pair_repeat_and_sigma_rules():
    g, sink = gate()
    assert g.cold_atom(window("gyro", 0.1, 0.35)) == "accepted"
    assert g.cold_atom(window("accel", 0.1, 0.35)) == "complete"
    assert g.last_windows == [(100_000_000, 350_000_000)]
    assert g.cold_atom(window("gyro", 0.1, 0.35)) == "stale"          # repeated
    assert g.cold_atom(window("gyro", 0.6, 0.85, sigma=1.6e-7)) == "sigma"   # 60 % off: beyond 50 %
    assert g.cold_atom(window("gyro", 0.6, 0.85, sigma=1.4e-7)) == "accepted"  # 40 % off: within
    assert g.cold_atom(window("accel", 0.6, 0.85, sigma=float("nan"), valid=False)) == "complete"  # a null window
    assert rejected(g, "cold_atom_gyro") == {"stale": 1, "sigma": 1}
    assert sorted(sink.windows) == [(100_000_000, 350_000_000), (600_000_000, 850_000_000)]
    assert g.counters.snapshot()["cold_atom_gyro.received"] == 4
    off, _ = gate(use_cold_atom=False)
    assert off.cold_atom(window("gyro", 0.1, 0.35)) == "ignored" and not rejected(off, "cold_atom_gyro")


def test_invalid_and_stale_altimeter_samples_are_rejected():
    g, sink = gate()
    nan = float("nan")
    assert g.altimeter(zm.AltimeterSample(0, 1_000_000_000, 100.0, 1.0, True)) == "accepted"
    assert g.altimeter(zm.AltimeterSample(1, 2_000_000_000, nan, nan, False)) == "invalid"
    assert g.altimeter(zm.AltimeterSample(2, 3_000_000_000, nan, 1.0, True)) == "invalid"
    # each rule alone: the flag with a finite altitude, and a non-finite altitude flagged valid
    assert g.altimeter(zm.AltimeterSample(4, 3_100_000_000, 102.0, 1.0, False)) == "invalid"
    assert g.altimeter(zm.AltimeterSample(5, 3_200_000_000, float("inf"), 1.0, True)) == "invalid"
    sink.t_ns = 5_000_000_000
    assert g.altimeter(zm.AltimeterSample(3, 4_000_000_000, 101.0, 1.0, True)) == "behind"
    assert sink.alt == [(1_000_000_000, 100.0)]
    assert rejected(g, "altimeter") == {"invalid": 4, "stale": 1}


# -- state round trip -------------------------------------------------------------------
def _faulty_arrivals(n: int, seed: int) -> list[tuple[int, int, int, tuple]]:
    """(seq, t_ns, status, row) in arrival order with losses, duplicates, swaps, a stuck stretch and
    a saturated sample."""
    rng = np.random.default_rng(seed)
    rows = {k: row(k) for k in range(1, n)}
    for k in range(200, 215):
        rows[k] = rows[199]
    out = []
    k = 1
    while k < n:
        u = rng.random()
        status = OK | (int(imu_can.ImuStatus.GYRO_SATURATED) if k == 333 else 0)
        if u < 0.02:
            k += 1
            continue  # lost
        if u < 0.04 and k + 1 < n:
            out += [(k + 1, (k + 1) * P, OK, rows[k + 1]), (k, k * P, status, rows[k])]  # swapped
            k += 2
            continue
        out.append((k & 0xFFFF, k * P, status, rows[k]))
        if u < 0.06:
            out.append(out[-1])  # duplicated
        k += 1
    return out


def test_state_restored_into_a_fresh_gate_continues_identically():
    arrivals = _faulty_arrivals(600, 4)
    whole, ws = gate()
    for a in arrivals:
        whole.imu(*a)
    whole.flush()
    # split where the reorder buffer holds a sample (just after the first of a swapped pair arrived)
    split = next(i + 1 for i in range(len(arrivals) // 2, len(arrivals)) if arrivals[i][1] > arrivals[i + 1][1])
    first, fs = gate()
    for a in arrivals[:split]:
        first.imu(*a)
    assert len(first._reorder) == 1
    doc = json.loads(json.dumps(first.state()))  # what a checkpoint stores
    rest, rs = gate()
    rest.restore(doc)
    for a in arrivals[split:]:
        rest.imu(*a)
    rest.flush()
    assert np.array_equal(np.concatenate([fs.imu_t, rs.imu_t]), ws.imu_t)
    assert np.array_equal(np.vstack([fs.imu, rs.imu]), ws.imu)
    assert rest.counters.snapshot() == whole.counters.snapshot()
    c = whole.counters.snapshot()
    assert c["imu.rejected.duplicate"] and c["imu.rejected.stuck"] and c["imu.rejected.saturated"] \
        and c["imu.reordered"] and c["imu.bridged"]


def test_the_batch_fast_path_equals_the_gate_one_sample_at_a_time():
    for seed in range(6):
        arrivals = _faulty_arrivals(3000, seed)
        # and a time-tag outlier midway
        arrivals.insert(1500, (arrivals[1500][0], 10 ** 14, OK, row(1)))
        one, s1 = gate()
        for a in arrivals:
            one.imu(*a)
        one.flush()
        batch, s2 = gate()
        seq, t, st = (np.array([a[i] for a in arrivals], np.int64) for i in range(3))
        batch.imu_batch(seq, t, st, np.array([a[3] for a in arrivals]))
        batch.flush()
        assert np.array_equal(s1.imu_t, s2.imu_t) and np.array_equal(s1.imu, s2.imu)
        assert one.counters.snapshot() == batch.counters.snapshot()
        assert json.dumps(one.state()) == json.dumps(batch.state())


# -- live service and replay on one stream with every fault kind -------------------------
EVERY_FAULT = {"imu_loss_rate": 0.01, "imu_burst_rate": 0.1, "imu_burst_len": 20, "imu_flip_rate": 0.01,
               "imu_flip_bits": 3, "imu_duplicate_rate": 0.01, "imu_reorder_rate": 0.01,
               "imu_stuck_at_s": 20.0, "imu_stuck_s": 2.0, "imu_bias_step_at_s": 15.0,
               "imu_bias_step_gyro": 5e-7, "imu_bias_step_accel": 5e-4, "imu_saturate_at_s": 30.0,
               "imu_saturate_s": 2.0, "imu_saturate_accel": 9.0, "imu_bus_down_at_s": 40.0,
               "imu_bus_down_s": 0.5, "ca_stale_rate": 0.1, "ca_sigma_at_s": 50.0, "ca_sigma_gyro": 1e-7,
               "ca_sigma_accel": 1e-5}
"""Every fault kind of `qhil faults` whose effect on the gate depends on the data alone.  Left out:
``ca_late_s`` and ``ca_dropout_*``, whose windows the live navigator may find behind its solution
(a matter of timing, which replay reports as a note instead)."""


@pytest.mark.parametrize("framing", ["fd", "classic"])
def test_live_service_and_replay_accept_the_same_inputs_with_every_fault(framing, tmp_path):
    from hil import scenario
    from services.recording import replayer
    from services.bus.common import RunOptions
    from services.emulators.faults import FaultConfig
    from services.cli.pipeline import run_embedded
    path = tmp_path / "faults.mcap"
    res = run_embedded(scenario.load(), RunOptions(speed=100.0, duration_s=60.0, seed=3), None, framing=framing,
                       record=str(path), faults=FaultConfig(**EVERY_FAULT))
    nav = res.services["navigator"]
    live = nav.gate.counters.stream_counters()
    for key in ("imu.rejected.crc", "imu.rejected.duplicate", "imu.rejected.stuck", "imu.rejected.saturated",
                "imu.reordered", "imu.bridged", "imu.lost", "cold_atom_gyro.rejected.stale",
                "cold_atom_gyro.rejected.sigma", "cold_atom_accel.rejected.sigma"):
        assert live.get(key, 0) > 0, f"{key}: the fault did not reach the gate, so the test shows nothing"
    rec = replayer.read(path)
    info = replayer.run_info(rec)
    inputs = replayer.decode_inputs(rec, info)
    slow = replayer.decode_inputs(rec, info, fast=False)  # the gate one sample at a time, as live
    assert slow.counters == inputs.counters and slow.gaps == inputs.gaps
    assert np.array_equal(slow.imu_t, inputs.imu_t) and np.array_equal(slow.imu, inputs.imu)
    assert inputs.counters == live
    t_live, rows_live = nav.received_imu()
    assert np.array_equal(inputs.accepted_t, t_live) and np.array_equal(inputs.accepted, rows_live)
    assert inputs.gaps == nav.gate.gap_log
    result = replayer.check(path, tolerances=(0.0, 0.0, 0.0), rec=rec)
    assert result.passed, result.text()


# -- state round trip with every part of the state in use (issue 16: mutants of state/restore) --
def _rich_history(g: InputGate) -> None:
    """Drive ``g`` into a state where every field of :meth:`InputGate.state` but the reorder buffer's is in use (that one:
    test_state_restored_into_a_fresh_gate_continues_identically): a long gap
    (bridged, IMU in trouble), a sensor counter restart half
    way to its resync (a candidate), a half window, two complete windows and two altimeter fixes."""
    feed(g, range(1, 101))
    feed(g, range(113, 121))               # 12 lost: a long gap, bridged from sample 100's row
    for j, k in enumerate(range(121, 124)):  # the counter restarts at 0: 3 of RESYNC_SAMPLES seen
        g.imu(j, k * P, OK, row(k))
    for t0 in (0.05, 0.30):
        g.cold_atom(window("gyro", t0, t0 + 0.2))
        g.cold_atom(window("accel", t0, t0 + 0.2))
    g.cold_atom(window("gyro", 0.55, 0.75))  # its accel half is still to come
    g.altimeter(zm.AltimeterSample(0, 200_000_000, 100.0, 1.0, True))
    g.altimeter(zm.AltimeterSample(1, 400_000_000, 101.0, 1.0, True))


def _continuation(g: InputGate) -> list:
    """The same inputs after the checkpoint, and everything the gate answers or exposes on the way."""
    out = []
    for j, k in enumerate(range(124, 140), start=3):   # the restarted counter goes on: resync at 10
        g.imu(j, k * P, OK, row(k))
    g.imu(16, 139 * P, OK, row(139))                    # the last time tag again: order
    g.imu(17, 140 * P, OK, row(139))                    # equal increments: stuck
    g.imu(21, 144 * P, OK, row(144))                    # 3 lost after it
    for j, k in enumerate(range(145, 150), start=22):
        g.imu(j, k * P, OK, row(k))
    out += [g.cold_atom(window("accel", 0.55, 0.75)),   # completes the half window
            g.cold_atom(window("gyro", 0.30, 0.50)),    # a repeat: stale
            g.cold_atom(window("gyro", 0.80, 1.00)), g.cold_atom(window("accel", 0.80, 1.00))]
    out.append(g.altimeter(zm.AltimeterSample(2, 600_000_000, 102.0, 1.0, True)))
    g.flush()
    grid = range(0, 2_000_000_000, 25_000_000)
    out += [[g.imu_trouble(t) for t in grid], [g.gap_bridged(t, 100_000_000) for t in grid],
            [g.cold_atom_fresh(t) for t in grid]]
    out += [list(g.last_windows), g.ca_seen_t, list(g.alt_last), g.last_seq, g.last_imu_t, g.last_row]
    out.append(g.counters.snapshot())
    return out


def test_every_part_of_the_state_survives_a_checkpoint():
    # The expected behaviour is the uninterrupted gate's own (not a stored constant): restoring the
    # checkpoint into a fresh gate must give back the same document and then the same answers,
    # accepted rows, windows, fixes, health and counters as the gate that never stopped.
    a, sa = gate()
    _rich_history(a)
    assert a.trouble_until_ns > 0 and a.bridged_gaps and a.half_windows \
        and len(a.last_windows) == 2 and len(a.alt_last) == 2 and a._candidate
    doc = json.loads(json.dumps(a.state()))
    b, sb = gate()
    b.restore(doc)
    assert json.loads(json.dumps(b.state())) == doc
    n_imu, n_alt = len(sa.imu_t), len(sa.alt)
    want, got = _continuation(a), _continuation(b)
    assert got == want
    assert a.counters.snapshot()["imu.resynchronised"] == 1 and want[1] == "stale"
    assert np.array_equal(sb.imu_t, sa.imu_t[n_imu:]) and np.array_equal(sb.imu, sa.imu[n_imu:])
    assert sorted(sb.windows) == [(550_000_000, 750_000_000), (800_000_000, 1_000_000_000)]
    assert np.array_equal(sb.windows[(800_000_000, 1_000_000_000)], sa.windows[(800_000_000, 1_000_000_000)])
    assert sb.alt == sa.alt[n_alt:]


def test_a_checkpoint_taken_during_a_restart_resync_still_drops_the_windows_over_the_gap():
    a, _ = gate()
    feed(a, range(1, 101))
    a.restart()
    doc = json.loads(json.dumps(a.state()))
    b, _ = gate()
    b.restore(doc)
    for g in (a, b):
        feed(g, range(301, 306))
    assert [b.cold_atom(window("gyro", 1.0, 1.25)), b.cold_atom(window("gyro", 1.6, 1.85))] \
        == [a.cold_atom(window("gyro", 1.0, 1.25)), a.cold_atom(window("gyro", 1.6, 1.85))] \
        == ["resync", "accepted"]
    assert b.counters.snapshot() == a.counters.snapshot()


def test_malformed_records_in_a_recording_are_counted_and_skipped_not_fatal(tmp_path):
    from services.recording import replayer
    from services.recording.mcap_records import copy_records
    src, out = "recordings/nominal.mcap", tmp_path / "edited.mcap"
    seen = {"can": 0, "alt": 0}
    spoilt = [b'{"not": "a frame"', b'{"arbitration_id": 264, "data": "@@@@"}', b"[]", b'{"data": "AAAA"}']

    def transform(topic, schema, log_ns, pub_ns, data):
        if schema == "qhil.CanFrame":
            seen["can"] += 1
            if 1000 <= seen["can"] < 1010:  # ten frames in a row made unreadable, four kinds of damage
                return spoilt[seen["can"] % len(spoilt)]
        if schema == "qhil.AltimeterSample":
            seen["alt"] += 1
            if seen["alt"] == 50:
                return b'{"seq": "x"}'
        return data
    copy_records(src, out, transform)
    result = replayer.check(out)
    # frames 1000..1009 take spoilt[k % 4]: k % 4 == 1 (1001, 1005, 1009) is a readable record whose data
    # decodes to no bytes, an FD frame of the wrong length as the service counts it; the other seven and
    # the altimeter record do not parse
    assert result.inputs["recording.malformed"] == 8 and result.inputs["imu.rejected.length"] == 3
    assert any("8 malformed" in n for n in result.notes)
    # the ten lost IMU frames are bridged like any gap (one gap of ten periods)
    assert result.inputs["imu.bridged"] == 10 and result.inputs["imu.received"] == 24000 - 10
    assert result.inputs["altimeter.received"] == 1199


# -- the resync window's ends and a checkpoint of a gate that has seen nothing (mutmut survivors) --
def _restarted_counter(g: InputGate, t_first_ns: int, n: int = RESYNC_SAMPLES) -> None:
    """``n`` consistent samples, the counter restarted at 0, the first at ``t_first_ns``."""
    for j in range(n):
        g.imu(j, t_first_ns + j * P, OK, row(1000 + j))


@pytest.mark.parametrize("t_last_s", [1.0, 2000.0])  # 2000 s: t + t_last exceeds MAX_GAP_NS (1 h)
def test_a_restarted_counter_is_followed_up_to_max_gap_ahead_and_not_beyond(t_last_s):
    from services.navigator.input_gate import MAX_GAP_NS
    k_last = int(t_last_s * 1e9) // P
    # the RESYNC_SAMPLES-th agreeing sample lands exactly MAX_GAP_NS after the last accepted one: followed
    g, sink = gate()
    feed(g, range(k_last - 9, k_last + 1), rows={k: row(k % 1000) for k in range(k_last - 9, k_last + 1)})
    _restarted_counter(g, k_last * P + MAX_GAP_NS - (RESYNC_SAMPLES - 1) * P)
    assert g.counters.snapshot().get("imu.resynchronised", 0) == 1
    assert sink.imu_t[-1] == k_last * P + MAX_GAP_NS
    # one period further: an outlier, never followed
    g, _ = gate()
    feed(g, range(k_last - 9, k_last + 1), rows={k: row(k % 1000) for k in range(k_last - 9, k_last + 1)})
    _restarted_counter(g, k_last * P + MAX_GAP_NS - (RESYNC_SAMPLES - 2) * P)
    assert g.counters.snapshot().get("imu.resynchronised", 0) == 0


def test_a_restarted_counter_whose_time_tags_do_not_advance_is_never_followed():
    g, sink = gate()
    feed(g, range(1, 101))
    # ten agreeing samples ending exactly at the last accepted time tag (0 ns ahead), and ten behind it
    _restarted_counter(g, 100 * P - (RESYNC_SAMPLES - 1) * P)
    _restarted_counter(g, 50 * P)
    assert g.counters.snapshot().get("imu.resynchronised", 0) == 0
    assert sink.imu_t[-1] == 100 * P


def test_a_gate_that_has_seen_nothing_checkpoints_and_restores():
    a, sa = gate()
    doc = json.loads(json.dumps(a.state()))
    assert doc["last_seq"] is None and doc["last_row"] is None
    b, sb = gate()
    b.restore(doc)
    assert b.last_seq is None and b.last_row is None
    for g in (a, b):
        feed(g, range(1, 5))
        feed(g, range(8, 12))  # a gap, bridged from sample 4's row
    assert np.array_equal(sa.imu_t, sb.imu_t) and np.array_equal(sa.imu, sb.imu)
    assert b.counters.snapshot() == a.counters.snapshot()


def test_compiled_base64_equals_binascii_and_refuses_what_it_would_not_read_the_same():
    """Replay's compiled base64 (services.recording.can_scan.fd_payloads) against the standard library's decoder on
    random 64-byte payloads; an 88-character text with a character outside the alphabet, "=" before the
    padding, or no "==" padding is not ok (it goes through binascii alone)."""
    import base64
    from services.recording import can_scan
    rng = np.random.default_rng(7)
    raw = [rng.integers(0, 256, 64, dtype=np.uint8).tobytes() for _ in range(500)]
    texts = [base64.b64encode(r) for r in raw]
    bad = {10: texts[10][:40] + b"*" + texts[10][41:], 20: texts[20][:-2] + b"AA", 25: texts[25][:-1] + b"A",
           30: b"=" + texts[30][1:], 40: texts[40][:85] + b"-=="}
    for i, t in bad.items():
        texts[i] = t
    assert {len(t) for t in texts} == {88}
    buf = np.frombuffer(b"".join(texts), np.uint8)
    out, ok = can_scan.fd_payloads(buf, np.arange(500, dtype=np.int64) * 88, 64)
    assert ok.tolist() == [i not in bad for i in range(500)]
    for i in np.flatnonzero(ok):
        assert out[i].tobytes() == raw[i]
    assert not out[~ok].any()
    out, ok = can_scan.fd_payloads(buf, np.zeros(0, np.int64), 64)
    assert out.shape == (0, 64) and ok.shape == (0,)


def test_compiled_crc32_equals_zlib():
    import zlib
    from services.recording import can_scan
    rows = np.random.default_rng(8).integers(0, 256, (300, 60), dtype=np.uint8)
    assert can_scan.crc32_rows(rows).tolist() == [zlib.crc32(r.tobytes()) for r in rows]
    assert can_scan.crc32_rows(np.frombuffer(b"123456789", np.uint8).reshape(1, 9))[0] == 0xCBF43926  # check value


def test_compiled_can_document_reader_takes_the_recorders_form_and_leaves_the_rest_to_json():
    """services.recording.can_scan.fields against json.loads on documents the recorder writes
    (protocols.mcap_schemas.to_mcap_json of CanFrame): the arbitration id and the base64 text; every
    document that is not exactly that form (an error or remote frame, a flag more, spaces, a reordered or
    escaped field, trailing bytes, an id of 19 digits) gets id -1, for the JSON parser."""
    from protocols import mcap_schemas as ms
    from services.recording import can_scan
    frames = [ms.CanFrame(123_456_789_012, 0x100 + k, bytes(range(k, k + 8 * (k % 9))), k % 2 == 0, k % 3 == 0,
                          "vcan0" if k % 4 else "", bitrate_switch=k % 5 == 0) for k in range(60)]
    good = [ms.to_mcap_json(f) for f in frames]
    d = json.loads(good[1])
    others = [ms.to_mcap_json(ms.CanFrame(1, 5, b"", is_error_frame=True)),
              ms.to_mcap_json(ms.CanFrame(1, 5, b"\x01", is_remote_frame=True)),
              ms.to_mcap_json(ms.CanFrame(1, 5, b"\x01", error_state_indicator=True)),
              json.dumps(d).encode(), good[1] + b" ", good[1][:-1] + b',"x":1}',
              json.dumps({k: d[k] for k in reversed(list(d))}, separators=(",", ":")).encode(),
              ms.to_mcap_json(ms.CanFrame(1, 5, b"\x01", channel="b\u00e4r")),
              good[1].replace(b'"arbitration_id":257', b'"arbitration_id":1' + b"0" * 18), b"", b"{}"]
    docs = good + others
    blob = b"".join(docs)
    ends = np.cumsum([len(x) for x in docs])
    starts = ends - [len(x) for x in docs]
    arb, at, length = can_scan.fields(np.frombuffer(blob, np.uint8), starts, ends)
    for i, doc in enumerate(good):
        want = json.loads(doc)
        assert arb[i] == want["arbitration_id"]
        assert blob[at[i]:at[i] + length[i]].decode() == want["data"]
    assert (arb[len(good):] == -1).all()


def test_replay_reads_documents_outside_the_recorders_form_as_the_service_does(tmp_path):
    """A recording whose CAN documents are rewritten (spaces: valid JSON, not the recorder's form) replays
    to the same accepted samples as the original: the JSON path and the compiled path agree."""
    from services.recording import store as recording
    from services.recording.mcap_records import copy_records
    from services.recording.recorded_inputs import decode_inputs, run_info
    src = "recordings/imu-faults.mcap"
    out = tmp_path / "spaced.mcap"

    def transform(topic, schema, log_ns, pub_ns, data):
        return json.dumps(json.loads(data)).encode() if schema == "qhil.CanFrame" and log_ns % 2 else data

    copy_records(src, out, transform)
    a, b = recording.read(src), recording.read(out)
    ia, ib = decode_inputs(a, run_info(a)), decode_inputs(b, run_info(b))
    assert np.array_equal(ia.imu_t, ib.imu_t) and np.array_equal(ia.imu, ib.imu)
    assert ia.counters == ib.counters
