"""The input gate's rules at their boundaries (services/navigator/input_gate.py), one rule at a time.

Each expectation is the rule as the module's docstrings state it, worked by hand: an increment *at*
the sensor's range is a measurement and one beyond it is not (``imu_rejection``); a gap of 1.5
periods or more is bridged with ``round(gap / period) - 1`` rows spaced evenly, each the last
increment scaled to its own interval (``bridge``).  Mutation testing (benchmarks/mutation.sh) found
no test holding these boundaries; each test names the mistakes it stands against.
"""
from __future__ import annotations

import json
import logging
import math

import numpy as np
import pytest

from protocols import imu_can, zenoh_messages as zm
from services.navigator.gate_io import Collector
from services.navigator.input_gate import CA_FRESH_NS, InputGate, bridge, imu_rejection, increment_limits

P = 5_000_000
"""The ICD's 200 Hz sample period (ns)."""
DT = P * 1e-9
"""The period, s."""
LIMITS = (imu_can.GYRO_RANGE_RAD_S * DT,) * 3 + (imu_can.ACCEL_RANGE_MPS2 * DT,) * 3
"""The sensor's range over one period (rad x3, m/s x3), from the ICD's ranges."""
ROW = (1e-4, -2e-4, 3e-4, 0.05, -0.04, 9.81 * P * 1e-9)
OK = int(imu_can.NOMINAL_STATUS)
SIGMA = {"gyro": 1e-7, "accel": 1e-5}
S = 1_000_000_000


def row(k: int) -> tuple:
    """A distinct increment row for sample k (rad x3, m/s x3), well inside the range."""
    return tuple(x * (1 + 1e-6 * k) for x in ROW)


def gate(**kw) -> tuple[InputGate, Collector]:
    sink = Collector(0)
    return InputGate(sink, P, True, SIGMA, **kw), sink


def window(sensor: str, t0_ns: int, t1_ns: int) -> zm.ColdAtomMeasurement:
    s = SIGMA[sensor]
    return zm.ColdAtomMeasurement(sensor, 0, 0, t0_ns, t1_ns, (1e-8, 2e-8, 3e-8), (s, s, s), True)


def test_the_limits_are_the_sensor_range_over_one_period():
    assert increment_limits(P) == LIMITS


@pytest.mark.parametrize("axis", range(6))
def test_an_increment_at_the_range_is_taken_and_one_beyond_it_is_not(axis):
    """The sensor measures up to its range inclusive; the next double beyond it is no measurement.
    Against ``<=`` made ``<`` on any one axis, and an axis left out."""
    for sign in (1.0, -1.0):
        at = [0.0] * 6
        at[axis] = sign * LIMITS[axis]
        assert imu_rejection(1, P, 0, tuple(at), 0, 0, None, LIMITS) is None
        beyond = list(at)
        beyond[axis] = sign * math.nextafter(LIMITS[axis], math.inf)
        assert imu_rejection(1, P, 0, tuple(beyond), 0, 0, None, LIMITS) == "range"
    nan = [0.0] * 6
    nan[axis] = math.nan
    assert imu_rejection(1, P, 0, tuple(nan), 0, 0, None, LIMITS) == "range"


def test_no_gap_gives_empty_arrays_of_the_right_kind():
    """Under 1.5 periods apart: nothing to bridge, as empty int64 times and (0, 6) float rows, the
    shapes the sink's batch path concatenates."""
    for gap in (P, 3 * P // 2 - 1):
        t, rows = bridge(0, ROW, gap, P)
        assert t.dtype == np.int64 and t.shape == (0,)
        assert rows.dtype == np.float64 and rows.shape == (0, 6)


@pytest.mark.parametrize("gap_periods, n", [(1.5, 1), (2.0, 1), (2.4, 1), (2.6, 2), (3.0, 2), (10.0, 9)])
def test_a_gap_is_bridged_with_round_gap_over_period_less_one_rows(gap_periods, n):
    """1.5 periods is the first gap bridged (round(1.5) = 2, so one row); a whole number k of
    periods gets k - 1 rows, at the missing samples' times."""
    gap = int(gap_periods * P)
    t, rows = bridge(1_000_000_000, ROW, 1_000_000_000 + gap, P)
    assert len(t) == len(rows) == n


def test_uneven_gap_rows_sit_at_whole_nanoseconds_and_carry_their_own_interval():
    """A gap of 2.6 periods + 1 ns: two rows at floor(k * gap / 3) ns (k = 1, 2); each row is the
    last increment times its interval over the period (dead reckoning), so the rows and the sample
    that closes the gap add up to the last increment's rate over the whole gap.  Against times
    computed in floating point, and a row divided by its interval instead of multiplied."""
    t0, gap = 7_000_000_001, int(2.6 * P) + 1
    t, rows = bridge(t0, ROW, t0 + gap, P)
    expect_t = [t0 + gap // 3, t0 + 2 * gap // 3]
    assert t.dtype == np.int64 and t.tolist() == expect_t
    dts = [expect_t[0] - t0, expect_t[1] - expect_t[0]]
    for row, dt in zip(rows, dts):
        assert row.tolist() == pytest.approx([x * dt / P for x in ROW], rel=1e-15)
    assert rows.sum(axis=0) == pytest.approx(np.asarray(ROW) * (expect_t[1] - t0) / P, rel=1e-14)


# -- a gate that has seen nothing ---------------------------------------------------------
def test_a_fresh_gate_takes_the_first_sample_and_window_whatever_their_time_and_reports_nothing():
    """Nothing accepted yet: a first sample 1 ns into the stream is after "nothing" and is taken; a
    first window may start at 0; the IMU is not unhealthy and no forgery alarm is raised at time 0;
    nothing is kept unless ``keep_log`` is asked for (a long replay must not grow a log)."""
    g, sink = gate()
    assert not g.imu_trouble(0) and not g.auth_alarm(0)
    g.imu(0, 1, OK, ROW)
    assert sink.imu_t.tolist() == [1] and not g.counters.snapshot().get("imu.rejected")
    assert g.cold_atom(window("gyro", 0, S // 4)) == "accepted"
    assert len(g.imu_log_t) == 0 and len(g.imu_log) == 0


def test_a_restart_before_any_sample_bridges_nothing():
    """restart() on a gate that never accepted a sample: the first one re-synchronises with no
    gap to fill (there is no last increment to carry), so one row reaches the sink, nothing is
    counted bridged, and the callback is told 0 rows (windows are not dropped for a gap never seen)."""
    g, sink = gate()
    told = []
    g.on_resync = lambda *a: told.append(a)
    g.restart()
    g.imu(0, 10 * S, OK, ROW)
    assert sink.imu_t.tolist() == [10 * S] and sink.imu.tolist() == [list(ROW)]
    assert told == [(0, 10 * S, 0)] and "imu.bridged" not in g.counters.snapshot()
    assert g.cold_atom(window("gyro", S, 2 * S)) == "accepted"


def test_the_accepted_log_is_int64_times_and_rows_of_six():
    g, _ = gate(keep_log=True)
    ts = [P * k + 3 for k in range(1, 6)]
    for k, t in enumerate(ts):
        g.imu(k, t, OK, row(k))
    t, rows = g.accepted_imu()
    assert t.dtype == np.int64 and t.tolist() == ts
    assert rows.shape == (5, 6) and rows.tolist() == [list(row(k)) for k in range(5)]


# -- the health flags' intervals ------------------------------------------------------------
def test_cold_atom_freshness_is_the_last_window_ended_by_then_and_under_ca_fresh_ns_old():
    """(fresh, seen) at t: seen when some accepted window ended at or before t; fresh when the
    latest of those ended less than CA_FRESH_NS (3 s) before t.  Windows ending at 8 s and 12 s."""
    g, _ = gate()
    assert g.cold_atom_fresh(0) == (False, False)
    for t1 in (8 * S, 12 * S):
        g.cold_atom(window("gyro", t1 - S // 4, t1))
    assert g.cold_atom_fresh(8 * S - 1) == (False, False)   # before any window ended
    assert g.cold_atom_fresh(8 * S) == (True, True)          # the window that ends now counts
    assert g.cold_atom_fresh(12 * S) == (True, True)         # 12 s is the latest ended: 0 s old (8 s: 4 s)
    assert g.cold_atom_fresh(12 * S + CA_FRESH_NS - 1) == (True, True)
    assert g.cold_atom_fresh(12 * S + CA_FRESH_NS) == (False, True)


def test_a_bridged_gap_flags_the_solution_intervals_that_overlap_it():
    """Samples 1..10, then 15: rows at 11..14 periods are bridged, and the gap spans (10 P, 15 P]
    (the last sample before it, the first after).  A solution interval (t - out, t] is flagged when
    it overlaps that span: it ends after 10 P and starts before 15 P.  An interval ending at 10 P
    is not; one starting at 15 P is not, and the gap is then forgotten."""
    g, _ = gate()
    for k in [*range(1, 11), 15]:
        g.imu(k, k * P, OK, row(k))
    g.flush()  # 15 is held for the missing 11..14 until the end of the stream
    assert g.bridged_gaps == [(10 * P, 15 * P)]
    out = 20 * P
    assert not g.gap_bridged(10 * P, out)
    assert g.gap_bridged(10 * P + 1, out)
    assert g.gap_bridged(15 * P + out - 1, out)
    assert g.bridged_gaps == [(10 * P, 15 * P)]
    assert not g.gap_bridged(15 * P + out, out)
    assert g.bridged_gaps == []


# -- the altimeter --------------------------------------------------------------------------
def test_altimeter_fix_at_the_solution_time_is_stale_and_the_last_two_make_the_cycle():
    """A fix at the sink's own time can no longer be applied (it is not after the solution); the
    stream's cycle is the last two accepted fix times; every accepted fix is logged (time, height)."""
    g, sink = gate(keep_log=True)
    sink.t_ns = 2 * S
    assert g.altimeter(zm.AltimeterSample(0, 2 * S, 100.0, 1.0, True)) == "behind"
    assert g.altimeter(zm.AltimeterSample(1, 2 * S + 1, 101.0, 1.0, True)) == "accepted"
    for k, t in enumerate((3 * S, 4 * S)):
        assert g.altimeter(zm.AltimeterSample(2 + k, t, 102.0 + k, 1.0, True)) == "accepted"
    assert g.alt_last == [3 * S, 4 * S]
    assert g.alt_log == [(2 * S + 1, 101.0), (3 * S, 102.0), (4 * S, 103.0)]


def test_the_first_rejection_of_each_kind_is_logged_with_what_was_rejected(caplog):
    """An operator reads why input was refused: the first rejection of each (stream, reason) is
    logged once, naming the message (its time); later ones are only counted."""
    g, sink = gate()
    sink.t_ns = 5 * S
    with caplog.at_level(logging.WARNING, logger="qhil"):
        g.altimeter(zm.AltimeterSample(0, 6 * S, math.nan, 1.0, True))
        g.altimeter(zm.AltimeterSample(1, 4 * S, 100.0, 1.0, True))
        g.altimeter(zm.AltimeterSample(2, 3 * S, 100.0, 1.0, True))
        g.reject("imu", "crc", "frame 0x100: CRC-32 mismatch")
    text = [r.getMessage() for r in caplog.records]
    assert len(text) == 3
    assert "(invalid)" in text[0] and str(6 * S) in text[0]
    assert "(stale)" in text[1] and str(4 * S) in text[1]
    assert "(crc)" in text[2] and "frame 0x100: CRC-32 mismatch" in text[2]


# -- the batch fast path at each of its preconditions ---------------------------------------
def _no_batch_method(self):
    raise AttributeError("add_imu_batch")


class _PlainSink(Collector):
    """A sink with no batch method (``hasattr`` finds none): the gate hands it rows one at a time."""
    add_imu_batch = property(_no_batch_method)


def _boundary_stream() -> list[tuple]:
    """(seq, t_ns, status, row) in arrival order: clean runs, each broken by one sample at a
    boundary of the fast path's preconditions (``InputGate.imu_batch``'s docstring), each right after
    clean ones and with nothing held for reordering, so both the batch mask and the check against the
    gate's state meet it."""
    ImuStatus = imu_can.ImuStatus
    out, seq, t = [], 0, 0
    k = 0

    def clean(n=6):  # more than REORDER_NS of clean samples: a gap's hold is over before the next fault
        nonlocal seq, t, k
        for _ in range(n):
            seq, t, k = (seq + 1) & 0xFFFF, t + P, k + 1
            out.append((seq, t, OK, row(k)))

    def odd(dseq, dt, status=OK, r=None, believed=True):
        """One sample ``dseq`` and ``dt`` on; one the rules do not believe (a time tag that
        disagrees with its counter) leaves the stream where it was."""
        nonlocal seq, t, k
        k += 1
        out.append(((seq + dseq) & 0xFFFF, t + dt, status, row(k) if r is None else r))
        if believed:
            seq, t = (seq + dseq) & 0xFFFF, t + dt

    clean(5)
    odd(1, P, OK & ~int(ImuStatus.GYRO_VALID)); clean()          # invalid
    odd(1, P, OK | int(ImuStatus.GYRO_SATURATED)); clean()       # saturated, gyro
    odd(1, P, OK | int(ImuStatus.ACCEL_SATURATED)); clean()      # saturated, accel
    odd(1, P, OK | int(ImuStatus.WARM_UP)); clean()              # a spare bit: clean
    odd(2, 2 * P); clean()                                       # one lost: a gap to bridge
    odd(2, P, believed=False); clean()                           # a counter ahead of its time tag
    odd(1, 3 * P // 2); clean()                                  # 1.5 periods: bridged, one row
    odd(1, 3 * P // 2 - 1); clean()                              # just under: clean
    odd(1, P - P // 2); clean()                                  # half a period: consistent, clean
    odd(1, P - P // 2 - 1, believed=False); clean()              # just under half: time_tag
    odd(1, 2 * P, believed=False); clean()                       # two periods, next seq: time_tag
    odd(1, P, OK, LIMITS); clean()                               # at the range: clean
    odd(1, P, OK, tuple(math.nextafter(x, math.inf) for x in LIMITS)); clean()  # beyond: range
    out.append((seq + 1, t + P, OK, out[-1][3])); seq, t = seq + 1, t + P; clean()  # stuck
    out.append(out[-1]); clean()                                 # duplicate
    a, b = (seq + 1, t + P, OK, row(900)), (seq + 2, t + 2 * P, OK, row(901))
    out += [b, a]; seq, t = seq + 2, t + 2 * P; clean()          # a swapped pair
    odd(-1, P, believed=False); clean()                          # a counter one step back: time_tag
    odd(65536 - 7, P, believed=False); clean()                   # a forged jump: time_tag
    while seq != 0xFFFD:                                         # on to the wrap: 65535 comes early,
        clean(1)
    odd(2, P, believed=False); clean()                           # then in its place, then 0
    return out


def _run(stream, batch: bool, restart_at: int | None = None, sink_cls=Collector):
    sink = sink_cls(0)
    g = InputGate(sink, P, True, SIGMA, keep_log=True)
    parts = [stream] if restart_at is None else [stream[:restart_at], stream[restart_at:]]
    for n, part in enumerate(parts):
        if n:
            g.restart()
        _feed(g, part, batch)
    g.flush()
    return sink, g


def _feed(g: InputGate, stream, batch: bool) -> None:
    """``stream`` of (seq, t_ns, status, row) into ``g``: as one batch (the fast path) or one at a time."""
    if batch:
        g.imu_batch(*(np.array([s[i] for s in stream], np.int64) for i in range(3)),
                    np.array([s[3] for s in stream]))
    else:
        for s in stream:
            g.imu(*s)


@pytest.mark.parametrize("restart_at", [None, 40])
@pytest.mark.parametrize("sink_cls", [Collector, _PlainSink])
def test_the_fast_path_equals_one_sample_at_a_time_at_every_boundary(restart_at, sink_cls):
    """Whatever the fast path takes whole must be what the rules accept one by one: the same rows,
    counters and state, at every boundary of its preconditions, after a restart, and for a sink
    that takes rows one at a time.  The stream is built so that each rule is met (counted)."""
    stream = _boundary_stream()
    s1, one = _run(stream, False, restart_at)
    s2, batch = _run(stream, True, restart_at, sink_cls)
    assert np.array_equal(s1.imu_t, s2.imu_t) and np.array_equal(s1.imu, s2.imu)
    assert one.counters.snapshot() == batch.counters.snapshot()
    assert json.dumps(one.state()) == json.dumps(batch.state())
    assert np.array_equal(one.accepted_imu()[0], batch.accepted_imu()[0])
    c = one.counters.snapshot()
    # the stream's faults, counted as the rules say: a rejection each (two saturated, six time
    # tags).  Five rejected samples held a sequence slot of their own (invalid, saturated x2, range,
    # stuck): with the one lost, six slots lost and bridged with a row each, and the 1.5-period gap
    # one row more
    r = {k.rsplit(".", 1)[1]: v for k, v in c.items() if k.startswith("imu.rejected.")}
    assert r == {"invalid": 1, "saturated": 2, "time_tag": 6, "range": 1, "stuck": 1, "duplicate": 1}
    assert c["imu.lost"] == 6 and c["imu.bridged"] == 7 and c["imu.reordered"] == 1
    assert "imu.resynchronised" not in c


def _clean_run(first: int, last: int) -> list:
    return [(k, k * P, OK, row(k)) for k in range(first, last + 1)]


BAD = OK & ~int(imu_can.ImuStatus.GYRO_VALID)
LATE_STREAMS = {
    # 8 after 10: under REORDER_NS behind the newest, held; 11 waits behind it, 12 releases both
    "held": (_clean_run(1, 10) + [(8, 8 * P, OK, row(908))] + _clean_run(11, 20),
             {"order": 1}, {"imu.reordered": 1, "imu.received": 20}),
    # 5 after 10: REORDER_NS behind the newest, released at once and rejected; the buffer's last
    # released sample is then not the gate's last accepted one, and 11 (not next after 5) waits until
    # it is REORDER_NS behind the newest: 11..13 are still held where the stream ends
    "stepped back": (_clean_run(1, 10) + [(5, 5 * P, OK, row(905))] + _clean_run(11, 13),
                     {"order": 1}, {"imu.reordered": 1}),
    # 11..15 invalid, then 10 again (released at once: a duplicate) and a valid 11, both behind the
    # newest (15), so reordered; 11 is accepted; then 16..20 (12..15 lost and bridged)
    "behind the newest": (_clean_run(1, 10) + [(k, k * P, BAD, row(k)) for k in range(11, 16)]
                          + [(10, 10 * P, OK, row(10)), (11, 11 * P, OK, row(911))] + _clean_run(16, 20),
                          {"invalid": 5, "duplicate": 1}, {"imu.reordered": 2, "imu.lost": 4, "imu.bridged": 4}),
}


@pytest.mark.parametrize("case", LATE_STREAMS)
def test_the_fast_path_equals_one_sample_at_a_time_around_a_late_sample(case):
    """A sample older than the newest one pushed goes through the reorder buffer
    (services/navigator/imu_reorder.py): held while under REORDER_NS (4 periods) behind the newest, the samples
    after it waiting behind it, or released at once.  The fast path must take nothing the one-by-one
    rules would hold, and count what they count: the two ways agree at every point of the stream,
    compared here before the end of stream (flush) releases what is held, where an end-of-stream
    comparison would not see the difference."""
    from services.navigator.imu_reorder import REORDER_NS
    assert 2 * P < REORDER_NS <= 4 * P  # the streams' "under" and "at least REORDER_NS behind"
    stream, rejected, counts = LATE_STREAMS[case]
    got = []
    for batch in (False, True):
        sink = Collector(0)
        g = InputGate(sink, P, True, SIGMA, keep_log=True)
        _feed(g, stream, batch)
        got.append((sink.imu_t, g.counters.snapshot(), json.dumps(g.state())))
    (t1, c1, st1), (t2, c2, st2) = got
    assert np.array_equal(t1, t2) and c1 == c2 and st1 == st2
    assert {k.rsplit(".", 1)[1]: v for k, v in c1.items() if k.startswith("imu.rejected.")} == rejected
    assert {k: c1.get(k) for k in counts} == counts


def test_a_keyed_gate_rejects_a_batch_as_it_rejects_each_sample_naming_it(caplog):
    """Rows of a batch carry no authenticator: a gate given the key rejects each one
    ``unauthenticated``, as :meth:`InputGate.imu` does, and the log names the first by its
    sequence number and time tag."""
    g, sink = gate(authenticated=True)
    seq, t = np.array([7, 8, 9]), np.array([7 * P, 8 * P, 9 * P])
    with caplog.at_level(logging.WARNING, logger="qhil"):
        g.imu_batch(seq, t, np.full(3, OK), np.array([row(k) for k in range(3)]))
    assert g.counters.snapshot()["imu.rejected.unauthenticated"] == 3 and len(sink.imu_t) == 0
    (msg,) = [r.getMessage() for r in caplog.records]
    assert f"seq=7 t={7 * P} ns" in msg


# -- IMU health and bridging ------------------------------------------------------------------
def _stream(g: InputGate, pairs) -> None:
    """(seq, t_ns) in order, each a valid row of its own (``row(seq)``)."""
    for seq, t in pairs:
        g.imu(seq, t, OK, row(seq))


def test_a_clean_stream_counts_what_it_received_and_nothing_else():
    """Counters a stream has no cause for are not written (a reorder counter of 0 would read as
    "reordering seen, none reordered" in the recording's stream counters)."""
    g, _ = gate()
    _stream(g, [(k, k * P) for k in range(1, 21)])
    c = g.counters.snapshot()
    assert {k: v for k, v in c.items() if v} == {"imu.received": 20} and "imu.reordered" not in c


def test_only_a_gap_longer_than_long_gap_ns_marks_the_imu_unhealthy():
    """LONG_GAP_NS is 50 ms (10 periods): a gap of exactly that is bridged and flagged but is no
    degradation; one period more is, for TROUBLE_HOLD_NS after the sample that closes it.  A short
    gap late in a stream is no degradation either."""
    from services.navigator.input_gate import LONG_GAP_NS, TROUBLE_HOLD_NS
    assert LONG_GAP_NS == 10 * P
    g, _ = gate()
    _stream(g, [(k, k * P) for k in range(1, 2001)] + [(2002, 2002 * P)])   # 2 periods, 10 s in
    _stream(g, [(2012, 2012 * P)])                                          # exactly 10 periods
    g.flush()
    assert g.counters.snapshot()["imu.bridged"] == 1 + 9 and not g.imu_trouble(2012 * P)
    _stream(g, [(2023, 2023 * P)])                                          # 11 periods
    g.flush()
    assert g.imu_trouble(2023 * P + TROUBLE_HOLD_NS - 1) and not g.imu_trouble(2023 * P + TROUBLE_HOLD_NS)


def test_a_stuck_sample_marks_the_imu_unhealthy_on_its_own():
    """One sample whose increments repeat its predecessor's bit for bit: rejected ``stuck``, and the
    IMU is unhealthy for TROUBLE_HOLD_NS from it, though the gap it leaves is one period."""
    from services.navigator.input_gate import TROUBLE_HOLD_NS
    g, _ = gate()
    _stream(g, [(k, k * P) for k in range(1, 6)])
    g.imu(6, 6 * P, OK, row(5))
    _stream(g, [(k, k * P) for k in range(7, 12)])
    assert g.counters.snapshot()["imu.rejected.stuck"] == 1
    assert g.imu_trouble(6 * P + TROUBLE_HOLD_NS - 1) and not g.imu_trouble(6 * P + TROUBLE_HOLD_NS)


def test_a_sample_exactly_max_gap_ns_ahead_is_bridged_and_one_beyond_is_an_outlier():
    """MAX_GAP_NS (one hour) is the longest gap bridged: a sample that far ahead, its counter
    agreeing, is taken; 1 ns further (its counter agrees just as well) it is ``time_tag``."""
    from services.navigator.input_gate import MAX_GAP_NS
    for extra, accepted in ((0, True), (1, False)):
        g, sink = gate()
        _stream(g, [(1, P)])
        periods = MAX_GAP_NS // P
        g.imu((1 + periods) & 0xFFFF, P + MAX_GAP_NS + extra, OK, row(7))
        g.flush()
        c = g.counters.snapshot()
        assert (c["imu.received"] == 2) is accepted and (c.get("imu.rejected.time_tag") == 1) is not accepted
        assert len(sink.imu_t) == (periods + 1 if accepted else 1)


def test_a_restart_with_no_gap_bridges_nothing_and_keeps_the_windows():
    g, _ = gate()
    told = []
    g.on_resync = lambda *a: told.append(a)
    _stream(g, [(k, k * P) for k in range(1, 6)])
    g.restart()
    _stream(g, [(6, 6 * P)])
    assert told == [(5 * P, 6 * P, 0)]
    assert g.cold_atom(window("gyro", 0, 6 * P)) == "accepted"


# -- cold-atom windows -----------------------------------------------------------------------
class _Behind(Collector):
    def accepts_window(self, t0_ns: int, t1_ns: int) -> bool:
        return False


def test_window_rules_at_their_boundaries():
    """A first window may end at any time (1 ns); a window the sink can no longer apply is
    "behind"; after a restart's bridged gap closed at T, a window starting at T is taken and one
    starting 1 ns before it is ``resync``; the stream's cycle is the last two complete windows."""
    g, _ = gate()
    assert g.cold_atom(window("gyro", 0, 1)) == "accepted"
    behind = InputGate(_Behind(0), P, True, SIGMA)
    assert behind.cold_atom(window("gyro", 0, S)) == "behind"
    assert behind.counters.snapshot()["cold_atom_gyro.rejected.stale"] == 1
    g, _ = gate()
    _stream(g, [(1, P)])
    g.restart()
    _stream(g, [(41, 41 * P)])  # 40 periods later: 39 rows bridged
    g.flush()
    T = 41 * P
    assert g.cold_atom(window("gyro", T - 1, T + S)) == "resync"
    assert g.cold_atom(window("gyro", T, T + S)) == "accepted"
    g, _ = gate()
    for k in range(3):
        for sensor in ("gyro", "accel"):
            g.cold_atom(window(sensor, k * S, k * S + S // 4))
    assert g.last_windows == [(S, S + S // 4), (2 * S, 2 * S + S // 4)]


def test_a_peer_that_went_away_has_its_own_cycle_forgotten_and_no_other():
    g, _ = gate()
    for sensor in ("gyro", "accel"):
        g.cold_atom(window(sensor, 0, S // 4))
    for k in (1, 2):
        g.altimeter(zm.AltimeterSample(k, k * S, 100.0, 1.0, True))
    g.forget_cycle("altimeter")
    assert g.alt_last == [] and g.last_windows == [(0, S // 4)]
    g.altimeter(zm.AltimeterSample(3, 3 * S, 100.0, 1.0, True))
    g.forget_cycle("cold_atom")
    assert g.last_windows == [] and g.alt_last == [3 * S]


def test_each_rejection_names_the_message_it_refused(caplog):
    """The first rejection of each (stream, reason) is logged naming the message: the IMU sample
    by sequence number and time tag, the window by its times."""
    g, sink = gate()
    _stream(g, [(k, k * P) for k in range(1, 4)])
    with caplog.at_level(logging.WARNING, logger="qhil"):
        g.imu(4, 4 * P, OK & ~int(imu_can.ImuStatus.GYRO_VALID), row(9))
        g.imu(5, 5 * P, OK | int(imu_can.ImuStatus.ACCEL_SATURATED), row(10))
        g.cold_atom(window("gyro", S, 2 * S))
        g.cold_atom(window("gyro", S // 2, 2 * S))                      # not after the last: stale
        g.cold_atom(zm.ColdAtomMeasurement("accel", 0, 0, S, 2 * S, (0.0,) * 3, (1.0,) * 3, True))
        g.restart()
        g.imu(40, 40 * P, OK, row(11))
        g.flush()
        g.cold_atom(window("accel", 40 * P - 1, 40 * P + S))
    text = {r.getMessage().split(":")[0] + ":" + r.getMessage().split("(")[1].split(")")[0]: r.getMessage()
            for r in caplog.records}
    assert f"seq=4 t={4 * P} ns" in text["imu:invalid"] and "0x0002" in text["imu:invalid"]
    assert f"seq=5 t={5 * P} ns" in text["imu:saturated"]
    assert f"ending {2 * S} ns" in text["cold_atom_gyro:stale"]
    assert "(1.0, 1.0, 1.0)" in text["cold_atom_accel:sigma"]
    assert f"starting {40 * P - 1} ns" in text["cold_atom_accel:resync"]
    behind = InputGate(_Behind(0), P, True, SIGMA)
    with caplog.at_level(logging.WARNING, logger="qhil"):
        behind.cold_atom(window("gyro", 3 * S, 4 * S))
    assert f"[{3 * S}, {4 * S}] ns" in caplog.records[-1].getMessage()


# -- the authenticated profile ---------------------------------------------------------------
def _signed(g: InputGate, seq: int, t: int, digest: bytes, verdict: str = "ok", r=None) -> None:
    g.imu(seq, t, OK, row(seq) if r is None else r, verdict, digest)


def _d(seq: int, forged: bool = False) -> bytes:
    """A frame's digest (8 bytes): one per (sequence, genuine or forged)."""
    return seq.to_bytes(4, "big") + (b"forg" if forged else b"true")


def test_a_verified_repeat_held_for_reordering_is_stale_not_a_duplicate():
    """With the key, a frame that is not fresh is a replay (``stale``), even when it reached the
    rules through the reorder buffer: 1..5, then 7 twice while 6 is late, then 6.  Both 7s are after
    the last accepted (5), so the freshness check lets them in; the second is the rules' duplicate,
    which the keyed profile names ``stale``."""
    g, sink = gate(authenticated=True)
    for k in range(1, 6):
        _signed(g, k, k * P, _d(k))
    _signed(g, 7, 7 * P, _d(7))
    _signed(g, 7, 7 * P, _d(7))
    _signed(g, 6, 6 * P, _d(6))
    g.flush()
    c = g.counters.snapshot()
    assert c["imu.rejected.stale"] == 1 and "imu.rejected.duplicate" not in c
    assert sink.imu_t.tolist() == [k * P for k in range(1, 8)]


def test_keyed_rejections_say_which_sample_and_why(caplog):
    g, _ = gate(authenticated=True)
    with caplog.at_level(logging.WARNING, logger="qhil"):
        _signed(g, 1, P, _d(1))
        _signed(g, 2, 2 * P, _d(2), verdict="mac")
        _signed(g, 3, 3 * P, None, verdict="unauthenticated")
        _signed(g, 1, P, _d(1))
    mac, unauth, stale = (r.getMessage() for r in caplog.records)
    assert f"seq=2 t={2 * P} ns" in mac and "another key" in mac
    assert f"seq=3 t={3 * P} ns" in unauth and "--can-auth-key" in unauth
    assert f"seq=1 t={P} ns" in stale and f"t={P} ns): a replay" in stale


def test_a_collision_is_noticed_on_any_sequence_number_within_claim_window_of_the_stream():
    """Claims within CLAIM_WINDOW (64) of the last accepted sequence number, behind or ahead, are
    remembered: a forged frame for the 64th behind collides with the genuine one, for the 65th it is not
    looked at; a forged claim 64 ahead waits for its genuine frame and collides with it, one 65 ahead is
    not stored (its genuine frame is then a first claim)."""
    from services.navigator.input_gate import CLAIM_WINDOW as W
    n = 200
    g, _ = gate(authenticated=True)
    for k in range(1, n + 1):
        _signed(g, k, k * P, _d(k))
    _signed(g, n - W - 1, (n - W - 1) * P, _d(n - W - 1, forged=True), verdict="mac")  # 65 behind: not looked at
    assert "imu.auth.collisions" not in g.counters.snapshot()
    _signed(g, n - W, (n - W) * P, _d(n - W, forged=True), verdict="mac")              # 64 behind: remembered
    assert g.counters.snapshot()["imu.auth.collisions"] == 1
    _signed(g, n + W, (n + W) * P, _d(n + W, forged=True), verdict="mac")              # 64 ahead: stored ...
    _signed(g, n + W + 1, (n + W + 1) * P, _d(n + W + 1, forged=True), verdict="mac")  # 65 ahead: not stored
    for k in range(n + 1, n + W + 2):
        _signed(g, k, k * P, _d(k))
    assert g.counters.snapshot()["imu.auth.collisions"] == 2  # ... and collides with its genuine frame


def test_the_forgery_alarm_holds_auth_alarm_hold_ns_from_the_collision_and_is_said_once_a_raising(caplog):
    """A collision raises the alarm over [now, now + AUTH_ALARM_HOLD_NS) of data time (now: the last
    accepted sample's time, 0 before any); another while it is raised (from its first instant on)
    extends it and is not logged again; one at the moment it ends raises (and logs) a new one."""
    from services.navigator.input_gate import AUTH_ALARM_HOLD_NS as H
    g, _ = gate(authenticated=True)
    with caplog.at_level(logging.WARNING, logger="qhil"):
        _signed(g, 9, 9 * P, _d(9, forged=True), verdict="mac")
        _signed(g, 9, 9 * P, _d(9))                                  # nothing accepted before: now = 0
        assert g.auth_alarm(0) and g.auth_alarm(H - 1) and not g.auth_alarm(H)
        assert g.auth_alarm_ns == (0, H)
        # the genuine 9 was accepted (now = 9 P): a third frame for 9 extends the alarm from 9 P
        _signed(g, 9, 9 * P, _d(9, forged=True) + b"2", verdict="mac")
        assert g.auth_alarm_ns == (0, 9 * P + H)
    assert len(caplog.records) == 2 and "sequence 9" in caplog.records[1].getMessage()  # the mac rejection, the alarm
    assert "(1 collisions so far)" in caplog.records[1].getMessage()
    g, _ = gate(authenticated=True)
    g.last_imu_t = 0
    _signed(g, 2, 2 * P, _d(2))
    with caplog.at_level(logging.WARNING, logger="qhil"):
        caplog.clear()
        _signed(g, 2, 2 * P, _d(2, forged=True), verdict="mac")
        # another collision at the alarm's first instant (no sample accepted between): raised already
        _signed(g, 2, 2 * P, _d(2, forged=True) + b"4", verdict="mac")
    assert g.auth_alarm_ns == (2 * P, 2 * P + H)
    assert sum("CAN forgery alarm" in r.getMessage() for r in caplog.records) == 1
    g.last_imu_t = 2 * P + H                                          # the alarm ends now
    with caplog.at_level(logging.WARNING, logger="qhil"):
        caplog.clear()
        _signed(g, 2, 2 * P, _d(2, forged=True) + b"3", verdict="mac")
    assert g.auth_alarm_ns == (2 * P + H, 2 * P + 2 * H)
    assert any("CAN forgery alarm" in r.getMessage() for r in caplog.records)


def test_a_checkpoint_keeps_the_claims_and_the_alarm_and_an_older_one_without_them_restores():
    g, _ = gate(authenticated=True)
    _signed(g, 1, P, _d(1))
    _signed(g, 1, P, _d(1, forged=True), verdict="mac")
    doc = json.loads(json.dumps(g.state()))
    back, _ = gate(authenticated=True)
    back.restore(doc)
    assert back.auth_alarm_ns == g.auth_alarm_ns and back.auth_alarm(P)
    _signed(back, 1, P, _d(1, forged=True) + b"x", verdict="mac")
    assert back.counters.snapshot()["imu.auth.collisions"] == 2         # the claim on 1 came back
    old = {k: v for k, v in doc.items() if k not in ("auth_claims", "auth_alarm_ns")}
    before, _ = gate(authenticated=True)
    before.restore(old)
    assert before.auth_alarm_ns == (-1, -1) and not before.auth_alarm(P)


def test_unverified_frames_are_counted_by_the_number_given_and_said_once(caplog):
    g, _ = gate()
    with caplog.at_level(logging.WARNING, logger="qhil"):
        g.auth_unverified("FD profile 1", 5)
        g.auth_unverified("FD profile 1", 3)
    assert g.counters.snapshot()["imu.auth.unverified"] == 8
    (msg,) = [r.getMessage() for r in caplog.records]
    assert "FD profile 1" in msg and "UNVERIFIED" in msg


def test_the_fast_path_measures_a_samples_interval_from_its_predecessor_near_time_zero():
    """A stream that starts 0.4 periods into the scenario, its second sample 0.4 periods later: the
    interval is 0.4 periods, not the 1.2 a sum of the two times would give, so the second sample's
    time tag disagrees with its counter (``time_tag``) on both paths."""
    stream = [(1, 2 * P // 5, OK, row(1)), (2, 4 * P // 5, OK, row(2))] + \
        [(k, 2 * P // 5 + (k - 1) * P, OK, row(k)) for k in range(3, 12)]
    s1, one = _run(stream, False)
    s2, batch = _run(stream, True)
    assert one.counters.snapshot()["imu.rejected.time_tag"] == 1
    assert np.array_equal(s1.imu_t, s2.imu_t) and one.counters.snapshot() == batch.counters.snapshot()


@pytest.mark.parametrize("keyed", [False, True])
def test_a_sample_held_across_a_resynchronisation_is_out_of_order_or_with_the_key_stale(keyed):
    """1..5, then 7 (held: 6 is missing); then a sensor restart: RESYNC_SAMPLES samples of a new
    sequence 100 periods on, which disagree with the old one and are rejected ``time_tag`` until the
    last of them re-synchronises the gate.  At the end of the stream the held 7 comes out behind the
    new stream: ``order``, which the keyed profile names ``stale`` (it passed the freshness check
    when it arrived)."""
    from services.navigator.input_gate import RESYNC_SAMPLES
    g, _ = gate(authenticated=keyed)
    pairs = [(k, k * P) for k in (1, 2, 3, 4, 5, 7)]
    pairs += [(1000 + k, (100 + k) * P) for k in range(RESYNC_SAMPLES)]  # then the end of the stream
    for seq, t in pairs:
        g.imu(seq, t, OK, row(seq), "ok" if keyed else None, _d(seq) if keyed else None)
    g.flush()
    c = g.counters.snapshot()
    assert c["imu.resynchronised"] == 1 and c["imu.rejected.time_tag"] == RESYNC_SAMPLES - 1
    late = "stale" if keyed else "order"
    assert c[f"imu.rejected.{late}"] == 1 and not c.get(f"imu.rejected.{'order' if keyed else 'stale'}")
