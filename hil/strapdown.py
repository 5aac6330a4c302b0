"""The strapdown navigation equations: both mechanisations, one step each.

This module is the one place where IMU increments become position, velocity and
attitude.  Two mechanisations in the local NED frame share one state layout:

``EULER`` — Wright et al. 2022, Section 4.3, eqs. 5-11, as printed: the specific
force sample f = dv/dt is resolved in NED with the current Euler angles, gravity
is added (eq. 5), Coriolis and transport terms removed (eqs. 6-7), velocity and
NED position integrated to first and second order, the body rate corrected for
Earth and transport rate (eq. 8) and turned into Euler-angle rates (eqs. 9-11,
with the paper's typographical slip in eq. 11 corrected to the standard
d(phi)/dt = w1 + (w2 sin phi + w3 cos phi) tan theta), integrated to first order.

``QUATERNION`` — the default: a quaternion attitude update with the two-sample
(previous-cycle) coning correction, velocity update with rotation and sculling
compensation and a mid-interval Coriolis term, trapezoidal position update
(Savage, *Strapdown Analytics*, 2000, and "Strapdown inertial navigation
integration algorithm design", J. Guid. Control Dyn. 21(1-2), 1998; Groves 2013,
Sections 5.4-5.5).

State vector ``nav`` (float64, length ``NAV_SIZE``):
    [LAT, LON] geodetic latitude, longitude, rad; [H] ellipsoidal height, m;
    [VN, VE, VD] velocity over the Earth in NED, m/s;
    [QW..QZ] attitude quaternion q_nb (body -> NED);
    [ROLL, PITCH, YAW] Euler angles, rad: the attitude state of the EULER
    mechanisation, [QW..QZ] that of the QUATERNION one; :func:`sync_attitude`
    brings the other representation up to date when a solution is read;
    [PDT0..PDT2], [PDV0..PDV2] previous increments (rad, m/s) for coning and
    sculling; [HAVE_PREV] 1.0 once a previous increment exists;
    [TRIG0..TRIG0+7] the EULER step's sines and cosines of latitude, roll, pitch and yaw
    (sin, cos pairs, dimensionless), valid at the angles in [TRIG_AT..TRIG_AT+3] (rad), and
    [TRIG_AGE] the steps since they were last taken exactly (see :func:`step_euler`).
Increments: ``dtheta`` (rad) and ``dv`` (m/s), body axes (x fwd, y right, z down),
over an interval ``dt`` (s).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

from hil.earth import OMEGA_IE, radii_gravity
from hil.rotation import euler_to_dcm_sc, euler_to_quat, quat_to_euler, quat_mul_t, quat_to_dcm_t, rotvec_to_quat_t

EULER = 0
QUATERNION = 1
MECHANISATIONS = {"euler": EULER, "quaternion": QUATERNION}

LAT, LON, H, VN, VE, VD = 0, 1, 2, 3, 4, 5
QW, QX, QY, QZ = 6, 7, 8, 9
ROLL, PITCH, YAW = 10, 11, 12
PDT0, PDV0 = 13, 16
HAVE_PREV = 19
TRIG0, TRIG_AT, TRIG_AGE = 20, 28, 32
NAV_SIZE = 33
TRIG_EXACT_EVERY = 1024
"""The EULER step takes its sines and cosines exactly at least this often (steps), and follows them
by the angle's change in between (:func:`_turn`)."""
TRIG_TURN_MAX = 1e-2
"""Largest change of an angle in one step (rad) that :func:`_turn` follows; past it, exact."""


def initial_state(lat, lon, h, vel_ned, roll, pitch, yaw):
    """A ``nav`` state vector from position (rad, m), NED velocity (m/s) and Euler angles (rad)."""
    nav = np.zeros(NAV_SIZE)
    nav[LAT], nav[LON], nav[H] = lat, lon, h
    nav[VN:VD + 1] = vel_ned
    nav[ROLL], nav[PITCH], nav[YAW] = roll, pitch, yaw
    euler_to_quat(roll, pitch, yaw, nav[QW:QZ + 1])
    nav[TRIG_AGE] = TRIG_EXACT_EVERY  # no sines and cosines yet: the first EULER step takes them
    return nav


@njit(cache=True, inline="always")
def _wrap_pi(a):
    """Angle (rad) wrapped to [-pi, pi): (a + pi) mod 2 pi - pi, the remainder taken only when
    a + pi lies outside [0, 2 pi) (inside it the remainder is a + pi itself, exactly)."""
    x = a + math.pi
    if 0.0 <= x < 2.0 * math.pi:
        return x - math.pi
    return x % (2.0 * math.pi) - math.pi


@njit(cache=True, inline="always")
def _turn(s, c, d, a):
    """Sine and cosine of an angle that was changed by ``d`` (rad) to ``a`` (rad), from its old
    sine ``s`` and cosine ``c``: the angle-sum formulas with sin d and cos d from their series to
    d^5 and d^6, whose truncation (|d|^7/5040 = 2e-18, |d|^8/40320 at |d| = :data:`TRIG_TURN_MAX`)
    lies below half a double's last bit at 1 (5.6e-17); a larger change takes sin a and cos a
    exactly."""
    if abs(d) > TRIG_TURN_MAX:
        return math.sin(a), math.cos(a)
    d2 = d * d
    sd = d * (1.0 - d2 / 6.0 * (1.0 - d2 / 20.0))
    cd = 1.0 - 0.5 * d2 * (1.0 - d2 / 12.0 * (1.0 - d2 / 30.0))
    return s * cd + c * sd, c * cd - s * sd


@njit(cache=True, inline="always")
def _rotate(c00, c01, c02, c10, c11, c12, c20, c21, c22, x, y, z):
    """The body vector (x, y, z) in NED through the body-to-NED matrix given row by row."""
    return (c00 * x + c01 * y + c02 * z, c10 * x + c11 * y + c12 * z, c20 * x + c21 * y + c22 * z)


@njit(cache=True, inline="always")
def _earth_and_transport_rates(vn, ve, h, sl, cl, rn, re):
    """Eq. 7: Earth rate (north, down) and transport rate (north, east, down) in NED, rad/s, from the
    velocity (m/s), height (m), sin and cos of latitude and the meridian and transverse radii (m)."""
    return (OMEGA_IE * cl, -OMEGA_IE * sl, ve / (re + h), -vn / (rn + h), -ve * (sl / cl) / (re + h))


@njit(cache=True, inline="always")
def _position_terms(nav):
    """From the state: latitude (rad), height (m), velocity north, east, down (m/s), sin and cos of
    latitude, meridian and transverse radii (m) and gravity (m/s^2) there."""
    lat, h = nav[LAT], nav[H]
    sl = math.sin(lat)
    rn, re, g = radii_gravity(sl, h)
    return lat, h, nav[VN], nav[VE], nav[VD], sl, math.cos(lat), rn, re, g


@njit(cache=True, inline="always")
def step_euler(nav, dtheta, dv, dt):
    """Advance ``nav`` by one IMU interval with the paper's Euler mechanisation (eqs. 5-11).

    The sines and cosines of latitude, roll, pitch and yaw are carried in ``nav`` from step to
    step, turned by each angle's change (:func:`_turn`: a few multiplications where sin and cos
    are most of the step's cost), and taken exactly every :data:`TRIG_EXACT_EVERY` steps, at the
    first step, and whenever an angle is not the one they were carried to (set from outside).
    Between exact takes they drift from sin and cos of the angle by rounding alone: about 2 ulp
    (4.4e-16) per step at most, 4.5e-13 over :data:`TRIG_EXACT_EVERY` steps if every rounding went
    the same way (1.0e-13 at most over the paper's flight with an aviation-grade IMU,
    ``tests/test_strapdown.py``): over that flight the solution moves by 1e-6 m and 2e-13 rad
    against the step that takes them exactly every time.
    """
    lat, h, vn, ve, vd = nav[LAT], nav[H], nav[VN], nav[VE], nav[VD]
    r, p, y = nav[ROLL], nav[PITCH], nav[YAW]
    age = nav[TRIG_AGE]
    if (age >= TRIG_EXACT_EVERY or lat != nav[TRIG_AT] or r != nav[TRIG_AT + 1] or p != nav[TRIG_AT + 2]
            or y != nav[TRIG_AT + 3]):
        sl, cl = math.sin(lat), math.cos(lat)
        sr, cr = math.sin(r), math.cos(r)
        sp, cp = math.sin(p), math.cos(p)
        sy, cy = math.sin(y), math.cos(y)
        age = 0.0
    else:
        sl, cl = nav[TRIG0], nav[TRIG0 + 1]
        sr, cr = nav[TRIG0 + 2], nav[TRIG0 + 3]
        sp, cp = nav[TRIG0 + 4], nav[TRIG0 + 5]
        sy, cy = nav[TRIG0 + 6], nav[TRIG0 + 7]
    rn, re, g = radii_gravity(sl, h)
    c00, c01, c02, c10, c11, c12, c20, c21, c22 = euler_to_dcm_sc(sr, cr, sp, cp, sy, cy)
    fx, fy, fz = dv[0] / dt, dv[1] / dt, dv[2] / dt
    wx, wy, wz = dtheta[0] / dt, dtheta[1] / dt, dtheta[2] / dt
    fn, fe, fd = _rotate(c00, c01, c02, c10, c11, c12, c20, c21, c22, fx, fy, fz)
    wie_n, wie_d, wen_n, wen_e, wen_d = _earth_and_transport_rates(vn, ve, h, sl, cl, rn, re)
    # eqs. 5-6: a = f^n + g - (2 w_ie + w_en) x v
    ox, oy, oz = 2.0 * wie_n + wen_n, wen_e, 2.0 * wie_d + wen_d
    an = fn - (oy * vd - oz * ve)
    ae = fe - (oz * vn - ox * vd)
    ad = fd + g - (ox * ve - oy * vn)
    # Velocity and NED position, then back to latitude, longitude, height.
    dn = vn * dt + 0.5 * an * dt * dt
    de = ve * dt + 0.5 * ae * dt * dt
    dd = vd * dt + 0.5 * ad * dt * dt
    nav[VN] = vn + an * dt
    nav[VE] = ve + ae * dt
    nav[VD] = vd + ad * dt
    new_lat = lat + dn / (rn + h)
    nav[LAT] = new_lat
    nav[LON] = nav[LON] + de / ((re + h) * cl)
    nav[H] = h - dd
    # eq. 8: body rate relative to NED, w_nb^b = w_ib^b - C_n^b (w_ie + w_en)
    win_n, win_e, win_d = wie_n + wen_n, wen_e, wie_d + wen_d
    w1 = wx - (c00 * win_n + c10 * win_e + c20 * win_d)
    w2 = wy - (c01 * win_n + c11 * win_e + c21 * win_d)
    w3 = wz - (c02 * win_n + c12 * win_e + c22 * win_d)
    # eqs. 9-11: Euler-angle rates, integrated to first order.
    tp = sp / cp
    yaw_rate = (w2 * sr + w3 * cr) / cp
    pitch_rate = w2 * cr - w3 * sr
    roll_rate = w1 + (w2 * sr + w3 * cr) * tp
    x_r = r + roll_rate * dt
    new_p = p + pitch_rate * dt
    x_y = y + yaw_rate * dt
    new_r, new_y = _wrap_pi(x_r), _wrap_pi(x_y)
    nav[ROLL], nav[PITCH], nav[YAW] = new_r, new_p, new_y
    # the sines and cosines at the new angles (the wrap by 2 pi changes neither)
    nav[TRIG0], nav[TRIG0 + 1] = _turn(sl, cl, new_lat - lat, new_lat)
    nav[TRIG0 + 2], nav[TRIG0 + 3] = _turn(sr, cr, x_r - r, new_r)
    nav[TRIG0 + 4], nav[TRIG0 + 5] = _turn(sp, cp, new_p - p, new_p)
    nav[TRIG0 + 6], nav[TRIG0 + 7] = _turn(sy, cy, x_y - y, new_y)
    nav[TRIG_AT], nav[TRIG_AT + 1], nav[TRIG_AT + 2], nav[TRIG_AT + 3] = new_lat, new_r, new_p, new_y
    nav[TRIG_AGE] = age + 1.0


@njit(cache=True, inline="always")
def step_quaternion(nav, dtheta, dv, dt):
    """Advance ``nav`` by one IMU interval with the coning/sculling quaternion mechanisation."""
    lat, h, vn, ve, vd, sl, cl, rn, re, g = _position_terms(nav)
    a0, a1, a2 = dtheta[0], dtheta[1], dtheta[2]
    v0, v1, v2 = dv[0], dv[1], dv[2]
    if nav[HAVE_PREV] > 0.0:
        p0, p1, p2 = nav[PDT0], nav[PDT0 + 1], nav[PDT0 + 2]
        u0, u1, u2 = nav[PDV0], nav[PDV0 + 1], nav[PDV0 + 2]
    else:
        p0, p1, p2 = a0, a1, a2
        u0, u1, u2 = v0, v1, v2
    # Coning: alpha = dtheta + (1/12) dtheta_prev x dtheta.
    r0 = a0 + (p1 * a2 - p2 * a1) / 12.0
    r1 = a1 + (p2 * a0 - p0 * a2) / 12.0
    r2 = a2 + (p0 * a1 - p1 * a0) / 12.0
    # Rotation (1/2 dtheta x dv) and sculling (1/12)(dtheta_prev x dv + dv_prev x dtheta).
    b0 = v0 + 0.5 * (a1 * v2 - a2 * v1) + ((p1 * v2 - p2 * v1) + (u1 * a2 - u2 * a1)) / 12.0
    b1 = v1 + 0.5 * (a2 * v0 - a0 * v2) + ((p2 * v0 - p0 * v2) + (u2 * a0 - u0 * a2)) / 12.0
    b2 = v2 + 0.5 * (a0 * v1 - a1 * v0) + ((p0 * v1 - p1 * v0) + (u0 * a1 - u1 * a0)) / 12.0
    c00, c01, c02, c10, c11, c12, c20, c21, c22 = quat_to_dcm_t(nav[QW], nav[QX], nav[QY], nav[QZ])
    sn, se, sd = _rotate(c00, c01, c02, c10, c11, c12, c20, c21, c22, b0, b1, b2)
    wie_n, wie_d, wen_n, wen_e, wen_d = _earth_and_transport_rates(vn, ve, h, sl, cl, rn, re)
    z0, z1, z2 = (wie_n + wen_n) * dt, wen_e * dt, (wie_d + wen_d) * dt
    # Navigation-frame rotation over the interval: dv^n -= 1/2 zeta x dv^n.
    sn2 = sn - 0.5 * (z1 * sd - z2 * se)
    se2 = se - 0.5 * (z2 * sn - z0 * sd)
    sd2 = sd - 0.5 * (z0 * se - z1 * sn)
    ox, oy, oz = 2.0 * wie_n + wen_n, wen_e, 2.0 * wie_d + wen_d
    # Coriolis and gravity at the extrapolated mid-interval velocity.
    mn = vn + 0.5 * (sn2 - (oy * vd - oz * ve) * dt)
    me = ve + 0.5 * (se2 - (oz * vn - ox * vd) * dt)
    md = vd + 0.5 * (sd2 + (g - (ox * ve - oy * vn)) * dt)
    nvn = vn + sn2 - (oy * md - oz * me) * dt
    nve = ve + se2 - (oz * mn - ox * md) * dt
    nvd = vd + sd2 + (g - (ox * me - oy * mn)) * dt
    nav[LAT] = lat + 0.5 * (vn + nvn) * dt / (rn + h)
    nav[LON] = nav[LON] + 0.5 * (ve + nve) * dt / ((re + h) * cl)
    nav[H] = h - 0.5 * (vd + nvd) * dt
    nav[VN], nav[VE], nav[VD] = nvn, nve, nvd
    # Attitude: q(k) = q(-zeta) * q(k-1) * q(alpha), renormalised.
    b0, b1, b2, b3 = rotvec_to_quat_t(r0, r1, r2)
    t0, t1, t2, t3 = quat_mul_t(nav[QW], nav[QX], nav[QY], nav[QZ], b0, b1, b2, b3)
    n0, n1, n2, n3 = rotvec_to_quat_t(-z0, -z1, -z2)
    q0, q1, q2, q3 = quat_mul_t(n0, n1, n2, n3, t0, t1, t2, t3)
    norm = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
    nav[QW], nav[QX], nav[QY], nav[QZ] = q0 / norm, q1 / norm, q2 / norm, q3 / norm
    nav[PDT0], nav[PDT0 + 1], nav[PDT0 + 2] = a0, a1, a2
    nav[PDV0], nav[PDV0 + 1], nav[PDV0 + 2] = v0, v1, v2
    nav[HAVE_PREV] = 1.0


@njit(cache=True)
def sync_attitude(mechanisation, nav):
    """Make the representation the mechanisation does not integrate equal to the one it does."""
    if mechanisation == EULER:
        euler_to_quat(nav[ROLL], nav[PITCH], nav[YAW], nav[QW:QZ + 1])
    else:
        quat_to_euler(nav[QW:QZ + 1], nav[ROLL:YAW + 1])


@njit(cache=True, inline="always")
def step(mechanisation, nav, dtheta, dv, dt):
    """Advance ``nav`` by one interval of ``dt`` s with the chosen mechanisation (EULER or QUATERNION)."""
    if mechanisation == EULER:
        step_euler(nav, dtheta, dv, dt)
    else:
        step_quaternion(nav, dtheta, dv, dt)
