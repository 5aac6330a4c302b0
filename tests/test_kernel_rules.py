"""Single rules of the compiled kernel (hil/kernel.py), each against a hand calculation.

Each test drives the real Navigator (hence the real numba kernel) with a handful of
hand-made increments, windows or altimeter fixes, small enough that the expected state
follows in closed form; none compares with the kernel's own earlier output.
"""
import math

import numpy as np
import pytest

from hil import kernel as kn
from hil import strapdown as sd
from hil.imu_model import grade, increment_sigma
from hil.navigator import InitialState, Navigator, NavigatorConfig

DT_NS = 5_000_000          # 200 Hz
N_WIN = 50                 # increments in one 0.25 s window
TW = N_WIN * DT_NS * 1e-9  # window length, s
LAT, LON, H0 = math.radians(51.0), math.radians(-0.1), 1000.0


def _navigator(**cfg):
    return Navigator(NavigatorConfig(**cfg), InitialState(0, LAT, LON, H0, np.zeros(3), np.zeros(3)))


def _strapdown_end(rows) -> np.ndarray:
    """Latitude, longitude (rad), height (m) and NED velocity (m/s) where hil.strapdown's quaternion step,
    called here row by row from :func:`_navigator`'s start, ends."""
    nav = sd.initial_state(LAT, LON, H0, np.zeros(3), 0.0, 0.0, 0.0)
    for row in rows:
        sd.step(sd.MECHANISATIONS["quaternion"], nav, row[:3].copy(), row[3:].copy(), DT_NS * 1e-9)
    return nav[[sd.LAT, sd.LON, sd.H, sd.VN, sd.VE, sd.VD]]


@pytest.mark.parametrize("convention", ["density", "per-sample"])
def test_running_update_weighs_the_cold_atom_sigma_in_the_measurement_variance(convention):
    # One window, zero classical increments, a cold-atom integral I and a 1-sigma s (per axis).
    # Hand calculation of the scalar Kalman update (eqs. 12-13, hil/kernel.py docstring):
    #   z = (sum of classical increments - I) / T_w = -I / T_w
    #   R = n sigma_inc^2 / T_w^2 + s^2,  P0 = (grade bias sigma)^2
    #   b = P0 / (P0 + R) * z,  P = P0 R / (P0 + R)
    # s is chosen so s^2 = 3 P0 dominates R: dropping s^2 from R changes b by a factor >= 2.
    g = grade("aviation")
    nav = _navigator(calibration="running", calibrate="both", noise_convention=convention)
    for i in range(1, N_WIN + 1):
        nav.add_imu(i * DT_NS, np.zeros(6))
    i_g = np.array([2.0, -1.0, 0.5]) * g.gyro_bias * TW
    i_a = np.array([-1.5, 1.0, 3.0]) * g.accel_bias * TW
    s_g = math.sqrt(3.0) * g.gyro_bias * np.array([1.0, 0.5, 2.0])
    s_a = math.sqrt(3.0) * g.accel_bias * np.array([2.0, 1.0, 0.5])
    nav.add_cold_atom("gyro", 0, N_WIN * DT_NS, i_g, s_g, True)
    nav.add_cold_atom("accel", 0, N_WIN * DT_NS, i_a, s_a, True)
    nav.advance(N_WIN * DT_NS)
    assert nav.counters["windows_applied_gyro"] == nav.counters["windows_applied_accel"] == 1
    s_th, s_dv = increment_sigma(g, convention, DT_NS * 1e-9)
    for sl, integral, sig, p0, s_inc in ((slice(0, 3), i_g, s_g, g.gyro_bias ** 2, s_th),
                                         (slice(3, 6), i_a, s_a, g.accel_bias ** 2, s_dv)):
        z = -integral / TW
        r = N_WIN * s_inc ** 2 / TW ** 2 + sig ** 2
        np.testing.assert_allclose(nav.bias_estimate[sl], p0 / (p0 + r) * z, rtol=1e-12)
        np.testing.assert_allclose(nav.bias_variance[sl], p0 * r / (p0 + r), rtol=1e-12)


def test_altimeter_vertical_velocity_is_minus_the_climb_rate():
    # NED: v_D = -dh/dt.  Fixes at 1 s (H0) and 2 s (H0 + 10 m): after the second fix the
    # vertical velocity is -(10 m / 1 s) = -10 m/s exactly (it is set at the fix, and the fix is
    # applied after the step ending at 2 s), and the height is the fix's.
    nav = _navigator(calibration="none")
    n = 400
    for i in range(1, n + 1):
        nav.add_imu(i * DT_NS, [0.0, 0.0, 0.0, 0.0, 0.0, -9.81 * DT_NS * 1e-9])
    nav.add_altitude(1_000_000_000, H0)
    nav.add_altitude(2_000_000_000, H0 + 10.0)
    sol = nav.advance(n * DT_NS)
    assert nav.counters["altitude_fixes"] == 2
    assert nav.nav[sd.VD] == -10.0
    assert nav.nav[sd.H] == H0 + 10.0
    assert sol.t_ns[-1] == 2_000_000_000
    assert sol.vel_ned[-1, 2] == -10.0


# hist_t of late_window_ok: the state's time before the history, then the end of each increment
# integrated since (ns); the state is now at the last.  A late window can be applied exactly only if
# (a) its start is in the history (its classical integral can still be summed), and (b) the increment
# whose end reaches its end is the last one integrated, or not integrated yet: the estimate it gives
# applies from the increment after that one (eq. 13), so one already integrated after it would have
# been corrected with the old estimate.  Only RUNNING has no re-integration to redo.
HIST = np.array([0, 10, 20, 30], np.int64)


@pytest.mark.parametrize("hist_t, t0, t1, ok, why", [
    (HIST, 0, 25, True, "starts at the history's start; reached by the last increment (20, 30]"),
    (HIST, 5, 25, True, "starts inside the first increment (its overlap counts pro rata)"),
    (HIST, -1, 25, False, "starts before the history"),
    (HIST, 0, 21, True, "ends 1 ns into the last increment"),
    (HIST, 0, 30, True, "ends where the last increment ends"),
    (HIST, 0, 20, False, "ends where the second last ends: the last was integrated uncorrected"),
    (HIST, 0, 15, False, "reached by the second last increment"),
    (HIST, 20, 45, True, "not reached yet"),
    (HIST[:2], 0, 5, True, "one increment integrated, and it reaches the end"),
    (HIST[:1], 0, 5, False, "no increment in the history"),
])
def test_a_late_window_is_taken_only_while_the_history_can_apply_it_exactly(hist_t, t0, t1, ok, why):
    assert kn.late_window_ok(kn.RUNNING, t0, t1, hist_t) == ok, why  # ==: as Python (mutation.sh) it is a numpy bool
    for mode in ("none", "window", "both", "ekf"):  # re-integrating a window already passed is not possible
        assert not kn.late_window_ok(kn.CAL_MODES[mode], t0, t1, hist_t), mode


@pytest.mark.parametrize("calibrate", ["gyro", "accel"])
@pytest.mark.parametrize("mode", ["running", "window"])
def test_only_the_sensors_calibrated_count_and_learn(mode, calibrate):
    # One window valid for both sensors, calibrate = one of them: the other's estimate stays at 0 and
    # its variance at the datasheet's bias^2 (its window is not applied, nor counted applied or null).
    g = grade("aviation")
    nav = _navigator(calibration=mode, calibrate=calibrate)
    for i in range(1, N_WIN + 1):
        nav.add_imu(i * DT_NS, np.zeros(6))
    nav.add_cold_atom("gyro", 0, N_WIN * DT_NS, [g.gyro_bias * TW] * 3, [g.gyro_bias] * 3, True)
    nav.add_cold_atom("accel", 0, N_WIN * DT_NS, [g.accel_bias * TW] * 3, [g.accel_bias] * 3, True)
    nav.advance(N_WIN * DT_NS)
    on, off = (slice(0, 3), slice(3, 6)) if calibrate == "gyro" else (slice(3, 6), slice(0, 3))
    other = "accel" if calibrate == "gyro" else "gyro"
    c = nav.counters
    assert (c[f"windows_applied_{calibrate}"], c[f"windows_applied_{other}"], c[f"windows_null_{other}"]) == (1, 0, 0)
    assert np.all(nav.bias_estimate[on] < 0.0)  # z = -I / T_w: towards the window's sample
    np.testing.assert_array_equal(nav.bias_estimate[off], 0.0)
    np.testing.assert_array_equal(nav.bias_variance[off], nav.bias_variance[off][0])
    assert nav.bias_variance[off][0] == (g.accel_bias if calibrate == "gyro" else g.gyro_bias) ** 2


def test_a_window_that_cuts_increments_takes_their_overlap_pro_rata():
    # Window [5 ms - 1 ns, 252.5 ms]: 1 ns of increment 1 (0, 5] ms, increments 2..50 whole, half of
    # increment 51 (250, 255] ms.  Increment 1 and 51 carry rows a and b, the others zero; one
    # increment is sent twice (a repeat of the same time tag: it does not advance the time and is
    # skipped, by the integral too).  Hand calculation, running filter (eqs. 12-13, as the first test):
    #   classical = a / 5e6 + b / 2;  its noise variance = s^2 (1/5e6^2 + 49 + 1/4)
    #   z = (classical - I) / T_w;  R = variance / T_w^2 + sigma^2;  b_est = P0 / (P0 + R) z
    # a is large enough that its 1 ns share moves the estimate by over 1e-6 of itself, and sigma is
    # small beside the increments' noise, so their weights (w^2, not w) decide R.
    g = grade("aviation")
    nav = _navigator(calibration="running", calibrate="both")
    s_th, s_dv = increment_sigma(g, "density", DT_NS * 1e-9)
    a = np.array([1.0, -2.0, 3.0, 4.0, -5.0, 6.0]) * 1e-3
    b = np.array([2.0, 1.0, -1.0, 3.0, 2.0, -2.0]) * 1e-6
    for i in range(1, 61):
        row = a if i == 1 else b if i == 51 else np.zeros(6)
        nav.add_imu(i * DT_NS, row)
        if i == 20:
            nav.add_imu(i * DT_NS, np.full(6, 1.0))  # the repeat: not integrated, not in the window
    t0, t1 = DT_NS - 1, 50 * DT_NS + DT_NS // 2
    tw = (t1 - t0) * 1e-9
    i_g, i_a = np.array([1.0, 2.0, -1.0]) * 1e-9, np.array([-2.0, 1.0, 1.0]) * 1e-7
    s_g, s_a = 1e-3 * s_th / tw, 1e-3 * s_dv / tw
    nav.add_cold_atom("gyro", t0, t1, i_g, [s_g] * 3, True)
    nav.add_cold_atom("accel", t0, t1, i_a, [s_a] * 3, True)
    nav.advance(60 * DT_NS)
    assert nav.counters["windows_applied_gyro"] == nav.counters["windows_applied_accel"] == 1
    classical = a / 5e6 + b / 2
    weights = 1.0 / 5e6 ** 2 + 49 + 0.25
    for sl, integral, sig, p0, s_inc in ((slice(0, 3), i_g, s_g, g.gyro_bias ** 2, s_th),
                                         (slice(3, 6), i_a, s_a, g.accel_bias ** 2, s_dv)):
        z = (classical[sl] - integral) / tw
        r = weights * s_inc ** 2 / tw ** 2 + sig ** 2
        np.testing.assert_allclose(nav.bias_estimate[sl], p0 / (p0 + r) * z, rtol=1e-9)
        np.testing.assert_allclose(nav.bias_variance[sl], p0 * r / (p0 + r), rtol=1e-9)


def test_a_certain_estimate_is_not_moved_by_a_later_window():
    # Noise-free increments and cold-atom windows (sigma 0): the first window's variance R is 0, so its
    # gain is 1 (P0 / (P0 + 0)) and the estimate becomes its sample z1 with variance 0.  The second
    # window's update is 0 / 0; a certain estimate keeps its value (gain 0), whatever z2 says.
    nav = _navigator(calibration="running", calibrate="both")
    nav.calp[kn.P_VAR_INC:kn.P_VAR_INC + 6] = 0.0  # an IMU without noise
    for i in range(1, 2 * N_WIN + 1):
        nav.add_imu(i * DT_NS, np.zeros(6))
    z1, z2 = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0]) * 1e-6, np.array([-3.0, 1.0, 2.0, 7.0, -1.0, 0.5]) * 1e-6
    for w, z in ((0, z1), (1, z2)):
        t0, t1 = w * N_WIN * DT_NS, (w + 1) * N_WIN * DT_NS
        nav.add_cold_atom("gyro", t0, t1, -z[:3] * TW, [0.0] * 3, True)
        nav.add_cold_atom("accel", t0, t1, -z[3:] * TW, [0.0] * 3, True)
    nav.advance(N_WIN * DT_NS)
    np.testing.assert_allclose(nav.bias_estimate, z1, rtol=1e-12)
    np.testing.assert_array_equal(nav.bias_variance, 0.0)
    nav.advance(2 * N_WIN * DT_NS)
    assert nav.counters["windows_applied_gyro"] == 2
    np.testing.assert_allclose(nav.bias_estimate, z1, rtol=1e-12)
    np.testing.assert_array_equal(nav.bias_variance, 0.0)


@pytest.mark.parametrize("mode", ["none", "running"])
def test_an_increment_that_does_not_advance_the_time_is_not_integrated(mode):
    # An increment whose end is not after the state's time (a repeated or earlier time tag) covers no
    # time: the kernel skips it, so the stream navigates as the same stream without it, to the last bit.
    # Outside windows here (the window paths have tests of their own above and in test_kernel_windows).
    rng = np.random.default_rng(4)
    t = np.arange(1, 401, dtype=np.int64) * DT_NS
    rows = np.tile([0.0, 0.0, 1e-6, 0.0, 0.0, -9.81 * DT_NS * 1e-9], (400, 1)) + rng.normal(0.0, 1e-7, (400, 6))
    bad = np.array([100, 101, 250])
    t_bad = t.copy()
    t_bad[[100, 101]] = t[99]       # two repeats of the time tag before them
    t_bad[250] = t[240]             # one from the past
    rows_bad = rows.copy()
    rows_bad[bad] = 1.0             # would be seen at once if integrated
    keep = np.ones(400, bool)
    keep[bad] = False
    sols = []
    for tt, rr in ((t_bad, rows_bad), (t[keep], rows[keep])):
        nav = _navigator(calibration=mode, output_rate_hz=50.0)
        for ti, ri in zip(tt, rr):
            nav.add_imu(int(ti), ri)
        sols.append((nav.advance(int(t[-1])), nav.nav.copy()))
    np.testing.assert_array_equal(sols[0][0].t_ns, sols[1][0].t_ns)
    np.testing.assert_array_equal(sols[0][0].rows, sols[1][0].rows)
    np.testing.assert_array_equal(sols[0][1], sols[1][1])


@pytest.mark.parametrize("calibrate", ["gyro", "accel"])
def test_the_running_correction_applies_to_the_calibrated_sensor_alone(calibrate):
    # RUNNING, one window (zero increments, cold-atom integrals I): the estimate b = P0 / (P0 + R) z of
    # the first test on the calibrated sensor's axes, 0 on the other's.  Every increment after the window
    # is corrected by b dt on those axes (eq. 13) and left raw on the others: the state ends where
    # hil.strapdown's step, called here on the increments so corrected, ends.
    g = grade("aviation")
    s_th, s_dv = increment_sigma(g, "density", DT_NS * 1e-9)
    nav = _navigator(calibration="running", calibrate=calibrate)
    rows = np.zeros((3 * N_WIN, 6))
    rows[N_WIN:] = [1e-7, -2e-7, 3e-7, 1e-4, -1e-4, -9.81 * DT_NS * 1e-9]
    for i, row in enumerate(rows):
        nav.add_imu((i + 1) * DT_NS, row)
    i_g, i_a = np.array([2.0, -1.0, 0.5]) * g.gyro_bias * TW, np.array([-1.5, 1.0, 3.0]) * g.accel_bias * TW
    s_g, s_a = g.gyro_bias, g.accel_bias
    nav.add_cold_atom("gyro", 0, N_WIN * DT_NS, i_g, [s_g] * 3, True)
    nav.add_cold_atom("accel", 0, N_WIN * DT_NS, i_a, [s_a] * 3, True)
    nav.advance(3 * N_WIN * DT_NS)
    b = np.zeros(6)
    sl, integral, sig, p0, s_inc = ((slice(0, 3), i_g, s_g, g.gyro_bias ** 2, s_th) if calibrate == "gyro"
                                    else (slice(3, 6), i_a, s_a, g.accel_bias ** 2, s_dv))
    r = N_WIN * s_inc ** 2 / TW ** 2 + sig ** 2
    b[sl] = p0 / (p0 + r) * (-integral / TW)
    np.testing.assert_allclose(nav.bias_estimate, b, rtol=1e-12, atol=0)
    corrected = rows.copy()
    corrected[N_WIN:] -= b * DT_NS * 1e-9
    np.testing.assert_allclose(nav.nav[[sd.LAT, sd.LON, sd.H, sd.VN, sd.VE, sd.VD]], _strapdown_end(corrected),
                               rtol=1e-13, atol=1e-12)


@pytest.mark.parametrize("valid", [True, False])
@pytest.mark.parametrize("mode", ["window", "both"])
def test_a_window_inside_one_increment_is_reintegrated_onto_the_cold_atom_integral(mode, valid):
    # A 2 ms window [1, 3] ms inside the first increment (0, 5] ms (a cold-atom sensor faster than the
    # IMU), WINDOW modes.  The window's classical part is 2/5 of the increment (pro rata), so its sample is
    # z = (0.4 row - I) / T (T = 2 ms), and the increment is integrated with z T removed on the window's
    # part: row - (0.4 row - I) on every axis (the 3 ms outside get the running correction in force, 0
    # before any window), so the window's integral is the cold-atom one.  The state ends where
    # hil.strapdown's step, called here on that increment, ends.  A null window (invalid) is counted once
    # and changes nothing: the increment is integrated raw.
    nav = _navigator(calibration=mode, calibrate="both")
    row = np.array([1e-6, -2e-6, 3e-6, 1e-3, -2e-3, -9.81 * DT_NS * 1e-9])
    nav.add_imu(DT_NS, row)
    t0, t1 = 1_000_000, 3_000_000
    i_cold = np.array([1.0, 2.0, -1.0, 3.0, -1.0, 2.0]) * 1e-7
    nav.add_cold_atom("gyro", t0, t1, i_cold[:3], [1e-7] * 3, valid)
    nav.add_cold_atom("accel", t0, t1, i_cold[3:], [1e-5] * 3, valid)
    nav.advance(DT_NS)
    c = nav.counters
    assert (c["windows_applied_gyro"], c["windows_applied_accel"], c["windows_null_gyro"], c["windows_null_accel"]) \
        == ((1, 1, 0, 0) if valid else (0, 0, 1, 1))
    step = row - (0.4 * row - i_cold) if valid else row
    np.testing.assert_allclose(nav.nav[[sd.LAT, sd.LON, sd.H, sd.VN, sd.VE, sd.VD]], _strapdown_end([step]),
                               rtol=1e-14, atol=1e-13)


@pytest.mark.parametrize("mode", ["running", "both", "ekf"])
def test_windows_that_start_inside_the_increment_closing_the_one_before_take_their_share(mode):
    # Four windows with no dead time between them, edges off the 5 ms grid, in the third increment
    # (10, 15] ms: A = [11, 12.5] ms inside it, B = [12.5, 14] ms starting where A ends, B2 = [14, 15] ms
    # ending with it, C = [15, 25] ms on the grid, ending with the fifth increment.  Each window's classical
    # integral takes every increment's overlap pro rata: A = B = 0.3 r3, B2 = 0.2 r3, C = r4 + r5, so each
    # sample is z = (classical - I) / T and the bias filter's four updates follow by hand (eqs. 12-13; ekf:
    # the same biases, its own filter, so only the counts are asserted).  B2 is complete at the third increment's end,
    # so RUNNING applies its update to the fourth increment on.  Streamed one increment a block, B, B2 and C
    # come after the state has passed the start of B and B2, with a history of that one increment (the
    # earlier ones dropped at A's end): the batch result to the last bit, none missed.
    rng = np.random.default_rng(3)
    rows = rng.normal(size=(5, 6)) * np.array([1e-6] * 3 + [1e-3] * 3)
    edges = [(11_000_000, 12_500_000), (12_500_000, 14_000_000), (14_000_000, 15_000_000), (15_000_000, 25_000_000)]
    shares = np.array([[0, 0, 0.3, 0, 0], [0, 0, 0.3, 0, 0], [0, 0, 0.2, 0, 0], [0, 0, 0, 1, 1]])
    i_cold = rng.normal(size=(4, 6)) * np.array([1e-9] * 3 + [1e-6] * 3)
    sig = np.array([1e-7] * 3 + [1e-5] * 3)

    def window(nav, q):
        nav.add_cold_atom("gyro", *edges[q], i_cold[q, :3], sig[:3], True)
        nav.add_cold_atom("accel", *edges[q], i_cold[q, 3:], sig[3:], True)

    batch = _navigator(calibration=mode, calibrate="both")
    prior = batch.cal.copy()
    for i in range(5):
        batch.add_imu((i + 1) * DT_NS, rows[i])
    for q in range(4):
        window(batch, q)
    batch.advance(5 * DT_NS)
    stream = _navigator(calibration=mode, calibrate="both")
    window(stream, 0)
    for i in range(5):
        stream.add_imu((i + 1) * DT_NS, rows[i])
        stream.advance((i + 1) * DT_NS)
        if i == 2:  # A applied at 15 ms; B and B2 started before the state's time
            hist_t, hist = stream.history()
            assert list(hist_t) == [10_000_000, 15_000_000] and np.array_equal(hist, rows[2:3])
            assert all(stream.accepts_window(*edges[q]) for q in (1, 2, 3))
            for q in (1, 2, 3):
                window(stream, q)
    assert np.array_equal(stream.nav, batch.nav) and np.array_equal(stream.cal, batch.cal)
    c = batch.counters
    assert c == stream.counters
    assert c["windows_missed"] == 0 and c["windows_applied_gyro"] == c["windows_applied_accel"] == 4
    if mode == "ekf":
        return
    x, p, t_last = prior[kn.BIAS:kn.BIAS + 6].copy(), prior[kn.PVAR:kn.PVAR + 6].copy(), prior[kn.T_LAST]
    var_inc, q_walk = batch.calp[kn.P_VAR_INC:kn.P_VAR_INC + 6], batch.calp[kn.P_Q:kn.P_Q + 6]
    for (t0, t1), w, i in zip(edges, shares, i_cold):
        tw = (t1 - t0) * 1e-9
        z = (w @ rows - i) / tw
        p = p + q_walk * (t1 * 1e-9 - t_last)
        gain = p / (p + (w ** 2).sum() * var_inc / tw ** 2 + sig ** 2)
        x, p, t_last = x + gain * (z - x), (1 - gain) * p, t1 * 1e-9
    np.testing.assert_allclose(batch.bias_estimate, x, rtol=1e-12, atol=0)
    np.testing.assert_allclose(batch.bias_variance, p, rtol=1e-12)


@pytest.mark.parametrize("mode", ["running", "both"])
def test_windows_that_start_inside_an_applied_window_are_counted_missed(mode):
    # Windows may not overlap (a cold-atom sensor has one measurement window at a time), so a window whose
    # start the integration has passed, other than inside the increment that closed the window before, can
    # no longer be applied: A = [0, 25] ms is applied; B1 = [10, 30] ms and B2 = [12, 28] ms start inside
    # A, more than an increment before its end, and are counted missed, each once; C = [40, 50] ms, after
    # them, is applied as usual.
    nav = _navigator(calibration=mode, calibrate="both")
    for i in range(1, 13):
        nav.add_imu(i * DT_NS, np.zeros(6))
    for t0, t1 in ((0, 25), (10, 30), (12, 28), (40, 50)):
        nav.add_cold_atom("gyro", t0 * 1_000_000, t1 * 1_000_000, [0.0] * 3, [1e-7] * 3, True)
        nav.add_cold_atom("accel", t0 * 1_000_000, t1 * 1_000_000, [0.0] * 3, [1e-5] * 3, True)
    nav.advance(12 * DT_NS)
    c = nav.counters
    assert c["windows_missed"] == 2 and c["windows_applied_gyro"] == c["windows_applied_accel"] == 2
    assert nav.pending_window_ends() == []
