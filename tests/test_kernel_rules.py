"""Single rules of the compiled kernel (hil/kernel.py), each against a hand calculation.

Each test drives the real Navigator (hence the real numba kernel) with a handful of
hand-made increments, windows or altimeter fixes, small enough that the expected state
follows in closed form; none compares with the kernel's own earlier output.
"""
import math

import numpy as np
import pytest

from hil import strapdown as sd
from hil.imu_model import grade, increment_sigma
from hil.navigator import InitialState, Navigator, NavigatorConfig

DT_NS = 5_000_000          # 200 Hz
N_WIN = 50                 # increments in one 0.25 s window
TW = N_WIN * DT_NS * 1e-9  # window length, s
LAT, LON, H0 = math.radians(51.0), math.radians(-0.1), 1000.0


def _navigator(**cfg):
    return Navigator(NavigatorConfig(**cfg), InitialState(0, LAT, LON, H0, np.zeros(3), np.zeros(3)))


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
