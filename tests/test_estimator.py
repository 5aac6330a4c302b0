"""The ``ekf`` calibration (hil/estimator.py): its measurement model, what it learns, when.

Expected values come from the sensor models (eqs. 3-4 and 14) and from the observability argument
of the module's docstring, never from the filter's own output: the truth is the realisation's drawn
errors, the Jacobian is checked against finite differences of the full model, and the posterior
sigma of an unobservable or confounded angle is computed here from the priors alone.
"""
import dataclasses

import numpy as np
import pytest

from hil import earth, estimator as est, scenario
from hil.study import montecarlo
from hil.cold_atom import observe
from hil.imu_model import ImuErrors, grade, measure
from hil.navigator import Navigator

DURATION_S = 600.0
MISALIGNMENT_DEG = 0.02


@pytest.fixture(scope="module")
def manoeuvre_flight():
    """The first 600 s of the shipped calibration scenario: S-turn (60-300 s), climb and descent (330-480 s)."""
    return montecarlo.Flight(scenario.load("brighton-edinburgh-calibration"), DURATION_S)


@pytest.fixture(scope="module")
def straight_flight():
    """The first 600 s of the paper's straight, level flight."""
    return montecarlo.Flight(scenario.load("brighton-edinburgh"), DURATION_S)


def _noise_free_run(flight, seed=5, calibration="ekf", know=False):
    """An aviation-grade IMU with drawn errors and no noise, a cold-atom sensor misaligned by a draw of
    0.02 deg per axis and no noise; the filter itself expects the datasheet's noise."""
    rng = np.random.default_rng(seed)
    errors = ImuErrors.draw(grade("aviation"), rng)
    cfg = dataclasses.replace(flight.scenario.cold_atom, misalignment_deg=MISALIGNMENT_DEG, gyro_noise=0.0,
                              accel_noise=0.0)
    dcm = cfg.draw_misalignment(rng)
    imu = measure(flight.imu_truth, flight.dt, errors, None)
    cam = observe(cfg, flight.windows(cfg), dcm, None)
    truth = est.state_of_errors(errors.gyro_bias, errors.accel_bias, dcm, errors.gyro_matrix, errors.accel_matrix)
    nav = Navigator(flight.scenario.navigator_config(calibration=calibration,
                                                     misalignment_sigma_deg=MISALIGNMENT_DEG), flight.initial)
    if know:
        nav.know_errors(truth)
    sol = nav.run(flight.imu_t, imu, cam, flight.alt_t, flight.alt_h)
    return nav, sol, truth, cam


def test_the_jacobian_is_the_derivative_of_the_full_model():
    # a state far larger than any datasheet (100 sigma) so that A = (I + M)^-1 is visibly nonlinear
    sigma = est.prior_sigma(5e-8, 3e-4, 3.5e-4, 1e-5, 1e-5, 1e-5, 1e-5)
    x = np.random.default_rng(3).normal(0.0, 100.0 * sigma)
    tw = 0.25
    c = np.array([1e-5, 4e-4, 2e-3, 0.2, 0.1, -2.45])  # a banked turn's window integrals: rad, m/s
    h = np.zeros((6, est.NX))
    est.jacobian(x, c, tw, h)
    fd = np.zeros_like(h)
    up, down = np.zeros(6), np.zeros(6)
    for q in range(est.NX):
        step = 1e-3 * max(abs(x[q]), sigma[q])
        xp, xm = x.copy(), x.copy()
        xp[q] += step
        xm[q] -= step
        est.model(xp, c, tw, up)
        est.model(xm, c, tw, down)
        fd[:, q] = (up - down) / (2 * step)
    scale = np.abs(fd).max(axis=0)
    assert np.all(scale > 0), "every state enters the model"
    np.testing.assert_allclose(h / scale, fd / scale, atol=1e-6)


def test_the_model_at_the_true_errors_predicts_the_cold_atom_sensor(manoeuvre_flight):
    """With no noise, R(delta) (I + M)^-1 (c - b T) of the true errors is the cold-atom integral (eqs. 3-4, 14)."""
    nav, _, truth, cam = _noise_free_run(manoeuvre_flight)
    g = grade("aviation")
    errors = ImuErrors.draw(g, np.random.default_rng(5))
    imu = measure(manoeuvre_flight.imu_truth, manoeuvre_flight.dt, errors, None)
    worst = 0.0
    for k in range(0, len(cam.t0), 97):
        i0, i1 = cam.t0[k] // 5_000_000, cam.t1[k] // 5_000_000  # windows fall on the 200 Hz grid
        c = imu[i0:i1].sum(axis=0)
        y = np.concatenate([cam.gyro[k], cam.accel[k]])
        pred = np.zeros(6)
        est.model(truth, c, (cam.t1[k] - cam.t0[k]) * 1e-9, pred)
        worst = max(worst, np.abs(pred[:3] - y[:3]).max() / 1e-12, np.abs(pred[3:] - y[3:]).max() / 1e-9)
    assert worst < 1.0  # 1e-12 rad and 1e-9 m/s: rounding, against signals of 1e-3 rad and 2.5 m/s


def test_with_the_manoeuvre_the_estimates_converge_to_the_truth_within_their_sigma(manoeuvre_flight):
    nav, _, truth, _ = _noise_free_run(manoeuvre_flight)
    x, sig = nav.estimator_state, np.sqrt(np.diag(nav.estimator_covariance))
    z = (x - truth) / sig
    worst = int(np.argmax(np.abs(z)))
    assert np.all(np.abs(z) < 3.0), f"{est.STATE_NAMES[worst]}: {z[worst]:.2f} sigma off"
    prior = np.radians(MISALIGNMENT_DEG)
    # The S-turn's yaw rate r ~ 0.006 rad/s over ~480 windows of T = 0.25 s against the classical
    # gyro noise over a window (2e-6 rad/s/sqrt(Hz) * sqrt(T) = 1e-6 rad): sigma(roll, pitch) about
    # 1e-6 / (r T sqrt(480)) ~ 3e-5 rad, under 0.15 of the 3.5e-4 rad prior; yaw through the
    # climb's tilted specific force and the bank's y component of the rate, under 0.25 of it.
    assert sig[est.MIS] < 0.15 * prior and sig[est.MIS + 1] < 0.15 * prior
    assert sig[est.MIS + 2] < 0.25 * prior


def test_on_a_straight_level_leg_the_misalignment_is_not_observable(straight_flight):
    nav, _, truth, _ = _noise_free_run(straight_flight)
    sig = np.sqrt(np.diag(nav.estimator_covariance))
    prior = np.radians(MISALIGNMENT_DEG)
    g = grade("aviation")
    # Yaw: g x delta has no yaw term and the Earth rate (~5e-5 rad/s horizontal) times 3.5e-4 rad
    # is 4e-9 rad/s, 1/250 of the classical noise over a window: the sigma stays at its prior.
    assert sig[est.MIS + 2] > 0.95 * prior, "yaw misalignment unobservable on a level leg: sigma stays near its prior"
    # Roll and pitch: the accelerometers see only the sum b_a + M_a[:, z] f_z + g x delta, so the
    # data pin the sum and the split follows the priors: var(g delta) = s_d^2 s_o^2 / (s_d^2 + s_o^2)
    # with s_d = g * prior and s_o^2 = sigma_ba^2 + (g sigma_M)^2, whatever the flight's length.
    gn = 9.80665 * (1 - 3000.0 * 3.1e-7)  # normal gravity at 3 km (Somigliana, height-corrected), m/s^2
    s_d, s_o2 = gn * prior, g.accel_bias ** 2 + (gn * g.accel_nonorthogonality) ** 2
    expected = np.sqrt(s_d ** 2 * s_o2 / (s_d ** 2 + s_o2)) / gn
    for axis in (est.MIS, est.MIS + 1):
        assert sig[axis] == pytest.approx(expected, rel=0.15)


def test_the_bound_told_the_true_errors_navigates_as_an_error_free_imu(manoeuvre_flight):
    """Told the realisation's errors, the navigator inverts eqs. 3-4 exactly: with no noise only the
    mechanisation's numerical drift remains (under a metre over 600 s, as error-free sensors give)."""
    _, sol, _, _ = _noise_free_run(manoeuvre_flight, calibration="bound", know=True)
    truth = manoeuvre_flight.truth_at(sol.t_ns)
    err = earth.horizontal_error(sol.lat, sol.lon, sol.h, truth["lat"], truth["lon"])
    assert err.max() < 1.0


def test_the_calibration_manoeuvre_stays_inside_the_cold_atom_range(manoeuvre_flight):
    cfg = manoeuvre_flight.scenario.cold_atom
    w = manoeuvre_flight.windows(cfg)
    assert np.all(w.peak_gyro <= cfg.gyro_range), "no null window: the manoeuvre is inside the dynamic range"
    assert w.peak_gyro.max() > 0.005, "the S-turn turns at over half the range"


def test_the_bound_is_told_the_errors_the_imu_was_made_with(short_flight):
    """mc.true_state redraws the realisation's errors from fresh copies of its streams.  Against the
    data alone: the mean of (raw - true) / dt over 300 s is b + M mean(v / dt) (eqs. 3-4), to within
    the noise of a mean of 60000 samples.  Tactical grade, per-sample reading (gyro noise 2.9e-5
    rad/s per sample, so 1.2e-7 rad/s on the mean against biases of ~5e-6 rad/s)."""
    from hil.flight import realisation_rngs
    scn = short_flight.scenario
    nav = scn.navigator_config(calibration="bound", imu_grade="tactical")
    case = montecarlo.Case("bound", nav, dataclasses.replace(scn.cold_atom, misalignment_deg=0.1))
    imu = short_flight.measured_imu("tactical", "per-sample", realisation_rngs(3, 7))
    truth = montecarlo.true_state(case, lambda: realisation_rngs(3, 7))
    dt, g = short_flight.dt, grade("tactical")
    n = len(imu)
    for s, (b0, m0, noise) in enumerate(((est.BG, est.MG, g.gyro_noise), (est.BA, est.MA, g.accel_noise))):
        v = short_flight.imu_truth[:, 3 * s:3 * s + 3] / dt
        seen = ((imu[:, 3 * s:3 * s + 3] / dt) - v).mean(axis=0)
        want = truth[b0:b0 + 3] + truth[m0:m0 + 9].reshape(3, 3) @ v.mean(axis=0)
        assert np.all(np.abs(seen - want) < 5 * noise / np.sqrt(n))
        assert np.linalg.norm(want) > 20 * noise / np.sqrt(n), "the errors stand above the noise"
    mis = case.cold_atom.draw_misalignment(realisation_rngs(3, 7)["misalignment"])
    assert tuple(truth[est.MIS:est.MIS + 3]) == (mis[1, 2], mis[2, 0], mis[0, 1])


def test_the_shipped_estimator_study_gives_each_case_its_misalignment_prior_and_a_bound():
    from hil.study import sweep
    sw = sweep.load("estimator-study")
    assert len(sw.cases) == 5 * 5 * 2 * 2 * 2
    for sc in sw.cases:
        nav, cold = sc.case.navigator, sc.scenario.cold_atom
        assert nav.misalignment_sigma_deg == cold.misalignment_deg  # the installation's tolerance
    cal = {sc.case.navigator.calibration for sc in sw.cases}
    assert cal == {"none", "running", "both", "ekf", "bound"}
    # per route (a run's key holds the navigator and sensors, not the flight): one uncalibrated run
    # per reading x grade whatever the cold-atom sensor, and every calibrated case apart
    assert montecarlo.unique_runs([sc.case for sc in sw.cases]) == 4 * 5 * 2 * 2 + 2 * 2


def test_every_case_is_given_as_a_ratio_to_the_bound_with_the_same_other_parameters():
    from hil.study.sweep_report import _add_bound_ratios
    def stat(cal, mis, final, peak):
        return {"params": {"navigator.calibration": cal, "cold_atom.misalignment_deg": mis},
                "final_mean": final, "max_mean": peak}
    stats = [stat("ekf", 0.0, 30.0, 40.0), stat("bound", 0.0, 20.0, 10.0), stat("ekf", 0.1, 90.0, 90.0),
             stat("bound", 0.1, 60.0, 45.0)]
    _add_bound_ratios(stats)
    assert [(s["final_ratio"], s["max_ratio"]) for s in stats] == [(1.5, 4.0), (1.0, 1.0), (1.5, 2.0), (1.0, 1.0)]


def test_a_scenario_with_an_unset_misalignment_prior_round_trips_through_toml():
    import tomllib
    s = scenario.load("brighton-edinburgh-calibration")
    assert s.navigator.misalignment_sigma_deg is None
    assert scenario.parse(tomllib.loads(scenario.dumps(s))) == s
    t = dataclasses.replace(s, navigator=dataclasses.replace(s.navigator, misalignment_sigma_deg=0.05))
    assert scenario.parse(tomllib.loads(scenario.dumps(t))) == t
    assert t.navigator_config().misalignment_sigma_deg == 0.05
    assert s.navigator_config().misalignment_sigma_deg == s.cold_atom.misalignment_deg


@pytest.mark.parametrize("value", [-0.1, "0.1", True])
def test_a_bad_misalignment_prior_is_refused(value):
    with pytest.raises(ValueError, match="misalignment_sigma_deg"):
        dataclasses.replace(scenario.load().navigator, misalignment_sigma_deg=value)


def test_the_reported_accuracy_takes_the_error_left_after_calibration_from_the_joint_covariance():
    """horizontal_error_variances against a Monte Carlo of the errors themselves: true states drawn
    about an estimate with covariance P; the dead time's increments corrected as the navigator does,
    (I + M^)^-1 ((I + M) v + b - b^), the windows' as R(delta^)^-1 R(delta) v (eq. 14, exact
    matrices); the variance of the duty-weighted mean error on body x and y."""
    from hil.rotation import small_angle_dcm
    rng = np.random.default_rng(8)
    sigma = est.prior_sigma(5e-8, 3e-4, 3.5e-4, 1e-5, 1e-5, 1e-5, 1e-5)
    root = rng.normal(size=(est.NX, est.NX)) * sigma[:, None] / np.sqrt(est.NX)
    p = root @ root.T + np.diag((0.3 * sigma) ** 2)  # correlated, as after manoeuvres
    x_hat = rng.normal(0.0, sigma)
    duty, f, w = 0.4, np.array([0.3, -0.2, -9.81]), np.array([1e-3, 2e-4, 6e-3])
    acc_var, gyro_var = est.horizontal_error_variances(x_hat, p, duty, f, w)
    draws = rng.multivariate_normal(x_hat, p, 20000)
    r_hat_inv = np.linalg.inv(small_angle_dcm(*x_hat[est.MIS:est.MIS + 3]))
    errs = {0: [], 1: []}
    for x in draws:
        r = small_angle_dcm(*x[est.MIS:est.MIS + 3])
        for s, (b0, m0, v) in enumerate(((est.BA, est.MA, f), (est.BG, est.MG, w))):
            m_true = np.eye(3) + x[m0:m0 + 9].reshape(3, 3)
            m_hat = np.eye(3) + x_hat[m0:m0 + 9].reshape(3, 3)
            dead = np.linalg.solve(m_hat, m_true @ v + x[b0:b0 + 3] - x_hat[b0:b0 + 3]) - v
            window = r_hat_inv @ r @ v - v
            errs[s].append(((1 - duty) * dead + duty * window)[:2])
    for s, got in ((0, acc_var), (1, gyro_var)):
        e = np.array(errs[s])
        want = float(np.mean(e.var(axis=0)))
        assert got == pytest.approx(want, rel=0.05)  # 20000 draws: ~1 % sampling error on a variance


def test_on_a_level_leg_the_gyro_bias_sigma_is_the_information_the_windows_carry(straight_flight):
    """The Cramer-Rao bound, independently: each 0.25 s window measures b_g T against the classical
    gyro's noise over it, variance ARW^2 T (density reading), so N windows carry N T / ARW^2 of
    information on each gyro bias; with the grade's prior, sigma = (1/s0^2 + N T / ARW^2)^-1/2.  On a
    level leg the rate (Earth and transport, ~7e-5 rad/s) makes the scale-factor and misalignment
    terms negligible, so an efficient filter sits on this bound."""
    nav, _, _, cam = _noise_free_run(straight_flight)
    g = grade("aviation")
    n, tw = len(cam.t0), (cam.t1[0] - cam.t0[0]) * 1e-9
    want = (1 / g.gyro_bias ** 2 + n * tw / g.gyro_noise ** 2) ** -0.5
    sig = np.sqrt(np.diag(nav.estimator_covariance))[est.BG:est.BG + 3]
    np.testing.assert_allclose(sig, want, rtol=0.02)
