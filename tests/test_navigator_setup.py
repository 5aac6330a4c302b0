"""The navigator's set-up and book-keeping against values computed here from their definitions.

What the streaming and batch tests (``tests/test_navigator.py``) cannot see, because both paths
share it: the solution epochs of the output rate, the running bias filter's numbers (its prior,
the noise it expects in a window, its process noise over the time since its last update), the
filter handed the true errors (``know_errors``), the residual variances the service reports, and
the two ways of giving ``run`` its cold-atom windows.  Expected values come from the module's
documented rules and Wright et al. (2022) eqs. 12-13, computed here with the datasheet
(:mod:`hil.imu_model`), not read from the navigator.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hil import cold_atom, estimator as est
from hil.imu_model import grade, increment_sigma
from hil.navigator import InitialState, Navigator, NavigatorConfig, Solutions, set_window_row

T0_NS = 2_000_000_000
"""The navigator's start time (ns): not zero, so a rule that mixes up ns and s, or ignores the
start, shows."""
DT_NS = 5_000_000


def _start(short_flight) -> InitialState:
    i = short_flight.initial
    return InitialState(T0_NS, i.lat, i.lon, i.h, i.vel_ned, i.euler)


def _imu(short_flight, seconds: float):
    """The flight's true increments from T0_NS on: end times (ns) and rows (rad, m/s)."""
    n = int(round(seconds * 1e9 / DT_NS))
    return T0_NS + short_flight.imu_t[:n] - short_flight.imu_t[0] + DT_NS, short_flight.imu_truth[:n].copy()


@pytest.mark.parametrize("offset_ns", [0, 2_500_000, 12_500_000])
@pytest.mark.parametrize("rate_hz", [1.0, 10.0, 50.0])
def test_solutions_fall_on_every_multiple_of_the_output_period(short_flight, rate_hz, offset_ns):
    """A solution row is written at each increment whose interval crosses a multiple of the output
    period (hil.kernel), at that increment's end: for each multiple M after the start, the first
    increment end >= M.  With 5 ms increments from 2 s on, exactly at 2 s + k / rate; from 2.0025 s
    or 2.0125 s on (not a multiple: the epochs are multiples of the period, not of it after the start),
    2.5 ms after each multiple."""
    i = short_flight.initial
    start = InitialState(T0_NS + offset_ns, i.lat, i.lon, i.h, i.vel_ned, i.euler)
    imu_t, imu = _imu(short_flight, 3.0)
    ends = imu_t + offset_ns
    sol = Navigator(NavigatorConfig(calibration="none", output_rate_hz=rate_hz), start).run(ends, imu)
    period = int(round(1e9 / rate_hz))
    multiples = np.arange((T0_NS + offset_ns) // period + 1, ends[-1] // period + 1) * period
    expect = ends[np.searchsorted(ends, multiples, side="left")]
    assert len(expect) >= int(2.9 * rate_hz)
    np.testing.assert_array_equal(sol.t_ns, expect)
    assert sol.t_ns.dtype == np.int64  # ns time tags, exact at any time (a float64 is not past 2^53 ns)
    if offset_ns:
        np.testing.assert_array_equal(expect - multiples, 2_500_000)


def test_solution_epochs_stay_on_the_multiples_when_the_increments_jitter(short_flight):
    """The same rule with increment ends jittered by up to 2 ms (a real IMU's time tags): each row at the
    first end >= each multiple M, so the next epoch is the next multiple, never a period after the
    row's own (jittered) time, which would drift off the multiples."""
    imu_t, imu = _imu(short_flight, 3.0)
    ends = imu_t + np.random.default_rng(3).integers(-2_000_000, 2_000_001, len(imu_t))
    assert np.all(np.diff(ends) > 0)
    period = 100_000_000
    sol = Navigator(NavigatorConfig(calibration="none", output_rate_hz=10.0), _start(short_flight)).run(ends, imu)
    multiples = np.arange(T0_NS // period + 1, ends[-1] // period + 1) * period
    expect = ends[np.searchsorted(ends, multiples, side="left")]
    assert len(expect) >= 29 and np.any(expect % period != 0)
    np.testing.assert_array_equal(sol.t_ns, expect)


@pytest.mark.parametrize("mechanisation", ["quaternion", "euler"])
def test_the_navigator_integrates_with_the_mechanisation_configured(short_flight, mechanisation):
    """With no calibration and no fixes, the navigator's last row is the state hil.strapdown's step of
    the configured mechanisation reaches over the same increments, called here one by one; the other
    mechanisation ends elsewhere (so the comparison can tell them apart)."""
    from hil import strapdown as sd
    imu_t, imu = _imu(short_flight, 5.0)
    i = short_flight.initial
    ends = {}
    for name in ("quaternion", "euler"):
        nav = sd.initial_state(i.lat, i.lon, i.h, np.asarray(i.vel_ned, float), *i.euler)
        for row in imu:
            sd.step(sd.MECHANISATIONS[name], nav, row[:3].copy(), row[3:].copy(), DT_NS * 1e-9)
        ends[name] = nav[[sd.LAT, sd.LON, sd.H]]
    sol = Navigator(NavigatorConfig(calibration="none", mechanisation=mechanisation), _start(short_flight)).run(imu_t, imu)
    np.testing.assert_array_equal(sol.rows[-1, :3], ends[mechanisation])
    other = "euler" if mechanisation == "quaternion" else "quaternion"
    assert not np.array_equal(ends[other], ends[mechanisation])


def _window(imu_t, imu, i0: int, i1: int, bias):
    """A window over increments i0..i1-1 (ends on increment boundaries), with the cold-atom integral
    of a perfect sensor: the increments' sum less ``bias`` x T (rad or m/s); returns t0, t1, integral."""
    t0, t1 = int(imu_t[i0] - DT_NS), int(imu_t[i1 - 1])
    integral = imu[i0:i1].sum(axis=0) - np.asarray(bias) * (t1 - t0) * 1e-9
    return t0, t1, integral


@pytest.mark.parametrize("windows", [((100, 300), (400, 700)), ((100, 150), (200, 300))],
                         ids=["2s-apart", "0.75s-apart"])
@pytest.mark.parametrize("walk", [0.0, 1e-6])
def test_the_running_filter_after_two_windows_is_the_scalar_kalman_update(short_flight, walk, windows):
    """RUNNING mode, two windows: each axis's estimate and variance are the scalar Kalman filter of
    hil.kernel written out here: prior variance = the datasheet bias^2 (grade ``aviation``); a window
    of n increments gives z = (sum - cold-atom integral) / T with variance n s^2 / T^2 + sigma^2
    (s: one increment's noise, increment_sigma; sigma: the cold-atom 1-sigma); before each update the
    variance grows by walk^2 x (the window's end - the last update), the first counted from the start
    (windows ending 0.75 s apart too: the growth is walk^2 x the time, under a second as over it).
    The estimate corrects every increment after its window's end by estimate x dt (eq. 13): the
    navigator ends where hil.strapdown's step, called here on the increments so corrected, ends."""
    from hil import strapdown as sd
    g = grade("aviation")
    conf = NavigatorConfig(calibration="running", gyro_bias_walk=walk, accel_bias_walk=2 * walk)
    nav = Navigator(conf, _start(short_flight))
    imu_t, imu = _imu(short_flight, 4.0)
    s_th, s_dv = increment_sigma(g, "density", DT_NS * 1e-9)
    var_inc = np.array([s_th ** 2] * 3 + [s_dv ** 2] * 3)
    q = np.array([walk ** 2] * 3 + [(2 * walk) ** 2] * 3)
    sigma = np.array([3e-7] * 3 + [2e-5] * 3)
    bias = np.array([1e-6, -2e-6, 3e-6, 1e-3, -2e-3, 5e-4])
    x, p, t_last = np.zeros(6), np.array([g.gyro_bias ** 2] * 3 + [g.accel_bias ** 2] * 3), T0_NS * 1e-9
    corrected = imu.copy()
    for i0, i1 in windows:
        t0, t1, integral = _window(imu_t, imu, i0, i1, bias)
        nav.add_cold_atom("gyro", t0, t1, integral[:3], sigma[:3], True)
        nav.add_cold_atom("accel", t0, t1, integral[3:], sigma[3:], True)
        tw = (t1 - t0) * 1e-9
        # the classical integral over the window, corrected by nothing (the estimate changes only at a
        # window's end, and RUNNING's correction applies to the increments after it): z = the bias
        z = (imu[i0:i1].sum(axis=0) - integral) / tw
        r = (i1 - i0) * var_inc / tw ** 2 + sigma ** 2
        p = p + q * (t1 * 1e-9 - t_last)
        k = p / (p + r)
        x, p, t_last = x + k * (z - x), (1 - k) * p, t1 * 1e-9
        corrected[i1:] = imu[i1:] - x * (DT_NS * 1e-9)  # from the increment after the window's end
    for t, row in zip(imu_t, imu):
        nav.add_imu(t, row)
    sol = nav.advance(int(imu_t[-1]))
    assert nav.counters["windows_applied_gyro"] == nav.counters["windows_applied_accel"] == 2
    np.testing.assert_allclose(nav.bias_estimate, x, rtol=1e-9, atol=0)
    # the solutions carry the estimate in force: after the last window, the last
    np.testing.assert_array_equal(np.hstack([sol.gyro_bias[-1], sol.accel_bias[-1]]), nav.bias_estimate)
    np.testing.assert_allclose(nav.bias_variance, p, rtol=1e-9, atol=0)
    i = short_flight.initial
    expect = sd.initial_state(i.lat, i.lon, i.h, np.asarray(i.vel_ned, float), *i.euler)
    for row in corrected:
        sd.step(sd.MECHANISATIONS["quaternion"], expect, row[:3].copy(), row[3:].copy(), DT_NS * 1e-9)
    got = nav.nav[[sd.LAT, sd.LON, sd.H, sd.VN, sd.VE, sd.VD]]
    # to 1e-12 of the state: the bias a window finds (up to 3e-6 rad/s, 2e-3 m/s^2) moves the velocity by
    # millimetres per second within a second, 1e6 times that
    np.testing.assert_allclose(got, expect[[sd.LAT, sd.LON, sd.H, sd.VN, sd.VE, sd.VD]], rtol=1e-12, atol=1e-9)
    # a minimum-variance estimate shrinks the windows' samples (the true bias) towards the prior's 0
    assert np.all((nav.bias_estimate / bias > 0) & (nav.bias_estimate / bias < 1))


def test_the_ekf_after_two_windows_is_hil_estimators_predict_and_update(short_flight):
    """EKF mode, a window with only the gyro valid, then one with only the accelerometer valid,
    0.75 s apart: the filter is hil.estimator's predict (the biases' random walk over the window's
    end less the last update, the first counted from the start) then update (the window's raw
    classical integral c, the cold-atom integral y, variance = n s^2 + (sigma T)^2 a row: the
    increments' noise over the window plus the cold-atom 1-sigma turned into an integral), called here
    on the navigator's prior, on the valid sensor's rows only.  The estimates and variances the
    navigator reports for the biases are the filter's.  The walks double the prior variance every
    second and sigma T is twice the increments' noise, so a mistake in either shows."""
    from hil import kernel as kn
    g = grade("aviation")
    conf = NavigatorConfig(calibration="ekf", misalignment_sigma_deg=0.02, gyro_bias_walk=g.gyro_bias,
                           accel_bias_walk=g.accel_bias)
    nav = Navigator(conf, _start(short_flight))
    ekf = nav.cal[kn.EKF0:].copy()  # the prior (its set-up: tests/test_estimator.py)
    prior = np.diag(ekf[est.P:est.P + est.NX * est.NX].reshape(est.NX, est.NX))[:6].copy()
    imu_t, imu = _imu(short_flight, 2.0)
    s_th, s_dv = increment_sigma(g, "density", DT_NS * 1e-9)
    var_inc = np.array([s_th ** 2] * 3 + [s_dv ** 2] * 3)
    q = np.array([g.gyro_bias ** 2] * 3 + [g.accel_bias ** 2] * 3)
    bias = np.array([1e-6, -2e-6, 3e-6, 1e-3, -2e-3, 5e-4])
    rows: dict = {}
    t_last = T0_NS * 1e-9
    for (i0, i1), valid in (((100, 150), "gyro"), ((200, 300), "accel")):
        t0, t1, integral = _window(imu_t, imu, i0, i1, bias)
        tw = (t1 - t0) * 1e-9
        n_var = (i1 - i0) * var_inc
        sigma = 2.0 * np.sqrt(n_var) / tw
        for name, sl in (("gyro", slice(0, 3)), ("accel", slice(3, 6))):
            set_window_row(rows, name, t0, t1, integral[sl], sigma[sl], name == valid)
        use = np.array([valid == "gyro"] * 3 + [valid == "accel"] * 3, float)
        est.predict(ekf, q, t1 * 1e-9 - t_last)
        est.update(ekf, imu[i0:i1].sum(axis=0), np.where(use > 0, integral, 0.0), n_var + (sigma * tw) ** 2, tw, use)
        t_last = t1 * 1e-9
    nav.run(imu_t, imu, rows)
    c = nav.counters
    assert (c["windows_applied_gyro"], c["windows_null_gyro"], c["windows_applied_accel"], c["windows_null_accel"]) == \
        (1, 1, 1, 1)
    x, p = ekf[est.X:est.X + est.NX], ekf[est.P:est.P + est.NX * est.NX].reshape(est.NX, est.NX)
    scale = np.sqrt(np.diag(p))
    np.testing.assert_allclose(nav.estimator_state / scale, x / scale, rtol=0, atol=1e-9)
    np.testing.assert_allclose(nav.estimator_covariance / np.outer(scale, scale), p / np.outer(scale, scale),
                               rtol=0, atol=1e-9)
    np.testing.assert_allclose(nav.bias_estimate, x[:6], rtol=1e-9, atol=0)
    np.testing.assert_allclose(nav.bias_variance, np.diag(p)[:6], rtol=1e-9, atol=0)
    # each window taught its sensor's biases something: below the prior grown by the walk alone
    assert np.all(np.diag(p)[:6] < prior + q * (t_last - T0_NS * 1e-9))


def test_a_null_window_is_counted_and_changes_nothing(short_flight):
    """A window flagged invalid (null) for one sensor is counted null for it and leaves its estimate
    at the prior (0, datasheet bias^2), whatever its integral says; the other sensor is applied."""
    g = grade("aviation")
    nav = Navigator(NavigatorConfig(calibration="running"), _start(short_flight))
    imu_t, imu = _imu(short_flight, 2.0)
    t0, t1, integral = _window(imu_t, imu, 100, 300, [1e-5] * 3 + [1e-2] * 3)
    nav.add_cold_atom("gyro", t0, t1, integral[:3], [3e-7] * 3, False)
    nav.add_cold_atom("accel", t0, t1, integral[3:], [2e-5] * 3, True)
    for t, row in zip(imu_t, imu):
        nav.add_imu(t, row)
    nav.advance(int(imu_t[-1]))
    c = nav.counters
    assert (c["windows_null_gyro"], c["windows_applied_gyro"], c["windows_null_accel"], c["windows_applied_accel"]) == \
        (1, 0, 0, 1)
    np.testing.assert_array_equal(nav.bias_estimate[:3], 0.0)
    np.testing.assert_array_equal(nav.bias_variance[:3], g.gyro_bias ** 2)
    assert np.all((nav.bias_estimate[3:] > 0.0) & (nav.bias_estimate[3:] < 1e-2))  # moved towards its sample


def test_residual_variances_are_the_bias_variances_or_the_filters(short_flight):
    """residual_error_variances: outside the EKF modes, the mean accelerometer and gyro bias variances
    (before any window: the datasheet's bias^2); in the EKF modes, hil.estimator's horizontal error
    variances of the filter's state, which a filter told the true errors (know_errors: zero covariance)
    brings to zero."""
    g = grade("aviation")
    nav = Navigator(NavigatorConfig(calibration="running"), _start(short_flight))
    assert nav.residual_error_variances(0.5) == pytest.approx((g.accel_bias ** 2, g.gyro_bias ** 2), rel=1e-12)
    nav.cal[6:12] = [1.0, 2.0, 3.0, 10.0, 20.0, 60.0]  # the variances kernel.PVAR holds: gyro x3, accel x3
    assert nav.residual_error_variances(0.5) == (30.0, 2.0)
    ekf = Navigator(NavigatorConfig(calibration="ekf", misalignment_sigma_deg=0.02), _start(short_flight))
    expect = est.horizontal_error_variances(ekf.estimator_state, ekf.estimator_covariance, 0.5, (0.0, 0.0, -9.81),
                                            (0.0, 0.0, 0.0))
    assert ekf.residual_error_variances(0.5) == pytest.approx(expect, rel=1e-12)
    assert min(expect) > 0  # the prior leaves an error
    truth = np.linspace(1e-6, 2e-6, est.NX)
    ekf.know_errors(truth)
    assert ekf.residual_error_variances(0.5) == (0.0, 0.0)


def test_know_errors_hands_the_filter_the_truth_with_no_uncertainty(short_flight):
    """know_errors(truth): the filter's state is ``truth`` and its covariance zero; the bias estimate
    and its variances (what the solution rows and the running modes read) mirror it: truth[:6] and 0.
    Outside the EKF modes it is refused with the reason."""
    nav = Navigator(NavigatorConfig(calibration="bound", misalignment_sigma_deg=0.02), _start(short_flight))
    truth = np.arange(1, est.NX + 1) * 1e-6
    nav.know_errors(truth)
    np.testing.assert_array_equal(nav.estimator_state, truth)
    np.testing.assert_array_equal(nav.estimator_covariance, 0.0)
    np.testing.assert_array_equal(nav.bias_estimate, truth[:6])
    np.testing.assert_array_equal(nav.bias_variance, 0.0)
    # the filter alone: the time of its last update (the start, from which the process noise of the next
    # one counts) and the counters stay
    from hil import kernel as kn
    assert nav.cal[kn.T_LAST] == T0_NS * 1e-9 and not any(nav.counters.values())
    with pytest.raises(ValueError) as e:
        Navigator(NavigatorConfig(calibration="running"), _start(short_flight)).know_errors(truth)
    assert str(e.value) == "know_errors needs calibration 'ekf' or 'bound'"


def test_an_ekf_with_a_known_alignment_never_moves_it(short_flight):
    """misalignment_sigma_deg = 0 (known to be aligned) or None outside a scenario (0): the filter's
    prior variance of the misalignment is zero, so no window can move it (a Kalman gain of zero)."""
    imu_t, imu = _imu(short_flight, 4.0)
    for m in (0.0, None):
        nav = Navigator(NavigatorConfig(calibration="ekf", misalignment_sigma_deg=m), _start(short_flight))
        np.testing.assert_array_equal(nav.misalignment_variance, 0.0)
        rows: dict = {}
        for i0, i1 in ((100, 300), (400, 700)):
            t0, t1, integral = _window(imu_t, imu, i0, i1, [1e-6] * 3 + [1e-3] * 3)
            set_window_row(rows, "gyro", t0, t1, integral[:3], [3e-7] * 3, True)
            set_window_row(rows, "accel", t0, t1, integral[3:], [2e-5] * 3, True)
        nav.run(imu_t, imu, rows)
        assert nav.counters["windows_applied_gyro"] == 2
        np.testing.assert_array_equal(nav.misalignment_estimate, 0.0)
        assert np.any(nav.bias_estimate != 0.0)


@pytest.mark.parametrize("mode", ["running", "window", "ekf"])
def test_windows_as_rows_or_as_measurements_navigate_the_same(short_flight, mode):
    """run() takes the cold-atom windows as hil.cold_atom.ColdAtomMeasurements or as rows keyed
    (t0, t1) (set_window_row, in any order); null windows (gyro or accelerometer invalid) and each
    sensor's own sigma included, both give the same solutions and counters.  And no windows, or no
    altimeter fixes, given as None or as empty arrays, navigate the same."""
    rng = np.random.default_rng(3)
    n = 6000
    imu_t, imu = short_flight.imu_t[:n], short_flight.imu_truth[:n]
    cfg = dataclasses.replace(cold_atom.ColdAtomConfig(), gyro_noise=1e-7, accel_noise=2e-6)
    cam = cold_atom.measure(cfg, short_flight.imu_t, short_flight.imu_truth, 30.0, np.eye(3), rng)
    cam.gyro_valid[3] = cam.accel_valid[5] = cam.gyro_valid[8] = cam.accel_valid[8] = False
    rows: dict = {}
    for k in rng.permutation(len(cam.t0)):
        set_window_row(rows, "accel", cam.t0[k], cam.t1[k], cam.accel[k], [cam.accel_sigma] * 3, cam.accel_valid[k])
        set_window_row(rows, "gyro", cam.t0[k], cam.t1[k], cam.gyro[k], [cam.gyro_sigma] * 3, cam.gyro_valid[k])
    conf = NavigatorConfig(calibration=mode, output_rate_hz=10.0, misalignment_sigma_deg=0.02)
    alt = short_flight.alt_t[:300], short_flight.alt_h[:300]
    a_nav, b_nav = Navigator(conf, short_flight.initial), Navigator(conf, short_flight.initial)
    a, b = a_nav.run(imu_t, imu, cam, *alt), b_nav.run(imu_t, imu, rows, *alt)
    np.testing.assert_array_equal(a.t_ns, b.t_ns)
    np.testing.assert_array_equal(a.rows, b.rows)
    assert a_nav.counters == b_nav.counters
    assert a_nav.counters["windows_null_gyro"] == 2 and a_nav.counters["windows_null_accel"] == 2
    plain = [Navigator(conf, short_flight.initial).run(imu_t, imu, c, t, h)
             for c, t, h in ((None, None, None), ({}, np.zeros(0, np.int64), np.zeros(0)))]
    np.testing.assert_array_equal(plain[0].rows, plain[1].rows)
    # from a start after 0 too (the kernel first looks for windows that began before the start)
    later_t, later = _imu(short_flight, 30.0)
    navs = [Navigator(conf, _start(short_flight)) for _ in range(2)]
    sols = [navs[0].run(later_t, later, None), navs[1].run(later_t, later, {})]
    np.testing.assert_array_equal(sols[0].rows, sols[1].rows)
    assert navs[0].counters == navs[1].counters and not any(navs[0].counters.values())
    assert not np.array_equal(plain[0].rows, a.rows)  # the windows and fixes did something


def test_an_empty_advance_and_concat_give_typed_empty_solutions(short_flight):
    """Nothing to integrate gives no rows, typed as rows are (int64 ns, OUT_SIZE floats), so the
    service can concatenate them with real ones."""
    nav = Navigator(NavigatorConfig(), _start(short_flight))
    sol = nav.advance(T0_NS + 10 * DT_NS)
    assert sol.t_ns.dtype == np.int64 and sol.t_ns.shape == (0,) and sol.rows.shape[0] == 0
    none = Solutions.concat([])
    assert none.t_ns.dtype == np.int64 and none.rows.shape == sol.rows.shape


@pytest.mark.parametrize("field, value", [("output_rate_hz", 0.0), ("imu_rate_hz", 0.0), ("output_rate_hz", -1.0),
                                          ("imu_rate_hz", float("nan"))])
def test_a_rate_that_is_not_positive_is_refused_with_the_reason(field, value):
    """Each rate on its own: a zero, negative or NaN output or IMU rate is refused, with the message
    the configuration's reader shows; a rate below 1 Hz is a rate (a slow output, or an IMU read slowly)."""
    with pytest.raises(ValueError) as e:
        NavigatorConfig(**{field: value})
    assert str(e.value) == "navigator.output_rate_hz and imu_rate_hz must be > 0"
    NavigatorConfig(output_rate_hz=0.5, imu_rate_hz=0.5)


def test_an_unknown_name_is_refused_with_the_names_allowed():
    with pytest.raises(ValueError) as e:
        NavigatorConfig(calibration="sometimes")
    assert str(e.value) == ("navigator.calibration must be one of none, running, window, both, ekf, bound; "
                            "got 'sometimes'")


@pytest.mark.parametrize("mode", ["running", "window", "ekf"])
def test_time_tags_far_from_zero_navigate_as_scenario_time(short_flight, mode):
    """Real hardware stamps its samples with an absolute clock (GPS or Unix time: ~2^60 ns), not scenario
    time from 0.  Every rule works on differences of int64 ns time tags, so shifting all of them by
    S = 1.7e18 ns (a Unix time of 2023, in ns; a multiple of the output period, so the solution epochs
    shift with them) changes no solution row and no counter; streamed in blocks, with late windows from
    the history in RUNNING, and windows whose edges cut increments (the pro-rata share of an increment
    inside a window).  A float64 time tag would not do: there its spacing is 256 ns, and the 5 ms
    increments' ends are not multiples of it."""
    shift = 1_700_000_000 * 10 ** 9
    skew = 1_234_567  # the windows off the increments' ends: each edge takes part of an increment
    imu, cam = _sensors_30s(short_flight)
    n = 6000
    conf = NavigatorConfig(calibration=mode, output_rate_hz=50.0, misalignment_sigma_deg=0.02)
    runs = []
    for s in (0, shift):
        i = short_flight.initial
        nav = Navigator(conf, InitialState(i.t_ns + s, i.lat, i.lon, i.h, i.vel_ned, i.euler))
        parts, k = [], 0
        for lo in range(0, n, 250):
            for q in range(lo, lo + 250):
                nav.add_imu(int(short_flight.imu_t[q]) + s, imu[q])
            t_now = int(short_flight.imu_t[lo + 249])
            while k < len(cam.t0) and cam.t1[k] + skew <= t_now:
                t0, t1 = int(cam.t0[k]) + skew + s, int(cam.t1[k]) + skew + s
                nav.add_cold_atom("gyro", t0, t1, cam.gyro[k], [1e-7] * 3, True)
                nav.add_cold_atom("accel", t0, t1, cam.accel[k], [2e-6] * 3, True)
                k += 1
            for t, h in zip(short_flight.alt_t[:300], short_flight.alt_h[:300]):
                if nav.t_ns - s < t <= t_now:
                    nav.add_altitude(int(t) + s, h)
            horizon = t_now  # RUNNING: to just before the next window's end; else: not into it before it is queued
            if k < len(cam.t0):
                horizon = min(t_now, int(cam.t1[k] if nav.late_windows else cam.t0[k]) + skew - nav.late_windows)
            parts.append(nav.advance(horizon + s))
        runs.append((Solutions.concat(parts), nav.counters))
    (a, ca), (b, cb) = runs
    np.testing.assert_array_equal(b.t_ns - shift, a.t_ns)
    np.testing.assert_array_equal(b.rows, a.rows)
    assert ca == cb and ca["windows_applied_gyro"] > 50 and ca["windows_missed"] == 0 and ca["altitude_fixes"] > 250


def _sensors_30s(short_flight):
    """The flight's true increments and a cold-atom sensor's windows over its first 30 s."""
    cfg = dataclasses.replace(cold_atom.ColdAtomConfig(), gyro_noise=1e-7, accel_noise=2e-6)
    cam = cold_atom.measure(cfg, short_flight.imu_t, short_flight.imu_truth, 30.0, np.eye(3), np.random.default_rng(9))
    return short_flight.imu_truth[:6000], cam
