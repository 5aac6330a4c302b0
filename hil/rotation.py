"""Attitude representations: Euler angles, direction cosine matrices, quaternions.

Conventions (Groves 2013, Section 2.2):
- Euler angles (roll phi, pitch theta, heading psi), rad, the aerospace 3-2-1
  sequence: C_b^n = R_z(psi) R_y(theta) R_x(phi) resolves a body-axis vector
  (x forward, y right, z down) in local NED axes.
- Quaternions are scalar-first (w, x, y, z); ``q_nb`` rotates body to NED, so
  v^n = C(q_nb) v^b.  Products are Hamilton products.
- A rotation vector (rad) is the axis times the angle of a rotation.

Numba-compiled scalar kernels for the strapdown loop, numpy wrappers for arrays.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def euler_to_quat(roll, pitch, yaw, out):
    """Write q_nb (w, x, y, z) for Euler angles (rad) into ``out``."""
    cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    out[0] = cr * cp * cy + sr * sp * sy
    out[1] = sr * cp * cy - cr * sp * sy
    out[2] = cr * sp * cy + sr * cp * sy
    out[3] = cr * cp * sy - sr * sp * cy


@njit(cache=True)
def quat_to_euler(q, out):
    """Write Euler angles (roll, pitch, yaw), rad, of q_nb into ``out``."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    out[0] = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    s = 2.0 * (w * y - z * x)
    out[1] = math.asin(max(-1.0, min(1.0, s)))
    out[2] = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


@njit(cache=True, inline="always")
def euler_to_dcm_sc(sr, cr, sp, cp, sy, cy):
    """C_b^n for Euler angles as a row-major 9-tuple (no allocation), from the sines and cosines of
    roll, pitch and yaw (the caller has them: :mod:`hil.strapdown`'s EULER step carries them)."""
    return (cp * cy, sr * sp * cy - cr * sy, cr * sp * cy + sr * sy,
            cp * sy, sr * sp * sy + cr * cy, cr * sp * sy - sr * cy,
            -sp, sr * cp, cr * cp)


@njit(cache=True, inline="always")
def quat_to_dcm_t(w, x, y, z):
    """C(q) for q = (w, x, y, z) as a row-major 9-tuple (no allocation)."""
    return (w * w + x * x - y * y - z * z, 2.0 * (x * y - w * z), 2.0 * (x * z + w * y),
            2.0 * (x * y + w * z), w * w - x * x + y * y - z * z, 2.0 * (y * z - w * x),
            2.0 * (x * z - w * y), 2.0 * (y * z + w * x), w * w - x * x - y * y + z * z)


@njit(cache=True, inline="always")
def rotvec_to_quat_t(rx, ry, rz):
    """Quaternion (w, x, y, z) of a rotation vector (rad) as a 4-tuple (no allocation).

    Uses the series of sin(x/2)/x below 1e-4 rad, exact to double precision.
    """
    a2 = rx * rx + ry * ry + rz * rz
    if a2 < 1e-8:
        c = 1.0 - a2 / 8.0
        s = 0.5 - a2 / 48.0
    else:
        a = math.sqrt(a2)
        c = math.cos(0.5 * a)
        s = math.sin(0.5 * a) / a
    return c, s * rx, s * ry, s * rz


@njit(cache=True, inline="always")
def quat_mul_t(p0, p1, p2, p3, q0, q1, q2, q3):
    """Hamilton product p * q of two quaternions given by components, as a 4-tuple."""
    return (p0 * q0 - p1 * q1 - p2 * q2 - p3 * q3,
            p0 * q1 + p1 * q0 + p2 * q3 - p3 * q2,
            p0 * q2 - p1 * q3 + p2 * q0 + p3 * q1,
            p0 * q3 + p1 * q2 - p2 * q1 + p3 * q0)


def euler_to_dcm_v(roll, pitch, yaw):
    """C_b^n for arrays of Euler angles (rad); returns shape (..., 3, 3)."""
    roll, pitch, yaw = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (roll, pitch, yaw)))
    sr, cr = np.sin(roll), np.cos(roll)
    sp, cp = np.sin(pitch), np.cos(pitch)
    sy, cy = np.sin(yaw), np.cos(yaw)
    c = np.empty(roll.shape + (3, 3))
    c[..., 0, 0] = cp * cy
    c[..., 0, 1] = sr * sp * cy - cr * sy
    c[..., 0, 2] = cr * sp * cy + sr * sy
    c[..., 1, 0] = cp * sy
    c[..., 1, 1] = sr * sp * sy + cr * cy
    c[..., 1, 2] = cr * sp * sy - sr * cy
    c[..., 2, 0] = -sp
    c[..., 2, 1] = sr * cp
    c[..., 2, 2] = cr * cp
    return c


def quat_to_euler_v(q):
    """Euler angles (roll, pitch, yaw), rad, of quaternions q_nb with shape (..., 4)."""
    q = np.asarray(q, dtype=float)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1)


def small_angle_dcm(d_roll, d_pitch, d_yaw):
    """The misalignment matrix delta-R of the paper's eq. 14 for small angles (rad).

    delta-R = [[1, dpsi, -dtheta], [-dpsi, 1, dphi], [dtheta, -dphi, 1]]: it takes a
    vector in the classical sensor axes to the (misaligned) cold-atom sensor axes.
    """
    return np.array([
        [1.0, d_yaw, -d_pitch],
        [-d_yaw, 1.0, d_roll],
        [d_pitch, -d_roll, 1.0],
    ])
