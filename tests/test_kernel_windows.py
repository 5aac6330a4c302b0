"""The kernel's one-pass window integration against the two-pass definition, to the last bit.

A window's re-integration (WINDOW modes: ``window``, ``both``, ``ekf``) is defined as the
toolbox's ConceptQuantumFusion does it: integrate the window with the correction in force, take
its bias sample at its end, restore the state to the window's start and integrate the window
again with its own sample removed.  :func:`hil.kernel.run_block` takes the sample first (it needs
only the raw increments) and integrates once.  The reference below is that two-pass definition
written out in Python, step by step, on the kernel's own step, correction and filter functions,
so what it checks is the kernel's control flow: where windows open and close, which increments
are skipped, which altimeter fixes and solution rows are integrated again, and what the filter
sees.  The stream is made awkward on purpose: windows that begin and end inside increments,
repeated time tags inside windows, null windows, altimeter fixes inside windows.
"""
import numpy as np
import pytest

from hil import cold_atom
from hil import estimator as est
from hil import kernel as kn
from hil.imu_model import ImuErrors, ImuNoise, grade, increment_sigma, measure
from hil.navigator import Navigator, NavigatorConfig, windows_array

DT = 0.005


def _two_pass(nv: Navigator, imu_t, imu, win_t0, win_t1, win, alt_t, alt_h):
    """The old kernel's batch loop (integrate, restore, integrate again), on ``nv``'s arrays."""
    mech, nav, clock, cal, calp = nv.mech, nv.nav, nv.clock, nv.cal, nv.calp
    mode, sensors = int(calp[kn.P_MODE]), int(calp[kn.P_SENSORS])
    n_out = int(np.count_nonzero(np.diff(np.concatenate([[nv.t_ns], imu_t]) // nv.out_period_ns) > 0))
    out_t, out = np.zeros(n_out, np.int64), np.zeros((n_out, kn.OUT_SIZE))
    k = ja = o = first = 0
    in_window = False
    dth, dvv, zk, var_cls, use = np.zeros(3), np.zeros(3), np.zeros(6), np.zeros(6), np.zeros(6)
    run_th, run_dv = np.zeros(3), np.zeros(3)
    ekf_applied = kn.EKF0 + est.APPLIED

    def advance(te, dt):
        nonlocal ja, o
        ja, o = kn._advance(mech, nav, clock, cal, alt_t, alt_h, ja, te, dth, dvv, dt, nv.out_period_ns,
                            out_t, out, o)

    for i in range(len(imu_t)):
        t_start, t_end = int(clock[kn.T_NS]), int(imu_t[i])
        dt = (t_end - t_start) * 1e-9
        if dt <= 0.0:
            continue
        while not in_window and k < len(win_t0) and win_t0[k] < t_start:
            cal[kn.N_MISSED] += 1.0
            k += 1
        if not in_window and k < len(win_t0) and t_end > win_t0[k]:
            in_window, first = True, i
            snap = (nav.copy(), clock.copy(), cal[kn.LAST_ALT_H], cal[kn.N_ALT], ja, o)
            zk[:] = 0.0
            var_cls[:] = 0.0
        if mode & kn.EKF:
            est.correct(cal, ekf_applied, imu, i, dt, dth, dvv)
        else:
            for j in range(3):
                dth[j] = imu[i, j] - kn._correction(mode, sensors, j, cal[kn.BIAS + j], dt)
                dvv[j] = imu[i, 3 + j] - kn._correction(mode, sensors, 3 + j, cal[kn.BIAS + 3 + j], dt)
        advance(t_end, dt)
        if not (in_window and t_end >= win_t1[k]):
            continue
        t0, t1 = int(win_t0[k]), int(win_t1[k])
        use[:] = 0.0
        bias_used = cal[kn.BIAS:kn.BIAS + 6].copy()
        kn._accumulate(zk, var_cls, calp, t0, t1, snap[1][kn.T_NS], imu_t, imu, first, i + 1)
        if mode & kn.EKF:
            applied_used = cal[ekf_applied:ekf_applied + est.APPLIED_SIZE].copy()
            any_used = kn._update_ekf(cal, calp, sensors, win, k, t0, t1, zk, var_cls, use)
        else:
            any_used = kn._update_filter(cal, calp, sensors, win, k, t0, t1, zk, var_cls, use)
        if any_used and mode & kn.WINDOW:
            nav[:], clock[:] = snap[0], snap[1]  # back to the window's start
            cal[kn.LAST_ALT_H], cal[kn.N_ALT], ja, o = snap[2], snap[3], snap[4], snap[5]
            for q in range(first, i + 1):
                ts, te = int(clock[kn.T_NS]), int(imu_t[q])
                dtq = (te - ts) * 1e-9
                if dtq <= 0.0:
                    continue
                ov = max(min(te, t1) - max(ts, t0), 0) * 1e-9
                for j in range(6):
                    if mode & kn.EKF:
                        est.correct(applied_used, 0, imu, q, dtq, run_th, run_dv)
                        raw, run = imu[q, j], (run_th[j] if j < 3 else run_dv[j - 3])
                        c = raw - run if use[j] <= 0.0 else zk[j] * ov + (raw - run) * ((dtq - ov) / dtq)
                    elif use[j] > 0.0:
                        c = zk[j] * ov + kn._correction(mode, sensors, j, bias_used[j], dtq - ov)
                    else:
                        c = kn._correction(mode, sensors, j, bias_used[j], dtq)
                    (dth if j < 3 else dvv)[j % 3] = imu[q, j] - c
                advance(te, dtq)
        in_window = False
        k += 1
    return k, ja, out_t[:o], out[:o]


@pytest.mark.parametrize("mode, mechanisation", [("window", "quaternion"), ("both", "quaternion"),
                                                  ("ekf", "quaternion"), ("both", "euler")])
def test_one_pass_windows_equal_the_two_pass_definition_to_the_last_bit(short_flight, mode, mechanisation):
    """(The last case: the configured mechanisation integrates inside windows too.)"""
    n = 12_000  # the first 60 s
    imu_t = short_flight.imu_t[:n].copy()
    g = grade("aviation")
    errors = ImuErrors(np.array([2.0, -1.0, 1.5]) * g.gyro_bias, np.array([-1.0, 2.0, 1.0]) * g.accel_bias,
                       np.eye(3), np.eye(3))
    s_th, s_dv = increment_sigma(g, "density", DT)
    imu = measure(short_flight.imu_truth[:n], DT, errors, ImuNoise(s_th, s_dv, np.random.default_rng(5)))
    # windows of 0.3 s every 0.5 s, 2.5 ms (half an increment) off the increments' grid
    cfg = cold_atom.ColdAtomConfig(duty_cycle=0.6, offset_s=0.0025, gyro_noise=1e-7, accel_noise=1e-6)
    cam = cold_atom.measure(cfg, imu_t, short_flight.imu_truth[:n], n * DT, np.eye(3), np.random.default_rng(6))
    cam.gyro_valid[3::7] = False
    cam.accel_valid[5::11] = False
    win_t0, win_t1, win = windows_array(cam)
    assert np.any((win_t0 - imu_t[0]) % 5_000_000 != 0)
    # repeated time tags inside windows (increments that do not advance the time are skipped)
    for i in (1003, 5004, 9001):
        imu_t[i] = imu_t[i - 1]
    sec = np.arange(1, 60) * 1_000_000_000
    alt_t = np.sort(np.concatenate([sec + 100_000_000, sec + 400_000_000]))  # 0.1 s: in a window; 0.4 s: not
    alt_h = short_flight.alt_h[np.searchsorted(short_flight.alt_t, alt_t)]
    inside = np.array([np.any((win_t0 < t) & (t <= win_t1)) for t in alt_t])
    assert inside.any() and (~inside).any()
    m = n - 60  # the data end at 59.7 s, inside the last window [59.5025, 59.8025] s
    imu_t, imu = imu_t[:m], imu[:m]
    cfg_nav = NavigatorConfig(calibration=mode, noise_convention="density", misalignment_sigma_deg=0.01,
                              mechanisation=mechanisation)
    ref = Navigator(cfg_nav, short_flight.initial)
    k_ref, ja_ref, t_ref, rows_ref = _two_pass(ref, imu_t, imu, win_t0, win_t1, win, alt_t, alt_h)
    one = Navigator(cfg_nav, short_flight.initial)
    sol = one._run(imu_t, imu, win_t0, win_t1, win, alt_t, alt_h)
    assert one._consumed == (k_ref, ja_ref) and k_ref == len(win_t0) - 1  # the last window outlasts the data
    assert np.array_equal(sol.t_ns, t_ref) and np.array_equal(sol.rows, rows_ref)
    assert np.array_equal(one.nav, ref.nav) and np.array_equal(one.clock, ref.clock)
    assert np.array_equal(one.cal, ref.cal)
    c = one.counters
    assert c["windows_null_gyro"] > 0 and c["windows_null_accel"] > 0 and c["windows_applied_gyro"] > 50
