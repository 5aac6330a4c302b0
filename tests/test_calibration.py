"""Online calibration (eqs. 12-13) against independent Bayesian and kinematic predictions."""
import math

import numpy as np
import pytest

from hil import cold_atom, rotation
from hil.imu_model import ImuErrors, ImuNoise, grade, increment_sigma, measure
from hil.navigator import Navigator, NavigatorConfig

DT = 0.005


def _imu_with_bias(flight, gyro_bias, accel_bias, convention, seed=0):
    e = ImuErrors(np.asarray(gyro_bias, float), np.asarray(accel_bias, float), np.eye(3), np.eye(3))
    s_th, s_dv = increment_sigma(grade("aviation"), convention, DT)
    return measure(flight.imu_truth, DT, e, ImuNoise(s_th, s_dv, np.random.default_rng(seed)))


@pytest.mark.parametrize("convention", ["per-sample", "density"])
def test_running_filter_recovers_a_constant_bias_within_its_standard_error(short_flight, convention):
    # A constant bias b with white noise, perfect aligned cold-atom sensor: each window gives
    # z = b + e, e ~ N(0, R) with R = n sigma_inc^2 / T_w^2 (n = 50 increments in T_w = 0.25 s).
    # With the prior b ~ N(0, P0) the posterior after K windows is Bayesian-exact:
    # mean = b P0 / (P0 + R/K) + noise, variance P0 (R/K) / (P0 + R/K).
    g = grade("aviation")
    b_g = np.array([3.0, -2.0, 1.5]) * g.gyro_bias
    b_a = np.array([-2.0, 1.0, 2.5]) * g.accel_bias
    imu = _imu_with_bias(short_flight, b_g, b_a, convention)
    cam = cold_atom.measure(cold_atom.ColdAtomConfig(), short_flight.imu_t, short_flight.imu_truth,
                            short_flight.duration_s, np.eye(3), None)
    nav = Navigator(NavigatorConfig(calibration="running", noise_convention=convention), short_flight.initial)
    nav.run(short_flight.imu_t, imu, cam, short_flight.alt_t, short_flight.alt_h)
    k = len(cam.t0)
    assert nav.counters["windows_applied_gyro"] == k == 600
    s_th, s_dv = increment_sigma(g, convention, DT)
    for b, p0, s_inc, est in ((b_g, g.gyro_bias ** 2, s_th, nav.bias_estimate[:3]),
                              (b_a, g.accel_bias ** 2, s_dv, nav.bias_estimate[3:])):
        r = 50 * s_inc ** 2 / 0.25 ** 2
        mean = b * p0 / (p0 + r / k)
        sd = math.sqrt(p0 * (r / k) / (p0 + r / k))
        assert np.all(np.abs(est - mean) < 4 * sd), (est, mean, sd)
        np.testing.assert_allclose(nav.cal[6:12][:3] if b is b_g else nav.cal[9:12], sd ** 2, rtol=0.02)


@pytest.mark.parametrize("duty", [0.5, 0.3])
def test_window_reintegration_leaves_only_the_dead_time_error(short_flight, duty):
    # A vertical gyro bias in level flight turns straight into heading error b t.  Re-integrating
    # every window with the cold-atom value removes the bias inside the windows, so the heading
    # error grows as b (1 - duty) t.
    b = 1e-6
    imu = measure(short_flight.imu_truth, DT, ImuErrors(np.array([0, 0, b]), np.zeros(3), np.eye(3), np.eye(3)), None)
    cfg = cold_atom.ColdAtomConfig(duty_cycle=duty)
    cam = cold_atom.measure(cfg, short_flight.imu_t, short_flight.imu_truth, short_flight.duration_s, np.eye(3), None)
    errs = {}
    for mode in ("none", "window"):
        nav = Navigator(NavigatorConfig(calibration=mode, calibrate="gyro"), short_flight.initial)
        sol = nav.run(short_flight.imu_t, imu, cam, short_flight.alt_t, short_flight.alt_h)
        yaw = rotation.quat_to_euler_v(sol.quat_nb)[:, 2]
        truth = short_flight.truth_at(sol.t_ns)["euler"][:, 2]
        errs[mode] = (yaw - truth)[-1]
    t = short_flight.imu_t[-1] * 1e-9
    assert errs["none"] == pytest.approx(b * t, rel=0.01)
    assert errs["window"] == pytest.approx(b * (1 - duty) * t, rel=0.02)


def test_null_windows_are_skipped_and_counted(short_flight):
    cam = cold_atom.measure(cold_atom.ColdAtomConfig(), short_flight.imu_t, short_flight.imu_truth,
                            short_flight.duration_s, np.eye(3), None)
    cam.gyro_valid[::3] = False
    nav = Navigator(NavigatorConfig(calibration="both"), short_flight.initial)
    nav.run(short_flight.imu_t, short_flight.imu_truth, cam, short_flight.alt_t, short_flight.alt_h)
    c = nav.counters
    assert c["windows_null_gyro"] == 200 and c["windows_applied_gyro"] == 400 and c["windows_applied_accel"] == 600
    # Error-free IMU and perfect sensor: the estimates stay at zero.
    assert np.abs(nav.bias_estimate[:3]).max() < 1e-12
