"""WGS-84 Earth model: ellipsoid, radii of curvature, normal gravity, frame rates.

Implements the Earth quantities of Wright et al. 2022, Section 4.3 (eqs. 5-7),
with the standard forms of Groves, *Principles of GNSS, Inertial, and
Multisensor Integrated Navigation Systems*, 2nd ed. (2013), Sections 2.4 and 2.4.7:

- WGS-84 semi-major axis a = 6378137.0 m and semi-minor axis b = 6356752.314245 m,
  first eccentricity squared e^2 = 1 - b^2/a^2.  (The paper prints
  e^2 = (a - b)^2 / a^2, a typographical slip: that is the flattening squared.)
- Meridian and transverse radii of curvature R_N, R_E (m).
- Somigliana normal gravity on the ellipsoid with the WGS-84 free-air height
  correction (Groves eq. 2.134), m/s^2, pointing down the ellipsoid normal.
- Earth rate and transport rate resolved in local NED axes (rad/s).
- Geodetic (lat, lon in rad, h in m) <-> ECEF (m) <-> local NED (m) conversions.

All functions are numba-compiled so the hot navigation loop can call them; they
accept scalars; ``radii`` and ``gravity`` accept numpy arrays too.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

A = 6378137.0
"""WGS-84 semi-major (equatorial) axis, m."""
B = 6356752.314245
"""WGS-84 semi-minor (polar) axis, m."""
E2 = 1.0 - (B * B) / (A * A)
"""First eccentricity squared, dimensionless (6.69437999e-3)."""
F = (A - B) / A
"""Flattening, dimensionless."""
OMEGA_IE = 7.2921159e-5
"""Earth rotation rate, rad/s (the paper's value)."""
GM = 3.986004418e14
"""WGS-84 Earth gravitational constant, m^3/s^2."""
GAMMA_E = 9.7803253359
"""Somigliana normal gravity at the equator, m/s^2 (WGS-84)."""
GAMMA_P = 9.8321849378
"""Somigliana normal gravity at the poles, m/s^2 (WGS-84)."""
K_SOMIGLIANA = (B * GAMMA_P) / (A * GAMMA_E) - 1.0
"""Somigliana's constant k = b*gamma_p / (a*gamma_e) - 1, dimensionless."""
M_GRAV = OMEGA_IE * OMEGA_IE * A * A * B / GM
"""The WGS-84 gravity ratio m = omega^2 a^2 b / GM, dimensionless."""


@njit(cache=True)
def radii(lat):
    """Meridian and transverse radii of curvature at geodetic latitude ``lat`` (rad).

    Returns (R_N, R_E) in m: R_N = a(1-e^2)/(1-e^2 sin^2 lat)^(3/2) (north-south),
    R_E = a/sqrt(1-e^2 sin^2 lat) (east-west, the prime vertical).
    """
    s = np.sin(lat)
    d = 1.0 - E2 * s * s
    sd = np.sqrt(d)
    return A * (1.0 - E2) / (d * sd), A / sd


@njit(cache=True)
def gravity(lat, h):
    """Normal gravity magnitude (m/s^2) at latitude ``lat`` (rad) and ellipsoidal height ``h`` (m).

    Somigliana's closed formula on the ellipsoid,
    g0 = gamma_e (1 + k sin^2 lat) / sqrt(1 - e^2 sin^2 lat),
    then the WGS-84 second-order free-air correction (Groves 2013, eq. 2.134):
    g = g0 [1 - 2h/a (1 + f + m - 2 f sin^2 lat) + 3 h^2 / a^2].
    The vector points along +D of the local NED frame.
    """
    s2 = np.sin(lat) ** 2
    g0 = GAMMA_E * (1.0 + K_SOMIGLIANA * s2) / np.sqrt(1.0 - E2 * s2)
    return g0 * (1.0 - 2.0 * h / A * (1.0 + F + M_GRAV - 2.0 * F * s2) + 3.0 * h * h / (A * A))


@njit(cache=True, inline="always")
def radii_gravity(sin_lat, h):
    """(R_N, R_E, g) in (m, m, m/s^2) from sin(latitude) and height (m): :func:`radii` and
    :func:`gravity` sharing one sine, for the navigation loop."""
    s2 = sin_lat * sin_lat
    d = 1.0 - E2 * s2
    sd = math.sqrt(d)
    g0 = GAMMA_E * (1.0 + K_SOMIGLIANA * s2) / sd
    g = g0 * (1.0 - 2.0 * h / A * (1.0 + F + M_GRAV - 2.0 * F * s2) + 3.0 * h * h / (A * A))
    return A * (1.0 - E2) / (d * sd), A / sd, g


@njit(cache=True)
def transport_rate_ned(lat, h, vn, ve, out):
    """Transport rate omega_en^n, rad/s, from NED velocity (m/s) at (lat rad, h m): paper eq. 7."""
    rn, re = radii(lat)
    out[0] = ve / (re + h)
    out[1] = -vn / (rn + h)
    out[2] = -ve * math.tan(lat) / (re + h)


def geodetic_to_ecef(lat, lon, h):
    """Geodetic latitude, longitude (rad) and height (m) to ECEF x, y, z (m). Accepts arrays."""
    lat = np.asarray(lat, dtype=float)
    lon = np.asarray(lon, dtype=float)
    h = np.asarray(h, dtype=float)
    re = A / np.sqrt(1.0 - E2 * np.sin(lat) ** 2)
    x = (re + h) * np.cos(lat) * np.cos(lon)
    y = (re + h) * np.cos(lat) * np.sin(lon)
    z = (re * (1.0 - E2) + h) * np.sin(lat)
    return np.stack([x, y, z], axis=-1)


def ecef_to_geodetic(xyz):
    """ECEF x, y, z (m, shape (..., 3)) to geodetic (lat rad, lon rad, h m).

    Iterates Bowring's formula to convergence (sub-millimetre after three passes
    anywhere near the Earth's surface).
    """
    xyz = np.asarray(xyz, dtype=float)
    x, y, z = xyz[..., 0], xyz[..., 1], xyz[..., 2]
    lon = np.arctan2(y, x)
    p = np.hypot(x, y)
    lat = np.arctan2(z, p * (1.0 - E2))
    for _ in range(6):
        re = A / np.sqrt(1.0 - E2 * np.sin(lat) ** 2)
        h = p / np.cos(lat) - re
        lat = np.arctan2(z, p * (1.0 - E2 * re / (re + h)))
    re = A / np.sqrt(1.0 - E2 * np.sin(lat) ** 2)
    h = p / np.cos(lat) - re
    return lat, lon, h


def ecef_to_ned_matrix(lat, lon):
    """Rotation matrix C_e^n (3x3) that resolves an ECEF vector in local NED axes at (lat, lon) rad."""
    sl, cl = math.sin(lat), math.cos(lat)
    so, co = math.sin(lon), math.cos(lon)
    return np.array([
        [-sl * co, -sl * so, cl],
        [-so, co, 0.0],
        [-cl * co, -cl * so, -sl],
    ])


def geodetic_to_ned(lat, lon, h, lat0, lon0, h0):
    """Position(s) (lat, lon rad, h m) as local NED offsets (m) from the origin (lat0, lon0, h0)."""
    d = geodetic_to_ecef(lat, lon, h) - geodetic_to_ecef(lat0, lon0, h0)
    return d @ ecef_to_ned_matrix(lat0, lon0).T


def ned_to_geodetic(ned, lat0, lon0, h0):
    """Local NED offsets (m, shape (..., 3)) from (lat0, lon0, h0) back to geodetic (lat, lon, h)."""
    xyz = geodetic_to_ecef(lat0, lon0, h0) + np.asarray(ned, dtype=float) @ ecef_to_ned_matrix(lat0, lon0)
    return ecef_to_geodetic(xyz)


def horizontal_error(lat, lon, h, lat_true, lon_true):
    """Horizontal position error (m) between estimated and true positions (rad, m); arrays allowed.

    North and east components use the radii of curvature at the true latitude,
    exact to far below a millimetre for errors of kilometres.
    """
    lat_true = np.asarray(lat_true, dtype=float)
    s = np.sin(lat_true)
    d = 1.0 - E2 * s * s
    rn = A * (1.0 - E2) / (d * np.sqrt(d))
    re = A / np.sqrt(d)
    dn = (np.asarray(lat) - lat_true) * (rn + h)
    dlon = (np.asarray(lon) - np.asarray(lon_true) + np.pi) % (2 * np.pi) - np.pi
    de = dlon * (re + h) * np.cos(lat_true)
    return np.hypot(dn, de)
