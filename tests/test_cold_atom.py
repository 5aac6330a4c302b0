"""Cold-atom sensor: window schedule, dynamic range, misalignment, phase model."""
import math

import numpy as np
import pytest

from hil import scenario
from hil.cold_atom import ColdAtomConfig, PhaseModel, measure
from hil.study.montecarlo import Flight


@pytest.mark.parametrize("freq,duty", [(2.0, 0.5), (0.5, 0.3), (5.0, 0.4), (4.0, 0.5)])
def test_windows_fall_where_frequency_and_duty_put_them(freq, duty):
    t0, t1 = ColdAtomConfig(frequency_hz=freq, duty_cycle=duty).windows(20.0)
    k = np.arange(len(t0))
    np.testing.assert_array_equal(t0, np.round(k / freq * 1e9).astype(np.int64))
    np.testing.assert_array_equal(t1 - t0, np.full(len(t0), round(duty / freq * 1e9)))
    assert len(t0) == math.floor(20.0 * freq) + (1 if (20.0 * freq - math.floor(20.0 * freq)) * 1 / freq >= duty / freq else 0)
    assert t1[-1] <= 20e9



@pytest.mark.parametrize("freq,duty,duration,count", [
    (2.0, 0.5, 10.2, 20),    # window 20 starts at 10.0 s and would end at 10.25 s > 10.2 s: left out
    (2.0, 0.5, 10.3, 21),    # ... and fits by 10.3 s
    (0.3, 0.3, 7.0, 2),      # 3.333 s cycles, 1 s windows: the third (6.667-7.667 s) does not fit
    (0.3, 0.3, 7.7, 3),
    (5.0, 0.4, 1.07, 5),     # starts 0, 0.2, ..., 1.0 s; the last would end at 1.08 s
])
def test_a_duration_that_ends_inside_a_cycle_keeps_only_complete_windows(freq, duty, duration, count):
    # the fractional part of duration x frequency is non-zero in every case (the branch the
    # integer cases above never reach); counts worked out by hand in the comments
    t0, t1 = ColdAtomConfig(frequency_hz=freq, duty_cycle=duty).windows(duration)
    assert len(t0) == len(t1) == count
    np.testing.assert_array_equal(t0, np.round(np.arange(count) / freq * 1e9).astype(np.int64))
    assert t1[-1] <= duration * 1e9 < t1[-1] + 1e9 / freq

def test_bad_config_is_refused_with_the_key():
    with pytest.raises(ValueError, match="duty_cycle"):
        ColdAtomConfig(duty_cycle=1.5)
    with pytest.raises(ValueError, match="frequency_hz"):
        ColdAtomConfig(frequency_hz=0.0)


def test_noise_free_aligned_sensor_reports_the_true_integrals(short_flight):
    cfg = ColdAtomConfig()
    m = measure(cfg, short_flight.imu_t, short_flight.imu_truth, short_flight.duration_s, np.eye(3), None)
    # Window k covers samples 100k .. 100k+49 at 200 Hz (2 Hz, duty 0.5).
    for k in (0, 7, 300, len(m.t0) - 1):
        s = slice(100 * k, 100 * k + 50)
        np.testing.assert_allclose(m.gyro[k], short_flight.imu_truth[s, :3].sum(axis=0), rtol=1e-9, atol=1e-18)
        np.testing.assert_allclose(m.accel[k], short_flight.imu_truth[s, 3:].sum(axis=0), rtol=1e-9)
    assert m.gyro_valid.all() and m.accel_valid.all()


def test_misalignment_rotates_by_eq_14(short_flight):
    cfg = ColdAtomConfig(misalignment_deg=0.02)
    d_r = cfg.draw_misalignment(np.random.default_rng(1))
    assert np.allclose(d_r + d_r.T, 2 * np.eye(3))  # eq. 14: identity plus a skew matrix
    m0 = measure(cfg, short_flight.imu_t, short_flight.imu_truth, 300.0, np.eye(3), None)
    m1 = measure(cfg, short_flight.imu_t, short_flight.imu_truth, 300.0, d_r, None)
    np.testing.assert_allclose(m1.accel, m0.accel @ d_r.T, rtol=1e-12)


def test_null_measurements_outside_dynamic_range_in_turns():
    # The first turn: 90 deg in 60 s from 120 s; smootherstep peak rate (pi/2) * 1.875 / 60
    # = 0.049 rad/s > 0.01 rad/s range.  The rate exceeds 0.01 rad/s where
    # 30 tau^2 (1 - tau)^2 > 0.01 * 60 / (pi/2), i.e. for tau in (0.13, 0.87).
    scn = scenario.load("manoeuvres")
    fl = Flight(scn, 400.0)
    m = measure(scn.cold_atom, fl.imu_t, fl.imu_truth, fl.duration_s, np.eye(3), None)
    t_mid = (m.t0 + m.t1) * 0.5e-9
    tau = (t_mid - 120.0) / 60.0
    assert m.gyro_valid[(tau > 0.2) & (tau < 0.8)].sum() == 0
    assert m.gyro_valid[(tau < -0.05) | ((tau > 1.05) & (t_mid < 300))].all()


def test_phase_model_noise_matches_linearised_eq_2():
    # S = eta (N + dN) sin(phi0 + dphi): linearising about the working phase phi_w,
    # var(phi_hat) = sigma_phi^2 + tan^2(phi_w) / N   (dN has variance N).
    pm = PhaseModel(atoms=1e4, phase_noise_rad=1e-3, working_phase_rad=0.5)
    s = pm.phase_sigma(np.random.default_rng(4))
    assert s == pytest.approx(math.sqrt(1e-6 + math.tan(0.5) ** 2 / 1e4), rel=0.03)
    sg, sa = pm.sigmas(np.random.default_rng(4))
    assert sa == pytest.approx(s / (pm.k_eff * pm.T ** 2), rel=1e-12)  # eq. 1
    assert sg == pytest.approx(s / (2 * pm.k_eff * pm.sagnac_velocity_mps * pm.T ** 2), rel=1e-12)
