"""The navigator's streaming API gives, bit for bit, the batch result, whatever the arrival order."""
import dataclasses

import numpy as np
import pytest

from hil import cold_atom
from hil.imu_model import ImuErrors, ImuNoise, grade, increment_sigma, measure
from hil.navigator import Navigator, NavigatorConfig, Solutions


def _sensors(short_flight, rng):
    """An aviation-grade IMU's increments and the cold-atom windows of the first 60 s."""
    g = grade("aviation")
    imu = measure(short_flight.imu_truth, 0.005, ImuErrors.draw(g, rng), ImuNoise(*increment_sigma(g, "density", 0.005), rng))
    cfg = dataclasses.replace(cold_atom.ColdAtomConfig(), gyro_noise=1e-7)
    return imu, cold_atom.measure(cfg, short_flight.imu_t, short_flight.imu_truth, 60.0, np.eye(3), rng)


def _add_window(nav, cam, k: int, first: str = "accel") -> None:
    """Queue window ``k`` of ``cam``, both halves, ``first`` (accel or gyro) before the other."""
    halves = {"accel": (cam.accel[k], [0.0] * 3, cam.accel_valid[k]), "gyro": (cam.gyro[k], [1e-7] * 3, cam.gyro_valid[k])}
    for sensor in (first, "gyro" if first == "accel" else "accel"):
        nav.add_cold_atom(sensor, cam.t0[k], cam.t1[k], *halves[sensor])


def _add_imu(nav, flight, imu, i: int, j: int) -> int:
    """Queue increments ``i..j-1``; returns ``j``."""
    for q in range(i, j):
        nav.add_imu(flight.imu_t[q], imu[q])
    return j


@pytest.mark.parametrize("mode", ["running", "window", "both", "ekf"])
def test_streaming_in_random_blocks_equals_batch(short_flight, mode):
    rng = np.random.default_rng(21)
    imu, cam = _sensors(short_flight, rng)
    n = 12_000  # the first 60 s
    conf = NavigatorConfig(calibration=mode, output_rate_hz=50.0, misalignment_sigma_deg=0.02)
    alt_t, alt_h = short_flight.alt_t[:600], short_flight.alt_h[:600]
    batch = Navigator(conf, short_flight.initial).run(short_flight.imu_t[:n], imu[:n], cam, alt_t, alt_h)

    nav = Navigator(conf, short_flight.initial)
    parts = []
    # Deliver in time order per stream but with the cold-atom messages late and accel before gyro;
    # advance to each stream's watermark as a service would.
    order = rng.permutation(len(cam.t0))
    delivered = np.zeros(len(cam.t0), bool)
    i = 0
    while i < n:
        i = _add_imu(nav, short_flight, imu, i, min(n, i + int(rng.integers(1, 400))))
        t_now = short_flight.imu_t[i - 1]
        for k in order:
            if not delivered[k] and (cam.t1[k] + 300_000_000 <= t_now or i == n):
                _add_window(nav, cam, k)
                delivered[k] = True
        for t, h in zip(alt_t, alt_h):
            if t <= t_now and t > nav.t_ns:
                nav.add_altitude(t, h)
        watermark = max([cam.t1[k] for k in range(len(cam.t0)) if delivered[k]], default=0)
        parts.append(nav.advance(min(t_now, watermark) if i < n else t_now))
    stream = Solutions.concat(parts)
    np.testing.assert_array_equal(stream.t_ns, batch.t_ns)
    np.testing.assert_array_equal(stream.rows, batch.rows)


def test_bad_navigator_config_names_the_key():
    with pytest.raises(ValueError, match="navigator.calibration must be one of"):
        NavigatorConfig(calibration="sometimes")
    with pytest.raises(ValueError, match="navigator.mechanisation"):
        NavigatorConfig(mechanisation="rk4")


def test_running_mode_applies_windows_that_arrive_after_their_start_exactly_as_batch(short_flight):
    """The service's horizon in RUNNING mode is just before the next window's end, so each
    window's measurement is queued after its increments were integrated.  Expected: the same
    rows as batch to the last bit (the running estimate only changes at a window's end, and the
    classical integral is summed over the same increments in the same order from the history),
    every window applied, none missed."""
    rng = np.random.default_rng(5)
    imu, cam = _sensors(short_flight, rng)
    n = 12_000
    conf = NavigatorConfig(calibration="running", output_rate_hz=50.0)
    batch_nav = Navigator(conf, short_flight.initial)
    batch = batch_nav.run(short_flight.imu_t[:n], imu[:n], cam)

    nav = Navigator(conf, short_flight.initial)
    parts, i, k = [], 0, 0
    while i < n:
        i = _add_imu(nav, short_flight, imu, i, min(n, i + int(rng.integers(1, 60))))
        t_now = short_flight.imu_t[i - 1]
        # a window's measurement comes once the IMU stream has reached its end
        while k < len(cam.t0) and cam.t1[k] <= t_now:
            assert nav.accepts_window(cam.t0[k], cam.t1[k])
            _add_window(nav, cam, k, first="gyro")
            k += 1
        nxt_end = cam.t1[k] - 1 if k < len(cam.t0) else t_now
        parts.append(nav.advance(min(t_now, nxt_end)))
    parts.append(nav.advance(short_flight.imu_t[n - 1]))
    stream = Solutions.concat(parts)
    np.testing.assert_array_equal(stream.t_ns, batch.t_ns)
    np.testing.assert_array_equal(stream.rows, batch.rows)
    assert nav.counters == batch_nav.counters
    assert nav.counters["windows_missed"] == 0 and nav.counters["windows_applied_gyro"] == k > 100


def test_a_window_older_than_the_history_is_missed_not_applied(short_flight):
    """A window whose start has left the history (or in WINDOW mode, any window already entered)
    cannot be applied exactly: accepts_window says so and the kernel counts it missed."""
    for mode, expect_ok in (("running", True), ("both", False)):
        nav = Navigator(NavigatorConfig(calibration=mode), short_flight.initial)
        for j in range(400):  # 2 s
            nav.add_imu(short_flight.imu_t[j], short_flight.imu_truth[j])
        nav.advance(short_flight.imu_t[399])
        t0, t1 = short_flight.imu_t[300], short_flight.imu_t[450]
        assert nav.accepts_window(t0, t1) is expect_ok
        assert not nav.accepts_window(short_flight.imu_t[100], short_flight.imu_t[150])  # ended: too late
        nav.add_cold_atom("gyro", short_flight.imu_t[100], short_flight.imu_t[150], [0.0] * 3, [1e-7] * 3, True)
        nav.add_cold_atom("accel", short_flight.imu_t[100], short_flight.imu_t[150], [0.0] * 3, [1e-7] * 3, True)
        for j in range(400, 500):
            nav.add_imu(short_flight.imu_t[j], short_flight.imu_truth[j])
        nav.advance(short_flight.imu_t[499])
        assert nav.counters["windows_missed"] == 1 and nav.counters["windows_applied_gyro"] == 0


def _stream_with_restarts(short_flight, conf, imu, cam, n, restart_every: int | None):
    """Stream the first ``n`` increments as a service would, in blocks of 1..399 rows, altimeter fixes as
    they fall due.  RUNNING: each window once the IMU has reached its end, advancing to just before the
    next one's end (so windows come late, applied from the history); else: windows 0.3 s after their
    end, advancing to the last delivered one's end.
    Every ``restart_every`` blocks, the navigator is replaced by a new one restored from its
    :meth:`~hil.navigator.Navigator.state` (copied through an ``.npz`` file's bytes, as a checkpoint
    keeps it).  Returns (solutions, the last navigator, the IMU rows queued at each restart)."""
    import io
    rng = np.random.default_rng(8)
    nav = Navigator(conf, short_flight.initial)
    alt_t, alt_h = short_flight.alt_t[:600], short_flight.alt_h[:600]
    parts, queued, i, k, a, blocks = [], [], 0, 0, 0, 0
    while i < n:
        i = _add_imu(nav, short_flight, imu, i, min(n, i + int(rng.integers(1, 400))))
        t_now = short_flight.imu_t[i - 1]
        late = 0 if nav.late_windows else 300_000_000
        while k < len(cam.t0) and (cam.t1[k] + late <= t_now or i == n):
            _add_window(nav, cam, k)
            k += 1
        while a < len(alt_t) and alt_t[a] <= t_now:
            nav.add_altitude(alt_t[a], alt_h[a])
            a += 1
        blocks += 1
        if restart_every and blocks % restart_every == 0:
            buf = io.BytesIO()
            np.savez(buf, **nav.state())
            state = dict(np.load(io.BytesIO(buf.getvalue())))
            queued.append(nav.queued_imu)  # what the restore must carry
            fresh = Navigator(conf, short_flight.initial)
            fresh.restore(state)
            after = fresh.state()
            assert all(np.array_equal(after[key], state[key]) for key in state)
            nav = fresh
        if nav.late_windows:
            horizon = min(t_now, cam.t1[k] - 1) if k < len(cam.t0) else t_now
        else:
            horizon = t_now if i == n else min(t_now, cam.t1[k - 1] if k else 0)
        parts.append(nav.advance(horizon))
    return Solutions.concat(parts), nav, queued


@pytest.mark.parametrize("mode", ["running", "window", "both", "ekf"])
def test_a_navigator_restored_from_its_state_mid_stream_goes_on_bit_for_bit(short_flight, mode):
    """What a checkpoint keeps (:meth:`Navigator.state`) is everything later solutions depend on: a
    navigator restored from it, mid-stream, with IMU rows, cold-atom windows and altimeter fixes
    queued and (RUNNING) the history of raw increments kept for late windows, goes on exactly as the
    one never stopped.  Expected: the rows and counters of the uninterrupted stream, to the last bit
    (the determinism contract; the uninterrupted stream equals the batch run,
    test_streaming_in_random_blocks_equals_batch)."""
    imu, cam = _sensors(short_flight, np.random.default_rng(21))
    n = 12_000
    conf = NavigatorConfig(calibration=mode, output_rate_hz=50.0, misalignment_sigma_deg=0.02)
    ref, ref_nav, _ = _stream_with_restarts(short_flight, conf, imu, cam, n, None)
    got, got_nav, queued = _stream_with_restarts(short_flight, conf, imu, cam, n, 7)
    assert len(queued) >= 5 and min(queued) > 0  # restarts with rows still queued
    np.testing.assert_array_equal(got.t_ns, ref.t_ns)
    np.testing.assert_array_equal(got.rows, ref.rows)
    assert got_nav.counters == ref_nav.counters
    assert ref_nav.counters["windows_applied_gyro"] > 100 and ref_nav.counters["windows_missed"] == 0
    assert ref_nav.counters["altitude_fixes"] == 600
    if ref_nav.late_windows:  # the restores carried a history that windows were applied from
        assert len(ref_nav.history()[1]) > 0


def test_a_state_that_does_not_fit_is_refused():
    """restore() refuses, with the reason, a state of another shape or another configuration, and
    restore_history() a history whose times and rows do not pair (n + 1 times for n rows)."""
    from hil.navigator import InitialState
    init = InitialState(0, 0.9, -0.002, 100.0, np.zeros(3), np.zeros(3))
    nav = Navigator(NavigatorConfig(calibration="running"), init)
    state = nav.state()
    other = Navigator(NavigatorConfig(calibration="window"), init)
    with pytest.raises(ValueError) as e:
        other.restore(state)
    assert str(e.value) == "calibration parameters differ from this configuration"
    with pytest.raises(ValueError, match=r"cal has shape \(3,\)"):
        nav.restore({**state, "cal": np.zeros(3)})
    with pytest.raises(ValueError, match="history: 2 times for 2 rows"):
        nav.restore_history(np.zeros(2, np.int64), np.zeros((2, 6)), 0)
    nav.restore(state)  # its own state fits


def test_an_advance_into_a_queued_window_stops_at_its_start_in_the_window_modes(short_flight):
    """WINDOW modes re-integrate a window whole: asked to advance to a time inside a queued window (the
    IMU stream has not yet reached its end), the navigator stops at the window's start, keeps the
    window queued (pending_window_ends) and applies it once the increments reach its end; the result
    is the batch run's to the last bit and no window is missed.  RUNNING goes on into the window (its
    increments need nothing of the measurement until its end) and keeps it queued until then."""
    imu, cam = _sensors(short_flight, np.random.default_rng(4))
    k = 3
    t0, t1 = int(cam.t0[k]), int(cam.t1[k])
    inside = (t0 + t1) // 2
    n = int(np.searchsorted(short_flight.imu_t, t1)) + 400
    for mode in ("window", "both", "running"):
        conf = NavigatorConfig(calibration=mode, output_rate_hz=50.0)
        batch_nav = Navigator(conf, short_flight.initial)
        batch = batch_nav.run(short_flight.imu_t[:n], imu[:n], {key: row for key, row in _rows(cam).items()
                                                                   if key[1] <= t1})
        nav = Navigator(conf, short_flight.initial)
        for q in range(k + 1):
            _add_window(nav, cam, q)
        assert nav.pending_window_ends() == [int(t) for t in cam.t1[:k + 1]]
        _add_imu(nav, short_flight, imu, 0, n)
        parts = [nav.advance(inside)]
        if mode == "running":
            assert nav.t_ns == int(short_flight.imu_t[np.searchsorted(short_flight.imu_t, inside, "right") - 1])
        else:
            assert t0 - 5_000_000 < nav.t_ns <= t0
        assert nav.pending_window_ends() == [t1]  # the earlier ones applied, this one still queued
        parts.append(nav.advance(int(short_flight.imu_t[n - 1])))
        assert nav.pending_window_ends() == []
        stream = Solutions.concat(parts)
        np.testing.assert_array_equal(stream.rows, batch.rows)
        assert nav.counters == batch_nav.counters and nav.counters["windows_missed"] == 0
        assert nav.counters["windows_applied_gyro"] == k + 1


def _rows(cam, ks=None) -> dict:
    """The windows of ``cam`` (or windows ``ks`` of it) as rows keyed (t0, t1) (hil.navigator.set_window_row),
    with the halves :func:`_add_window` sends."""
    from hil.navigator import set_window_row
    rows: dict = {}
    for k in range(len(cam.t0)) if ks is None else ks:
        set_window_row(rows, "accel", cam.t0[k], cam.t1[k], cam.accel[k], [0.0] * 3, cam.accel_valid[k])
        set_window_row(rows, "gyro", cam.t0[k], cam.t1[k], cam.gyro[k], [1e-7] * 3, cam.gyro_valid[k])
    return rows


def test_windows_whose_end_the_increments_have_not_reached_stay_queued(short_flight):
    """advance(until) past two queued windows' ends, with increments only into the second (RUNNING: it
    started before the state's time, so it is applied from the history later): the first is applied,
    the second stays queued with the history it needs, and is applied, not missed, once the increments
    reach its end; the same as batch to the last bit."""
    imu, cam = _sensors(short_flight, np.random.default_rng(6))
    conf = NavigatorConfig(calibration="running", output_rate_hz=50.0)
    t1a, t0b, t1b = int(cam.t1[2]), int(cam.t0[3]), int(cam.t1[3])
    n = int(np.searchsorted(short_flight.imu_t, t1b)) + 400
    batch_nav = Navigator(conf, short_flight.initial)
    batch = batch_nav.run(short_flight.imu_t[:n], imu[:n], {k: r for k, r in _rows(cam).items() if k[1] <= t1b})
    nav = Navigator(conf, short_flight.initial)
    mid = int(np.searchsorted(short_flight.imu_t, (t0b + t1b) // 2))
    _add_imu(nav, short_flight, imu, 0, mid)
    for q in range(4):
        _add_window(nav, cam, q)
    parts = [nav.advance(t1b + 1_000_000_000)]  # past both ends: the increments stop inside the second
    assert nav.counters["windows_applied_gyro"] == 3 and nav.pending_window_ends() == [t1b]
    assert nav.accepts_window(t0b, t1b) and t1a <= nav.history_cut_ns < t0b
    _add_imu(nav, short_flight, imu, mid, n)
    parts.append(nav.advance(int(short_flight.imu_t[n - 1])))
    np.testing.assert_array_equal(Solutions.concat(parts).rows, batch.rows)
    assert nav.counters == batch_nav.counters and nav.counters["windows_applied_gyro"] == 4


def test_a_window_older_than_the_history_kept_is_missed(short_flight):
    """RUNNING keeps HISTORY_NS of raw increments for late windows, in the blocks it integrated: a window
    still open (its end not yet reached) that started more than HISTORY_NS and a whole block before the
    state's time cannot be applied exactly any more, and accepts_window says so; one that started
    within HISTORY_NS can.  (Windows that long are not the cold-atom sensor's, but the rule is the
    navigator's; a late window must also not have ended, hil.kernel.late_window_ok.)"""
    from hil.navigator import HISTORY_NS
    imu, _ = _sensors(short_flight, np.random.default_rng(7))
    nav = Navigator(NavigatorConfig(calibration="running"), short_flight.initial)
    i = 0
    for step in [200] * 50:  # 1 s blocks, 50 s: no window queued, so only HISTORY_NS trims the history
        i = _add_imu(nav, short_flight, imu, i, i + step)
        nav.advance(int(short_flight.imu_t[i - 1]))
    hist_t, _ = nav.history()
    assert nav.t_ns - HISTORY_NS - 1_000_000_000 <= hist_t[0] <= nav.t_ns - HISTORY_NS
    end = nav.t_ns + 2_000_000_000
    assert not nav.accepts_window(nav.t_ns - HISTORY_NS - 2_000_000_000, end)
    assert nav.accepts_window(nav.t_ns - HISTORY_NS + 1_000_000_000, end)


@pytest.mark.parametrize("case", ["end-is-state-time", "end-inside-last-increment", "missed-then-late"])
def test_late_windows_at_the_edges_of_the_history_apply_as_batch(short_flight, case):
    """RUNNING mode, each window queued only once the state has reached or passed its end, which the
    kernel applies from the history at once (the update's place is right after the increment that
    reaches the window's end, which is the last integrated: hil.kernel.late_window_ok).  Expected: the
    rows of a batch run that knew the windows in time, bit for bit.
    - end-is-state-time: windows on the increments' grid, the state advanced to exactly each end;
    - end-inside-last-increment: windows 2.5 ms off the grid, the state at the first increment end
      past each window's end (that increment counts pro rata);
    - (both: the history's first increment straddles the next window's start, the last one's end)
    - missed-then-late: windows 0 and 1 are queued only after window 2 was applied (their starts
      have left the history) together with window 3, which is late but in the history: 0 and 1 are
      counted missed, 3 applied; the batch run is given windows 2 onwards."""
    rng = np.random.default_rng(8)
    g = grade("aviation")
    imu = measure(short_flight.imu_truth, 0.005, ImuErrors.draw(g, rng), ImuNoise(*increment_sigma(g, "density", 0.005), rng))
    offset = 0.0 if case == "end-is-state-time" else 0.0025
    cfg = cold_atom.ColdAtomConfig(gyro_noise=1e-7, offset_s=offset)
    cam = cold_atom.measure(cfg, short_flight.imu_t, short_flight.imu_truth, 20.0, np.eye(3), rng)
    n = 4000  # 20 s
    imu_t = short_flight.imu_t[:n]
    conf = NavigatorConfig(calibration="running", output_rate_hz=50.0)
    dropped = (0, 1) if case == "missed-then-late" else ()
    batch_nav = Navigator(conf, short_flight.initial)
    batch = batch_nav.run(imu_t, imu[:n], _rows(cam, [k for k in range(len(cam.t0)) if k not in dropped]))
    # (state time to advance to, windows queued first): window k once the state has reached its end
    ends = imu_t[np.searchsorted(imu_t, cam.t1, side="left")]
    assert (np.array_equal(ends, cam.t1) if case == "end-is-state-time" else np.all(ends > cam.t1))
    plan = [(int(ends[0]), [])] + [(int(ends[k + 1]), [k]) for k in range(len(cam.t0) - 1)]
    if case == "missed-then-late":
        plan[1:4] = [(int(ends[1]), []), (int(ends[2]), []), (int(ends[3]), [2])]
        plan[4] = (plan[4][0], [0, 1, 3])
    plan.append((int(imu_t[-1]), [len(cam.t0) - 1]))
    nav = Navigator(conf, short_flight.initial)
    parts, i = [], 0
    for t_stop, ks in plan:
        t_stop = min(t_stop, int(imu_t[-1]))
        i = _add_imu(nav, short_flight, imu, i, int(np.searchsorted(imu_t, t_stop, side="right")))
        for k in ks:
            _add_window(nav, cam, k, first="gyro")
        parts.append(nav.advance(t_stop))
    stream = Solutions.concat(parts)
    np.testing.assert_array_equal(stream.t_ns, batch.t_ns)
    np.testing.assert_array_equal(stream.rows, batch.rows)
    c, c_batch = nav.counters, batch_nav.counters
    assert c.pop("windows_missed") == len(dropped) and c_batch.pop("windows_missed") == 0
    assert c == c_batch and c["windows_applied_gyro"] > 30


def _no_dead_time(short_flight, n):
    """Duty cycle 1 (no dead time: each window starts where the one before ends) at 2 Hz, window edges
    2.5 ms off the 5 ms increments, over the first ``n`` increments: every edge but the first lies inside an
    increment that the window before and the window after share."""
    cfg = cold_atom.ColdAtomConfig(gyro_noise=1e-7, offset_s=0.0025, duty_cycle=1.0)
    imu, _ = _sensors(short_flight, np.random.default_rng(8))
    cam = cold_atom.measure(cfg, short_flight.imu_t, short_flight.imu_truth, n * 0.005, np.eye(3),
                            np.random.default_rng(9))
    ends = short_flight.imu_t[:n]
    assert np.all(np.isin(cam.t0[1:], ends, invert=True)) and np.array_equal(cam.t0[1:], cam.t1[:-1])
    return imu[:n], cam


@pytest.mark.parametrize("shift", [0, 1_700_000_000 * 10 ** 9])
@pytest.mark.parametrize("mode", ["running", "window", "both", "ekf"])
def test_windows_with_less_dead_time_than_one_increment_are_all_applied(short_flight, mode, shift):
    """With no dead time off the IMU's grid each window shares an increment with the one before; none may
    be counted missed (before the fix, 19 of 39 were, every other one).  RUNNING: the bias estimate is the
    scalar Kalman filter of eqs. 12-13 over the samples z = (classical - cold-atom) / T, computed here with
    numpy, each classical integral taking every increment's overlap with the window pro rata (the shared
    increment's share included: leaving it out moves z by its share of the Earth rate and more).  The same
    with every time tag shifted by a Unix time in ns (test_navigator_setup's time-tag test: the increment
    kept for the next window is held in int64 ns too, or its share is cut at 256 ns)."""
    n = 4000  # 20 s
    imu, cam = _no_dead_time(short_flight, n)
    cam = dataclasses.replace(cam, t0=cam.t0 + shift, t1=cam.t1 + shift)
    t = short_flight.imu_t[:n] + shift
    nav = Navigator(NavigatorConfig(calibration=mode),
                    dataclasses.replace(short_flight.initial, t_ns=short_flight.initial.t_ns + shift))
    prior = nav.cal.copy()
    nav.run(t, imu, cam)
    done = np.flatnonzero(cam.t1 <= t[-1])
    assert nav.counters["windows_missed"] == 0
    assert nav.counters["windows_applied_gyro"] == nav.counters["windows_applied_accel"] == len(done) == 39
    if mode != "running":
        return
    from hil import kernel as kn
    starts = np.concatenate([[short_flight.initial.t_ns + shift], t[:-1]])
    x, p = prior[kn.BIAS:kn.BIAS + 6].copy(), prior[kn.PVAR:kn.PVAR + 6].copy()
    var_inc, q = nav.calp[kn.P_VAR_INC:kn.P_VAR_INC + 6], nav.calp[kn.P_Q:kn.P_Q + 6]
    t_last = prior[kn.T_LAST]
    for k in done:
        w = np.clip(np.minimum(t, cam.t1[k]) - np.maximum(starts, cam.t0[k]), 0, None) / (t - starts)
        tw = (cam.t1[k] - cam.t0[k]) * 1e-9
        z = (w @ imu - np.concatenate([cam.gyro[k], cam.accel[k]])) / tw
        r = (w ** 2).sum() * var_inc / tw ** 2 + np.repeat([cam.gyro_sigma, cam.accel_sigma], 3) ** 2
        p = p + q * (cam.t1[k] * 1e-9 - t_last)
        gain = p / (p + r)
        x, p, t_last = x + gain * (z - x), (1 - gain) * p, cam.t1[k] * 1e-9
    np.testing.assert_allclose(nav.cal[kn.BIAS:kn.BIAS + 6], x, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(nav.cal[kn.PVAR:kn.PVAR + 6], p, rtol=1e-9)


@pytest.mark.parametrize("mode", ["running", "window", "both", "ekf"])
def test_streaming_with_no_dead_time_equals_batch(short_flight, mode):
    """The same windows streamed in random blocks, each delivered some time after its end, with altimeter
    fixes, advanced as the service does (RUNNING: to just before the next window's end; WINDOW modes: to
    Navigator.window_horizon of the next window's start, which takes the increment shared with the window
    before when it closes that one): the batch result bit for bit, nothing missed."""
    n = 4000
    imu, cam = _no_dead_time(short_flight, n)
    t = short_flight.imu_t[:n]
    alt_t, alt_h = short_flight.alt_t[:100], short_flight.alt_h[:100]
    conf = NavigatorConfig(calibration=mode, output_rate_hz=50.0, misalignment_sigma_deg=0.02)
    batch_nav = Navigator(conf, short_flight.initial)
    batch = batch_nav.run(t, imu, _rows(cam), alt_t, alt_h)  # the rows _add_window sends
    nav = Navigator(conf, short_flight.initial)
    rng = np.random.default_rng(31)
    parts, i, k, ja = [], 0, 0, 0
    while i < n:
        i = _add_imu(nav, short_flight, imu, i, min(n, i + int(rng.integers(1, 150))))
        t_now = int(t[i - 1])
        while k < len(cam.t0) and (cam.t1[k] + int(rng.integers(0, 200_000_000)) <= t_now or i == n):
            _add_window(nav, cam, k)
            k += 1
        while ja < len(alt_t) and alt_t[ja] <= t_now:
            nav.add_altitude(alt_t[ja], alt_h[ja])
            ja += 1
        if i == n:
            horizon = t_now
        elif k == len(cam.t0):
            horizon = min(t_now, int(alt_t[alt_t <= t_now].max()))
        elif nav.late_windows:
            horizon = min(t_now, int(cam.t1[k]) - 1)
        else:
            horizon = min(t_now, nav.window_horizon(int(cam.t0[k])))
        lowered = k and rng.random() < 0.3
        if lowered:  # any earlier horizon is a true one too (a slower peer's, say): here one just after
            # the last window's end, often inside the increment that closes it
            horizon = min(horizon, int(cam.t1[k - 1]) + int(rng.integers(0, 5_000_000)))
        parts.append(nav.advance(horizon))
        if not lowered and i < n:  # the service's horizon holds no window back once the IMU has passed its end
            assert not [t1 for t1 in nav.pending_window_ends() if t1 <= t_now - 5_000_000]
    stream = Solutions.concat(parts)
    np.testing.assert_array_equal(stream.t_ns, batch.t_ns)
    np.testing.assert_array_equal(stream.rows, batch.rows)
    assert nav.counters == batch_nav.counters and nav.counters["windows_missed"] == 0


def test_window_horizon_takes_the_increment_across_the_next_start_only_when_it_closes_a_window():
    """Navigator.window_horizon (WINDOW modes): increments may be integrated up to the next window's start,
    or through the increment across that start when it also closes a queued window (the next window then
    takes its share from the history, as in batch).  An increment across the next start that closes no
    window must wait for that window: batch re-integrates all of it with the window's own correction."""
    from hil.navigator import InitialState
    ms = 1_000_000

    def horizon(ends_ms, windows_ms, t0_next_ms):
        nav = Navigator(NavigatorConfig(calibration="both"), InitialState(0, 0.9, 0.0, 100.0, np.zeros(3), np.zeros(3)))
        for te in ends_ms:
            nav.add_imu(int(te * ms), np.zeros(6))
        for t0, t1 in windows_ms:
            nav.add_cold_atom("gyro", int(t0 * ms), int(t1 * ms), [0.0] * 3, [1e-7] * 3, True)
        return nav.window_horizon(int(t0_next_ms * ms)) / ms

    assert horizon([5, 10, 15, 20], [(1, 12.5)], 12.5) == 15  # (10, 15] closes [1, 12.5] and crosses 12.5
    assert horizon([5, 10, 15, 20], [(1, 12.5)], 14) == 15  # dead time 1.5 ms, inside the same increment
    assert horizon([5, 10, 10, 15, 20], [(1, 12.5)], 12.5) == 15  # a repeated time tag does not end the search
    assert horizon([5, 10, 15, 20], [(1, 10)], 12.5) == 12.5  # [1, 10] ends at the start of (10, 15]: it closes none
    assert horizon([5, 10, 15, 20], [(1, 7.5)], 12.5) == 12.5  # closed by (5, 10], a whole increment before
    assert horizon([5, 10], [(1, 7.5)], 12.5) == 12.5  # the increment across 12.5 has not come
    assert horizon([5, 10, 15], [], 10) == 10  # an increment ending at the next start does not cross it
