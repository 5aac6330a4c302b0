"""The navigator's hot loop: strapdown integration with online cold-atom calibration.

One compiled function, :func:`run_block`, advances the navigation state over a
block of IMU increments, applying altimeter fixes and cold-atom windows where
their time tags fall.  The Monte Carlo runner calls it once per flight; the
navigator service and replay call it on short blocks.  Because all state lives
in arrays that persist between calls, and because everything is keyed on data
time tags, splitting a stream into blocks changes nothing: the output is the
same to the last bit.

Calibration (Wright et al. 2022, eqs. 12-13).  For each window [t0, t1] the
classical integral over the window minus the cold-atom integral, divided by the
window length, is one bias sample z (rad/s or m/s^2, per axis).  Two ways of
using the samples, selected by bits of ``cal_mode``:

- RUNNING: a per-axis scalar Kalman filter (prior = the grade's bias sigma^2,
  measurement variance = the classical noise over the window plus the cold-atom
  sigma^2, optional random-walk process noise) turns the samples into a bias
  estimate subtracted from every increment after the window (eqs. 12-13).
  With no process noise this is the minimum-variance estimate of a constant
  bias: the prior-weighted running mean of all samples so far.
- WINDOW: the window is integrated with its own sample z subtracted, so the
  window's integral equals the cold-atom one (the toolbox's ConceptQuantumFusion:
  integrate, restore the window's start, integrate again; the sample needs only
  the raw increments, so :func:`run_block` takes it first and integrates once,
  with the same result to the last bit).
- RUNNING | WINDOW ("both"): re-integration inside windows, the running
  estimate in the dead time.
- EKF | WINDOW ("ekf", and "bound" = the same told the true errors): the Kalman
  filter of :mod:`hil.estimator` (biases, the cold-atom sensor's misalignment,
  scale factors and non-orthogonalities) updated from each window, the window
  re-integrated onto the cold-atom integral turned into body axes with the
  estimated misalignment, and A (raw - b dt) applied in the dead time.

Arrays (all float64 unless stated):
    nav   strapdown state (see :mod:`hil.strapdown`), updated in place
    clock int64[CLOCK_SIZE]: [T_NS] time of ``nav`` (ns), [LAST_ALT_NS] time of
          the last altitude fix (ns), [HAVE_ALT] 1 once one exists,
          [NEXT_OUT_NS] the next solution epoch (ns)
    cal   calibration state [BIAS 0..5] estimates (rad/s x3, m/s^2 x3),
          [PVAR 6..11] their variances, [T_LAST] time of the last update (s),
          [LAST_ALT_H] height of the last fix (m), counters from [N_APPLIED],
          the EKF modes' filter from [EKF0] (:mod:`hil.estimator`'s ``ekf`` array;
          [BIAS] and [PVAR] then mirror its biases and their variances)
    calp  calibration parameters: [MODE], [SENSORS], [VAR_INC 2..7] noise
          variance of one increment at dt_nom (rad^2, (m/s)^2), [Q 8..13]
          process noise (units^2/s)
    imu_t int64[n] end time of each increment (ns); imu (n, 6) dtheta rad, dv m/s
    win_t0, win_t1 int64[m]; win (m, WIN_SIZE): valid_g, valid_a, integral
          gyro (3, rad), integral accel (3, m/s), sigma gyro (3, rad/s),
          sigma accel (3, m/s^2), in the cold-atom sensor's axes
    alt_t int64[k], alt_h (k,) altimeter fixes (ns, m)
    out_period_ns: a solution row is written at each increment whose interval
          crosses a multiple of it; out_t int64[.], out (., OUT_SIZE)
"""
from __future__ import annotations

import numpy as np
from numba import njit

from hil import estimator as est
from hil import strapdown as sd

RUNNING = 1
WINDOW = 2
EKF = 4
CAL_MODES = {"none": 0, "running": RUNNING, "window": WINDOW, "both": RUNNING | WINDOW,
             "ekf": EKF | WINDOW, "bound": EKF | WINDOW}
GYRO = 1
ACCEL = 2
CAL_SENSORS = {"none": 0, "gyro": GYRO, "accel": ACCEL, "both": GYRO | ACCEL}

T_NS, LAST_ALT_NS, HAVE_ALT, NEXT_OUT_NS = 0, 1, 2, 3
CLOCK_SIZE = 4

BIAS, PVAR, T_LAST, LAST_ALT_H = 0, 6, 12, 13
N_APPLIED_G, N_APPLIED_A, N_NULL_G, N_NULL_A, N_MISSED, N_ALT = 14, 15, 16, 17, 18, 19
EKF0 = 20
CAL_SIZE = EKF0 + est.SIZE

P_MODE, P_SENSORS, P_VAR_INC, P_Q = 0, 1, 2, 8
CALP_SIZE = 14

W_VALID_G, W_VALID_A, W_GYRO, W_ACCEL, W_SIG_G, W_SIG_A = 0, 1, 2, 5, 8, 11
WIN_SIZE = 14

O_LAT, O_LON, O_H, O_VEL, O_QUAT, O_BIAS = 0, 1, 2, 3, 6, 10
OUT_SIZE = 16

# run_block's scratch (``work``, float64): increments, window sums and corrections (see _run_block)
S_DTH, S_DVV, S_ZK, S_VAR_CLS, S_USE, S_BIAS_USED, S_APPLIED_USED = 0, 3, 6, 12, 18, 24, 30
S_RUN_TH = S_APPLIED_USED + est.APPLIED_SIZE
S_RUN_DV = S_RUN_TH + 3
WORK_SIZE = S_RUN_DV + 3


@njit(cache=True, inline="always")
def _advance(mech, nav, clock, cal, alt_t, alt_h, ja, t_end, dth, dv, dt, out_period_ns,
             out_t, out, o):
    """One increment: strapdown step, altimeter fixes due by ``t_end``, solution row if due.

    Returns the updated (altitude index, output count).
    """
    sd.step(mech, nav, dth, dv, dt)
    while ja < len(alt_t) and alt_t[ja] <= t_end:
        h = alt_h[ja]
        if clock[HAVE_ALT] == 1 and alt_t[ja] > clock[LAST_ALT_NS]:
            nav[sd.VD] = -(h - cal[LAST_ALT_H]) / ((alt_t[ja] - clock[LAST_ALT_NS]) * 1e-9)
        nav[sd.H] = h
        cal[LAST_ALT_H] = h
        clock[LAST_ALT_NS] = alt_t[ja]
        clock[HAVE_ALT] = 1
        cal[N_ALT] += 1.0
        ja += 1
    clock[T_NS] = t_end
    if t_end >= clock[NEXT_OUT_NS] and o < len(out_t):
        clock[NEXT_OUT_NS] = (t_end // out_period_ns + 1) * out_period_ns
        sd.sync_attitude(mech, nav)
        out_t[o] = t_end
        out[o, O_LAT] = nav[sd.LAT]
        out[o, O_LON] = nav[sd.LON]
        out[o, O_H] = nav[sd.H]
        for j in range(3):
            out[o, O_VEL + j] = nav[sd.VN + j]
        for j in range(4):
            out[o, O_QUAT + j] = nav[sd.QW + j]
        for j in range(6):
            out[o, O_BIAS + j] = cal[BIAS + j]
        o += 1
    return ja, o


@njit(cache=True, inline="always")
def _correction(mode, sensors, j, bias, dt):
    """Running-estimate correction of axis ``j`` over ``dt`` s (rad or m/s), 0 if not calibrated."""
    if mode & RUNNING and ((j < 3 and sensors & GYRO) or (j >= 3 and sensors & ACCEL)):
        return bias * dt
    return 0.0


@njit(cache=True, inline="always")
def _accumulate(zk, var_cls, calp, t0, t1, ts, imu_t, imu, lo, hi):
    """Add the overlap with [t0, t1] of increments ``lo..hi-1`` (the first starting at ``ts`` ns) to
    the classical integral ``zk`` (rad, m/s) and its noise variance ``var_cls``; returns the end (ns)
    of the last increment.  An increment partly inside the window counts pro rata of its duration."""
    for q in range(lo, hi):
        te = imu_t[q]
        if te <= ts:
            continue
        ov = min(te, t1) - max(ts, t0)
        if ov > 0:
            w = ov / (te - ts)
            for j in range(6):
                zk[j] += w * imu[q, j]
                var_cls[j] += w * w * calp[P_VAR_INC + j]
        ts = te
    return ts


@njit(cache=True, inline="always")
def _count_window(cal, sensors, win, k):
    """Count window ``k``'s calibrated instruments as applied or null (``cal`` counters); returns the
    bits (1 gyro, 2 accelerometer) of those with a valid measurement."""
    used = 0
    for s in range(2):
        if not sensors & (GYRO if s == 0 else ACCEL):
            continue
        if win[k, W_VALID_G + s] < 0.5:
            cal[N_NULL_G + s] += 1.0
            continue
        cal[N_APPLIED_G + s] += 1.0
        used |= 1 << s
    return used


@njit(cache=True, inline="always")
def _update_filter(cal, calp, sensors, win, k, t0, t1, zk, var_cls, use):
    """The window [t0, t1] (row ``k`` of ``win``) is complete and ``zk`` holds the classical integral:
    one bias sample per calibrated sensor with a valid measurement (left in ``zk``, rad/s or m/s^2,
    ``use`` = 1 on its axes) and the bias filter's update.  Returns whether any sensor was used."""
    tw = (t1 - t0) * 1e-9
    used = _count_window(cal, sensors, win, k)
    any_used = used != 0
    for s in range(2):
        if not used & (1 << s):
            continue
        elapsed = max(t1 * 1e-9 - cal[T_LAST], 0.0)
        for a in range(3):
            j = 3 * s + a
            z = (zk[j] - win[k, W_GYRO + j]) / tw
            zk[j] = z
            use[j] = 1.0
            sig = win[k, W_SIG_G + j]
            r = var_cls[j] / (tw * tw) + sig * sig
            p = cal[PVAR + j] + calp[P_Q + j] * elapsed
            gain = p / (p + r) if p + r > 0.0 else 0.0
            cal[BIAS + j] += gain * (z - cal[BIAS + j])
            cal[PVAR + j] = (1.0 - gain) * p
    if any_used:
        cal[T_LAST] = t1 * 1e-9
    return any_used


@njit(cache=True, _nrt=True)  # allocates: reference counting on (callees inherit _run_block's off)
def _update_ekf(cal, calp, sensors, win, k, t0, t1, zk, var_cls, use):
    """As :func:`_update_filter`, for the EKF modes (:mod:`hil.estimator`): the filter's update from
    the window's valid instruments, then ``zk`` = (classical - R(delta)^-1 cold-atom) / T on their
    axes (rad/s, m/s^2), the per-axis correction that re-integrates the window onto the cold-atom
    integral seen in the body axes.  ``cal[BIAS]``/``cal[PVAR]`` mirror the filter's biases and
    their variances."""
    tw = (t1 - t0) * 1e-9
    y = np.zeros(6)
    var = np.zeros(6)
    used = _count_window(cal, sensors, win, k)
    for s in range(2):
        if not used & (1 << s):
            continue
        for a in range(3):
            j = 3 * s + a
            use[j] = 1.0
            y[j] = win[k, W_GYRO + j]
            sig = win[k, W_SIG_G + j] * tw
            var[j] = var_cls[j] + sig * sig
    if not used:
        return False
    ekf = cal[EKF0:]
    est.predict(ekf, calp[P_Q:P_Q + 6], max(t1 * 1e-9 - cal[T_LAST], 0.0))
    est.update(ekf, zk, y, var, tw, use)
    cal[T_LAST] = t1 * 1e-9
    body = np.zeros(6)
    est.body_integral(ekf, y, body)
    for j in range(6):
        if use[j] > 0.0:
            zk[j] = (zk[j] - body[j]) / tw
        cal[BIAS + j] = ekf[est.X + j]
        cal[PVAR + j] = ekf[est.P + j * est.NX + j]
    return True


@njit(cache=True, inline="always")
def late_window_ok(mode, t0, t1, hist_t):
    """Whether a window [t0, t1] that starts before the state's time can still be applied exactly.

    Only in RUNNING mode (no re-integration), and only while ``hist_t`` (the start time, then the
    end times, ns, of the raw increments already integrated: see :func:`run_block`) still holds
    the window's start and the increment that crosses its end is the last one integrated or not yet
    integrated: the bias update then falls where it would have had the window been known in time.
    """
    n = len(hist_t) - 1
    if mode != RUNNING or n < 1 or hist_t[0] > t0:
        return False
    return t1 > hist_t[n - 1]


@njit(cache=True, inline="always")
def starts_in_last_increment(t0, hist_t):
    """Whether a window starting at ``t0`` (ns), before the state's time, starts inside the last
    increment integrated (``hist_t``: the start time, then the end times, ns, of the raw increments
    kept; :func:`run_block`).  Such a window follows one that this increment closed, with less dead
    time than one increment between them: :func:`run_block` applies it in every mode, its bias sample
    taking that increment's share pro rata, its re-integration (WINDOW modes) starting after it."""
    n = len(hist_t) - 1
    return n >= 1 and hist_t[n - 1] <= t0 < hist_t[n]


@njit(cache=True, inline="always")
def _window_end(imu_t, first, t1):
    """Index of the increment, from ``first`` on, that ends the window ending at ``t1`` (ns): the
    first whose end reaches ``t1`` (one that does not advance the time, which the main loop of
    :func:`run_block` skips, ends before the state's time, so before ``t1``); -1 if the block
    ends first."""
    for q in range(first, len(imu_t)):
        if imu_t[q] >= t1:
            return q
    return -1


@njit(cache=True, inline="always")
def _integrate_window(mech, nav, clock, cal, mode, sensors, t0, t1, zk, use, bias_used, applied_used,
                      imu_t, imu, first, last, alt_t, alt_h, ja, out_period_ns, out_t, out, o,
                      dth, dvv, run_th, run_dv):
    """Integrate increments ``first..last`` of a window [t0, t1] (ns) whose bias sample is known:
    on the axes with ``use`` set, the part of each increment inside the window gets the window's
    own correction ``zk`` (rad/s, m/s^2), the rest the correction in force before the window
    (``bias_used``, or the EKF's ``applied_used`` model), so the window's integral equals the
    cold-atom one.  Returns the updated (altitude index, output count) and the start time (ns) of the
    last increment integrated (the one that closes the window)."""
    ts_last = clock[T_NS]
    for q in range(first, last + 1):
        ts = clock[T_NS]
        te = imu_t[q]
        dtq = (te - ts) * 1e-9
        if dtq <= 0.0:
            continue
        ts_last = ts
        ov = max(min(te, t1) - max(ts, t0), 0) * 1e-9
        if mode & EKF:
            # the dead-time model on the part outside the window, the window's own
            # correction inside it
            est.correct(applied_used, 0, imu, q, dtq, run_th, run_dv)
            out_frac = (dtq - ov) / dtq
            for j in range(6):
                raw = imu[q, j]
                run = run_th[j] if j < 3 else run_dv[j - 3]
                c = raw - run if use[j] <= 0.0 else zk[j] * ov + (raw - run) * out_frac
                if j < 3:
                    dth[j] = raw - c
                else:
                    dvv[j - 3] = raw - c
        else:
            for j in range(6):
                if use[j] > 0.0:
                    c = zk[j] * ov + _correction(mode, sensors, j, bias_used[j], dtq - ov)
                else:
                    c = _correction(mode, sensors, j, bias_used[j], dtq)
                if j < 3:
                    dth[j] = imu[q, j] - c
                else:
                    dvv[j - 3] = imu[q, j] - c
        ja, o = _advance(mech, nav, clock, cal, alt_t, alt_h, ja, te, dth, dvv, dtq,
                         out_period_ns, out_t, out, o)
    return ja, o, ts_last


@njit(cache=True, inline="always")
def _keep_closing(shared_t, shared, t_start, t_end, row):
    """Keep the increment that closed a window (start and end, ns, in ``shared_t``; its raw row in
    ``shared``): the next window may start inside it."""
    shared_t[0] = t_start
    shared_t[1] = t_end
    for j in range(6):
        shared[0, j] = row[j]


@njit(cache=True, nogil=True)
def run_block(mech, nav, clock, cal, calp, imu_t, imu, win_t0, win_t1, win, alt_t, alt_h,
              out_period_ns, out_t, out, hist_t, hist):
    """Advance over all increments of the block; returns (windows consumed, fixes consumed, rows written).

    A window whose end the block does not reach is not consumed (the caller passes
    it again with the next block).  ``hist_t`` (int64, n + 1: the start time of the first,
    then the end time of each) and ``hist`` (n, 6) are the raw increments already integrated
    up to ``clock[T_NS]`` (empty, n = 0, in a batch run): a window that starts before the state's
    time is applied from them if :func:`late_window_ok`, exactly as if it had been passed in
    time; otherwise it can no longer be applied and is counted in ``cal[N_MISSED]``.  A window that
    starts inside the increment that closed the window before it (less dead time than one increment,
    edges off the IMU's time grid) is applied in every mode (:func:`starts_in_last_increment`): its
    sample takes that increment's share pro rata, from the block or, at a block's start, from the last
    increment of the history; WINDOW modes re-integrate it from the next increment, the shared one
    having been integrated as the earlier window's last.

    WINDOW modes integrate each window once: the window's bias sample needs only the raw
    increments over it and its cold-atom row, so when the block holds the window's end the
    sample and the filter update come first (:func:`_window_end`), then the window is integrated
    with its own correction (:func:`_integrate_window`).  A window the block ends inside is
    integrated with the correction in force and left unconsumed.
    """
    work = np.zeros(WORK_SIZE)
    shared_t = np.full(2, -(1 << 62), np.int64)
    shared = np.zeros((1, 6))
    return _run_block(mech, nav, clock, cal, calp, imu_t, imu, win_t0, win_t1, win, alt_t, alt_h,
                      out_period_ns, out_t, out, hist_t, hist, work, shared_t, shared)


@njit(cache=True, nogil=True, _nrt=False)
def _run_block(mech, nav, clock, cal, calp, imu_t, imu, win_t0, win_t1, win, alt_t, alt_h,
               out_period_ns, out_t, out, hist_t, hist, work, shared_t, shared):
    """:func:`run_block` on its scratch arrays: ``work`` (WORK_SIZE), ``shared_t`` (2, int64, the
    increment that closed the last window: [start, end] ns, -2^62 for none) and ``shared`` (1, 6,
    its raw row).

    Compiled without numba's reference counting (``_nrt=False``; it allocates nothing: its scratch
    comes from :func:`run_block`).  With it, every helper inlined into the per-increment path
    (:func:`_advance`, the strapdown step) increments and decrements the count of each array it is
    handed, atomically, and numba's pruning of those pairs gives up where an array's last use lies
    in a branch (the altimeter fix, the solution row): measured on an AMD EPYC host, 60 % of the
    kernel's time (``perf record -e cpu-clock``), 189-194 ns a step for ``none`` with it and 81-91 ns
    without, the same results to the last bit.  :func:`_update_ekf`, which allocates, is compiled
    with it (callees inherit the flag unless they set it).
    """
    mode = int(calp[P_MODE])
    sensors = int(calp[P_SENSORS])
    k = 0
    ja = 0
    o = 0
    in_window = False
    first = 0
    last = -1
    win_ts = clock[T_NS]
    dth, dvv = work[S_DTH:S_DTH + 3], work[S_DVV:S_DVV + 3]
    zk, var_cls = work[S_ZK:S_ZK + 6], work[S_VAR_CLS:S_VAR_CLS + 6]
    use, bias_used = work[S_USE:S_USE + 6], work[S_BIAS_USED:S_BIAS_USED + 6]
    applied_used = work[S_APPLIED_USED:S_APPLIED_USED + est.APPLIED_SIZE]
    run_th, run_dv = work[S_RUN_TH:S_RUN_TH + 3], work[S_RUN_DV:S_RUN_DV + 3]
    ekf_applied = EKF0 + est.APPLIED
    # the increment that closed the last window, [start, end] ns, and its raw row: the next window
    # may start inside it; at the block's start, the last one of the history
    nh = len(hist)
    if nh >= 1:
        _keep_closing(shared_t, shared, hist_t[nh - 1], hist_t[nh], hist[nh - 1])
    # Windows that started before this block, applied from the history where it holds them.
    while k < len(win_t0) and win_t0[k] < clock[T_NS]:
        if not late_window_ok(mode, win_t0[k], win_t1[k], hist_t):
            if starts_in_last_increment(win_t0[k], hist_t):
                break  # opened from the history's last increment by the loop below
            cal[N_MISSED] += 1.0
            k += 1
            continue
        zk[:] = 0.0
        var_cls[:] = 0.0
        win_ts = clock[T_NS]
        _accumulate(zk, var_cls, calp, win_t0[k], win_t1[k], hist_t[0], hist_t[1:], hist, 0, len(hist))
        if win_t1[k] > clock[T_NS]:
            in_window = True  # completed in the loop below, from the block's first increment
            first = 0
            break
        use[:] = 0.0
        _update_filter(cal, calp, sensors, win, k, win_t0[k], win_t1[k], zk, var_cls, use)
        k += 1
    n = len(imu_t)
    i = 0
    while i < n:
        t_start = clock[T_NS]
        t_end = imu_t[i]
        dt = (t_end - t_start) * 1e-9
        if dt <= 0.0:
            i += 1
            continue
        late = (not in_window and k < len(win_t0) and shared_t[1] == t_start
                and shared_t[0] <= win_t0[k] < t_start)
        if late:
            # window k starts inside the increment that closed the one before: its share of that
            # increment first, pro rata
            zk[:] = 0.0
            var_cls[:] = 0.0
            _accumulate(zk, var_cls, calp, win_t0[k], win_t1[k], shared_t[0], shared_t[1:], shared, 0, 1)
            if win_t1[k] <= t_start:  # and ends in it too: complete, nothing of it left to integrate
                use[:] = 0.0
                if mode & EKF:
                    _update_ekf(cal, calp, sensors, win, k, win_t0[k], win_t1[k], zk, var_cls, use)
                else:
                    _update_filter(cal, calp, sensors, win, k, win_t0[k], win_t1[k], zk, var_cls, use)
                k += 1
                continue
        while not late and not in_window and k < len(win_t0) and win_t0[k] < t_start:
            cal[N_MISSED] += 1.0
            k += 1
        if late or (not in_window and k < len(win_t0) and t_end > win_t0[k]):
            in_window = True
            first = i
            win_ts = t_start
            if not late:
                zk[:] = 0.0
                var_cls[:] = 0.0
            last = _window_end(imu_t, first, win_t1[k]) if mode & WINDOW else -1
            if last >= 0:
                # The block holds the whole window: its bias sample and the filter update first.
                t0, t1 = win_t0[k], win_t1[k]
                for j in range(6):
                    use[j] = 0.0
                    bias_used[j] = cal[BIAS + j]
                _accumulate(zk, var_cls, calp, t0, t1, win_ts, imu_t, imu, first, last + 1)
                if mode & EKF:
                    for j in range(est.APPLIED_SIZE):  # (a slice copy would allocate)
                        applied_used[j] = cal[ekf_applied + j]
                    any_used = _update_ekf(cal, calp, sensors, win, k, t0, t1, zk, var_cls, use)
                else:
                    any_used = _update_filter(cal, calp, sensors, win, k, t0, t1, zk, var_cls, use)
                if any_used:
                    ja, o, ts_last = _integrate_window(mech, nav, clock, cal, mode, sensors, t0, t1, zk, use,
                                                       bias_used, applied_used, imu_t, imu, first, last,
                                                       alt_t, alt_h, ja, out_period_ns, out_t, out, o, dth,
                                                       dvv, run_th, run_dv)
                    _keep_closing(shared_t, shared, ts_last, imu_t[last], imu[last])
                    in_window = False
                    k += 1
                    i = last + 1
                    continue
                # no valid measurement: integrate on with the correction in force, close at ``last``
        if mode & EKF:
            est.correct(cal, ekf_applied, imu, i, dt, dth, dvv)
        else:
            for j in range(3):
                dth[j] = imu[i, j] - _correction(mode, sensors, j, cal[BIAS + j], dt)
                dvv[j] = imu[i, 3 + j] - _correction(mode, sensors, 3 + j, cal[BIAS + 3 + j], dt)
        ja, o = _advance(mech, nav, clock, cal, alt_t, alt_h, ja, t_end, dth, dvv, dt,
                         out_period_ns, out_t, out, o)
        i += 1
        if not (in_window and t_end >= win_t1[k]):
            continue
        in_window = False
        _keep_closing(shared_t, shared, t_start, t_end, imu[i - 1])
        if last >= 0:
            # a WINDOW-mode window already updated (no valid measurement) at its start
            last = -1
            k += 1
            continue
        # The window [t0, t1] is complete (modes without re-integration): classical integral, bias
        # sample, filter update, applied from the next increment on.
        t0, t1 = win_t0[k], win_t1[k]
        use[:] = 0.0
        _accumulate(zk, var_cls, calp, t0, t1, win_ts, imu_t, imu, first, i)
        _update_filter(cal, calp, sensors, win, k, t0, t1, zk, var_cls, use)
        k += 1
    return k, ja, o
