"""The ``ekf`` calibration: a Kalman filter of the IMU's errors and the cold-atom sensor's misalignment.

The paper's calibration (eqs. 12-13, :mod:`hil.kernel`'s RUNNING and WINDOW modes) takes
classical minus cold-atom over a window as a bias sample.  That is right only when the
cold-atom sensor is aligned with the classical one: with a misalignment delta (eq. 14) the
cold-atom sensor reports R(delta) v instead of the true v, so on a level leg the comparison
holds g x delta on the horizontal accelerometer axes, which the bias filter learns as a false
bias (Wright et al. 2022, Section 5.2: at 0.01-0.02 deg the calibrated navigator is worse than
the uncalibrated one).  This filter estimates the misalignment beside the IMU's errors.

State x (27, constant apart from the biases' optional random walk; units in brackets):
    [0:3]   gyro bias b_g (rad/s)              [3:6]   accelerometer bias b_a (m/s^2)
    [6:9]   misalignment delta = (d_roll, d_pitch, d_yaw) of eq. 14 (rad), one rotation for both
            of the cold-atom sensor's instruments (:func:`hil.rotation.small_angle_dcm`)
    [9:18]  gyro scale-factor and non-orthogonality M_g, row-major (dimensionless)
    [18:27] accelerometer scale-factor and non-orthogonality M_a, row-major (dimensionless)
The IMU's model is :mod:`hil.imu_model`'s eqs. 3-4: a raw increment is (I + M) v + b dt + w for
the true increment v (body axes), so the navigator's best increment is A (raw - b dt) with
A = (I + M)^-1 (:func:`correct`).

Measurement (one per cold-atom window [t0, t1] of length T s, per valid instrument): the
classical raw integral c over the window (rad or m/s, body axes) and the cold-atom integral y
(the sensor's axes).  The full model (:func:`model`) is y = R(delta) A (c - b T) + noise,
with noise variance the classical noise over the window plus (sigma T)^2 of the cold-atom
sensor.  Its Jacobian (:func:`jacobian`) at the estimate, with u = A (c - b T):
    dy/db = -R A T;  dy/ddelta = [u x] (R(delta) u = u + u x delta exactly: eq. 14 is linear);
    dy/dM[i, j] = -(R A)[:, i] u_j.
Updates are the extended Kalman filter's, one measurement row at a time (:func:`update`).  After
each update the window is re-integrated, as the ``both`` mode does, its increments corrected so
that their sum is R(delta)^-1 y, the cold-atom integral turned back into the body axes with the
estimated misalignment (the cold-atom sensor is far less noisy over a window than the classical
IMU).  The biases' information comes only from the windows, each holding the classical noise over
T (aviation grade, density reading: 1e-6 rad against b_g T ~ 1e-8 rad), so the gyro biases are
learnt slowly on any route; the ``bound`` mode (the true errors, no uncertainty) shows what that
costs.

What is observable, when.  Over a window the measurement sees b T + M v - u x delta: the
biases and the misalignment separate only when v changes direction in the body frame.
- Straight and level: the rate is Earth plus transport rate (~7e-5 rad/s) and the specific
  force is -g along body z, both nearly fixed in the body frame, so (b_a_x, b_a_y) and
  (d_roll, d_pitch) through g x delta, b_a_z and M_a's z column, b_g and M_g through the
  near-constant rate are all confounded: the filter learns their sums (all the dead-time
  correction needs, had the cold-atom sensor been aligned) and splits them by their priors.
  The misalignment's sigma stays near its prior (:class:`hil.navigator.NavigatorConfig`'s
  ``misalignment_sigma_deg``) and the accelerometer biases are held back where the
  misalignment could explain the difference.
- A turn (yaw rate r ~ 0.005-0.01 rad/s, mostly about body z, with a y component r sin(bank)):
  the gyro comparison gains u x delta = r (d_pitch, -d_roll, 0) to first order, a hundred times
  the gyro bias, so d_roll and d_pitch become known within a few windows; d_yaw through the
  y component and the roll rate at the turn's entry.  Because eq. 14 gives the sensor one
  rotation, the misalignment learnt from the gyros then separates the accelerometer biases from
  g x delta for the rest of the flight.  M_g's z column is seen by the same turn.
- A climb or descent tilts the specific force in the body frame (pitch = flight-path angle)
  and makes M_a's x column and d_yaw (through f_x) observable.
The dynamic range of the cold-atom gyro (0.01 rad/s in the shipped scenarios) bounds the
turn rate: a calibration manoeuvre must stay inside it or its windows return null.

Array ``ekf`` (float64, ``SIZE``) holds the filter; :mod:`hil.kernel` keeps it inside its
``cal`` array from ``EKF0``:
    [X 0..26] the state; [P 27..755] its covariance (27 x 27, row-major);
    [APPLIED 756..779] what the dead-time correction uses: b_g, b_a, A_g (9), A_a (9);
    [RINV 780..788] R(delta)^-1 (9, row-major).
"""
from __future__ import annotations

import numpy as np
from numba import njit

NX = 27
BG, BA, MIS, MG, MA = 0, 3, 6, 9, 18
X, P, APPLIED, RINV = 0, 27, 27 + NX * NX, 27 + NX * NX + 24
SIZE = RINV + 9
APPLIED_SIZE = 24
STATE_NAMES = (tuple(f"gyro_bias_{a}" for a in "xyz") + tuple(f"accel_bias_{a}" for a in "xyz")
               + ("misalignment_roll", "misalignment_pitch", "misalignment_yaw")
               + tuple(f"gyro_m{i}{j}" for i in range(3) for j in range(3))
               + tuple(f"accel_m{i}{j}" for i in range(3) for j in range(3)))


def prior_sigma(gyro_bias, accel_bias, misalignment, gyro_scale, gyro_nonorth, accel_scale, accel_nonorth):
    """1-sigma (27,) of the state's prior from a datasheet: biases (rad/s, m/s^2), misalignment (rad)
    per axis, scale factors (diagonal of M) and non-orthogonalities (off-diagonal), dimensionless."""
    s = np.zeros(NX)
    s[BG:BG + 3] = gyro_bias
    s[BA:BA + 3] = accel_bias
    s[MIS:MIS + 3] = misalignment
    for base, scale, nonorth in ((MG, gyro_scale, gyro_nonorth), (MA, accel_scale, accel_nonorth)):
        m = np.full((3, 3), nonorth)
        np.fill_diagonal(m, scale)
        s[base:base + 9] = m.ravel()
    return s


def new_state(x0, sigma0) -> np.ndarray:
    """An ``ekf`` array with state ``x0`` (27,) and a diagonal covariance of 1-sigma ``sigma0`` (27,)."""
    ekf = np.zeros(SIZE)
    ekf[X:X + NX] = x0
    ekf[P:P + NX * NX] = np.diag(np.asarray(sigma0, float) ** 2).ravel()
    refresh(ekf)
    return ekf


def state_of_errors(gyro_bias, accel_bias, misalignment_dcm, gyro_matrix, accel_matrix) -> np.ndarray:
    """The true state (27,) of one realisation: biases, eq. 14's angles read back from delta-R
    (classical -> cold-atom axes, :func:`hil.rotation.small_angle_dcm`) and M = matrix - I."""
    x = np.zeros(NX)
    x[BG:BG + 3] = gyro_bias
    x[BA:BA + 3] = accel_bias
    d = np.asarray(misalignment_dcm)
    x[MIS:MIS + 3] = d[1, 2], d[2, 0], d[0, 1]
    x[MG:MG + 9] = (np.asarray(gyro_matrix) - np.eye(3)).ravel()
    x[MA:MA + 9] = (np.asarray(accel_matrix) - np.eye(3)).ravel()
    return x


def horizontal_error_variances(x, p, duty, f_body, w_body) -> tuple[float, float]:
    """What is left of the IMU's errors after calibration, as the navigator's error model wants it:
    the variance of the time-averaged accelerometer (m/s^2)^2 and gyro (rad/s)^2 error on a
    horizontal body axis (mean of x and y), from state ``x`` (27) and covariance ``p`` (27, 27), for a
    cold-atom duty cycle ``duty`` and body specific force ``f_body`` (m/s^2) and rate ``w_body`` (rad/s).

    In the dead time (1 - duty of the time) the increments carry b~ + M~ v (the estimation errors);
    in the windows, re-integrated onto R(delta^)^-1 y, they carry v x delta~ (eq. 14).  The averaged
    error J x~ has variance J P J'.  On a level leg the filter knows b - f x delta (what the
    comparison sees) far better than b or delta, and this sum is not the navigation error's
    combination, so an unobserved misalignment shows here as ~g sigma(delta)."""
    out = []
    for base_b, base_m, v in ((BA, MA, np.asarray(f_body, float)), (BG, MG, np.asarray(w_body, float))):
        var = 0.0
        for a in (0, 1):
            j = np.zeros(NX)
            j[base_b + a] = 1.0 - duty
            j[base_m + 3 * a:base_m + 3 * a + 3] = (1.0 - duty) * v
            # (v x delta)_a: a = 0 -> v1 d2 - v2 d1; a = 1 -> v2 d0 - v0 d2
            if a == 0:
                j[MIS + 2], j[MIS + 1] = duty * v[1], -duty * v[2]
            else:
                j[MIS], j[MIS + 2] = duty * v[2], -duty * v[0]
            var += float(j @ p @ j) / 2.0
        out.append(var)
    return out[0], out[1]


@njit(cache=True, inline="always")
def _inv3(m, out):
    """out = m^-1 for a 3x3 matrix (cofactors); both as 9 floats, row-major."""
    a, b, c, d, e, f, g, h, i = m[0], m[1], m[2], m[3], m[4], m[5], m[6], m[7], m[8]
    co0, co1, co2 = e * i - f * h, f * g - d * i, d * h - e * g
    det = a * co0 + b * co1 + c * co2
    out[0], out[1], out[2] = co0 / det, (c * h - b * i) / det, (b * f - c * e) / det
    out[3], out[4], out[5] = co1 / det, (a * i - c * g) / det, (c * d - a * f) / det
    out[6], out[7], out[8] = co2 / det, (b * g - a * h) / det, (a * e - b * d) / det


@njit(cache=True, inline="always")
def _misalignment_dcm(x, out):
    """eq. 14's delta-R from the state's angles (9 floats, row-major)."""
    dr, dp, dy = x[MIS], x[MIS + 1], x[MIS + 2]
    out[0], out[1], out[2] = 1.0, dy, -dp
    out[3], out[4], out[5] = -dy, 1.0, dr
    out[6], out[7], out[8] = dp, -dr, 1.0


@njit(cache=True)
def refresh(ekf):
    """Recompute APPLIED (b, A_g, A_a) and RINV from the state, after it changed."""
    m = np.empty(9)
    for s in range(2):
        base = MG if s == 0 else MA
        for q in range(9):
            m[q] = ekf[X + base + q] + (1.0 if q % 4 == 0 else 0.0)
        _inv3(m, ekf[APPLIED + 6 + 9 * s:APPLIED + 15 + 9 * s])
    for j in range(6):
        ekf[APPLIED + j] = ekf[X + j]
    _misalignment_dcm(ekf[X:X + NX], m)
    _inv3(m, ekf[RINV:RINV + 9])


@njit(cache=True, inline="always")
def correct(arr, off, imu, i, dt, dth, dv):
    """The best increments from raw row ``i`` of ``imu`` over ``dt`` s: A (raw - b dt) per instrument,
    with b_g, b_a, A_g, A_a read from ``arr[off:off + APPLIED_SIZE]`` (an APPLIED block); results in
    ``dth`` (rad) and ``dv`` (m/s)."""
    for r in range(3):
        sg = 0.0
        sa = 0.0
        for c in range(3):
            sg += arr[off + 6 + 3 * r + c] * (imu[i, c] - arr[off + c] * dt)
            sa += arr[off + 15 + 3 * r + c] * (imu[i, 3 + c] - arr[off + 3 + c] * dt)
        dth[r] = sg
        dv[r] = sa


@njit(cache=True, inline="always")
def _instrument(x, c, tw, s, a, u):
    """For instrument ``s`` (0 gyro, 1 accelerometer): ``a`` = A = (I + M)^-1 (9, row-major) and
    ``u`` = A (c - b T) (3), the window's true integral as the state explains it."""
    base = MG if s == 0 else MA
    m = np.empty(9)
    for q in range(9):
        m[q] = x[base + q] + (1.0 if q % 4 == 0 else 0.0)
    _inv3(m, a)
    for r in range(3):
        acc = 0.0
        for k in range(3):
            acc += a[3 * r + k] * (c[3 * s + k] - x[3 * s + k] * tw)
        u[r] = acc


@njit(cache=True)
def model(x, c, tw, out):
    """The full measurement model: ``out`` (6) = R(delta) A (c - b T) per instrument, the predicted
    cold-atom integrals (rad, m/s; sensor axes) for the classical raw integrals ``c`` (6; body axes)
    over a window of ``tw`` s, at state ``x`` (27)."""
    a = np.empty(9)
    rm = np.empty(9)
    u = np.empty(3)
    _misalignment_dcm(x, rm)
    for s in range(2):
        _instrument(x, c, tw, s, a, u)
        for r in range(3):
            out[3 * s + r] = rm[3 * r] * u[0] + rm[3 * r + 1] * u[1] + rm[3 * r + 2] * u[2]


@njit(cache=True)
def jacobian(x, c, tw, h):
    """``h`` (6, 27) = d model / d x at ``x`` (see the module docstring for its three blocks)."""
    a = np.empty(9)
    rm = np.empty(9)
    ra = np.empty(9)
    u = np.empty(3)
    _misalignment_dcm(x, rm)
    h[:, :] = 0.0
    for s in range(2):
        base = MG if s == 0 else MA
        _instrument(x, c, tw, s, a, u)
        for r in range(3):
            for k in range(3):
                ra[3 * r + k] = rm[3 * r] * a[k] + rm[3 * r + 1] * a[3 + k] + rm[3 * r + 2] * a[6 + k]
        for r in range(3):
            row = 3 * s + r
            for k in range(3):
                h[row, 3 * s + k] = -ra[3 * r + k] * tw
                for j in range(3):
                    h[row, base + 3 * k + j] = -ra[3 * r + k] * u[j]
        # [u x] delta = u x delta
        h[3 * s, MIS + 1], h[3 * s, MIS + 2] = -u[2], u[1]
        h[3 * s + 1, MIS], h[3 * s + 1, MIS + 2] = u[2], -u[0]
        h[3 * s + 2, MIS], h[3 * s + 2, MIS + 1] = -u[1], u[0]


@njit(cache=True)
def predict(ekf, q, elapsed):
    """Random walk of the biases over ``elapsed`` s: P[j, j] += q[j] elapsed, ``q`` (6) in units^2/s."""
    for j in range(6):
        ekf[P + j * NX + j] += q[j] * elapsed


@njit(cache=True)
def update(ekf, c, y, var, tw, use):
    """One window's update: classical raw integrals ``c`` (6), cold-atom integrals ``y`` (6),
    measurement noise variances ``var`` (6; rad^2, (m/s)^2), window ``tw`` s; rows where
    ``use`` (6) > 0.5 enter.  The extended Kalman filter's update with the model linearised once
    at the prior estimate, the rows (independent noise) taken one at a time: for each,
    s = h' P h + var, k = P h / s, x += k (residual - h' (x - x_prior)), P -= (P h)(P h)' / s,
    which keeps P symmetric; then :func:`refresh`."""
    hf = np.zeros((6, NX))
    yp = np.zeros(6)
    x0 = ekf[X:X + NX].copy()
    jacobian(x0, c, tw, hf)
    model(x0, c, tw, yp)
    ph = np.empty(NX)
    nz = np.empty(NX, np.int64)
    any_row = False
    for row in range(6):
        if use[row] <= 0.5:
            continue
        any_row = True
        innov = y[row] - yp[row]
        m = 0
        for q in range(NX):
            if hf[row, q] != 0.0:  # a row depends on 14 of the 27 states: its instrument's
                nz[m] = q          # bias and M, two misalignment angles
                m += 1
                innov -= hf[row, q] * (ekf[X + q] - x0[q])
        s = var[row]
        for q in range(NX):
            acc = 0.0
            for t in range(m):
                acc += ekf[P + q * NX + nz[t]] * hf[row, nz[t]]
            ph[q] = acc
        for t in range(m):
            s += hf[row, nz[t]] * ph[nz[t]]
        if not s > 0.0:
            continue
        for q in range(NX):
            ekf[X + q] += ph[q] / s * innov
        for q in range(NX):
            f = ph[q] / s
            for k in range(q, NX):
                v = ekf[P + q * NX + k] - f * ph[k]
                ekf[P + q * NX + k] = v
                ekf[P + k * NX + q] = v
    if any_row:
        refresh(ekf)


@njit(cache=True)
def body_integral(ekf, y, out):
    """The cold-atom integrals ``y`` (6; sensor axes) turned into the body axes with the estimated
    misalignment: ``out`` = R(delta)^-1 y per instrument (rad, m/s)."""
    for s in range(2):
        for r in range(3):
            out[3 * s + r] = (ekf[RINV + 3 * r] * y[3 * s] + ekf[RINV + 3 * r + 1] * y[3 * s + 1]
                              + ekf[RINV + 3 * r + 2] * y[3 * s + 2])
