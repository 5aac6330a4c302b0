"""The navigator's own estimate of its horizontal error: a Schuler-loop covariance model.

Per horizontal axis, the standard linear INS error model with the vertical held
(Titterton & Weston, *Strapdown Inertial Navigation Technology*, 2nd ed., 2004,
Section 12.3; Groves 2013, Section 14.2.4):

    d(dr)/dt = dv,   d(dv)/dt = -g phi + b_a + w_a,   d(phi)/dt = dv / R + eps + w_g,
    b_a, eps constant,

with position error dr (m), velocity error dv (m/s), tilt phi (rad), accelerometer
bias b_a (m/s^2) and gyro bias eps (rad/s), white noises of density the
velocity and angle random walks.  The covariance is propagated exactly (matrix
exponential, Van Loan's method for the noise) on a fixed step; the biases'
variances come from the calibration filter, so calibration visibly tightens
the reported accuracy.  sigma_h = sqrt(2) sigma_axis (two identical axes).
"""
from __future__ import annotations

import numpy as np
from scipy.linalg import expm

from hil import earth


class HorizontalErrorModel:
    """Propagates the 5-state error covariance of one horizontal axis.

    lat_rad, h_m: where the radius and gravity are taken; vrw m/s^2/sqrt(Hz) and
    arw rad/s/sqrt(Hz): white-noise densities; accel_bias m/s^2 and gyro_bias
    rad/s: initial 1-sigma of the biases; step_s: propagation step (s).
    """

    def __init__(self, lat_rad: float, h_m: float, vrw: float, arw: float, accel_bias: float, gyro_bias: float,
                 step_s: float = 1.0):
        rn, re = earth.radii(lat_rad)
        r = float(np.sqrt(rn * re) + h_m)
        g = float(earth.gravity(lat_rad, h_m))
        f = np.zeros((5, 5))
        f[0, 1] = 1.0
        f[1, 2], f[1, 3] = -g, 1.0
        f[2, 1], f[2, 4] = 1.0 / r, 1.0
        q = np.zeros((5, 5))
        q[1, 1], q[2, 2] = vrw ** 2, arw ** 2
        self._f, self._q = f, q
        self.phi, self.qd = self._discrete(step_s)
        self._partial: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.step_s = step_s
        self.p = np.diag([0.0, 0.0, 0.0, accel_bias ** 2, gyro_bias ** 2])
        self.t_s = 0.0
        self._p_at = self.p

    def _discrete(self, tau: float) -> tuple[np.ndarray, np.ndarray]:
        """Transition matrix and noise covariance over ``tau`` s (Van Loan)."""
        vl = np.zeros((10, 10))
        vl[:5, :5], vl[:5, 5:], vl[5:, 5:] = -self._f, self._q, self._f.T
        e = expm(vl * tau)
        phi = e[5:, 5:].T
        return phi, phi @ e[:5, 5:]

    def set_bias_variances(self, accel_var: float, gyro_var: float) -> None:
        """Replace the bias variances (m^2/s^4, rad^2/s^2) by the calibration filter's."""
        scale = np.sqrt(np.array([max(accel_var, 0.0), max(gyro_var, 0.0)]) /
                        np.maximum(np.diag(self.p)[3:], 1e-300))
        self.p[3:, :] *= scale[:, None]
        self.p[:, 3:] *= scale[None, :]

    def advance(self, t_s: float) -> float:
        """Propagate to time ``t_s`` (s): in whole steps, then the covariance at ``t_s`` itself from the
        last whole step (the part step's matrices cached by its length in ns); returns the horizontal
        1-sigma (m) at ``t_s``."""
        while self.t_s + self.step_s <= t_s + 1e-9:
            self.p = self.phi @ self.p @ self.phi.T + self.qd
            self.t_s += self.step_s
        tau_ns = int(round((t_s - self.t_s) * 1e9))
        if tau_ns <= 0:
            self._p_at = self.p
        else:
            if tau_ns not in self._partial:
                if len(self._partial) > 1000:
                    self._partial.clear()
                self._partial[tau_ns] = self._discrete(tau_ns * 1e-9)
            phi, qd = self._partial[tau_ns]
            self._p_at = phi @ self.p @ phi.T + qd
        return self.horizontal_sigma()

    def horizontal_sigma(self) -> float:
        """sqrt(sigma_N^2 + sigma_E^2) of position (m), at the time of the last :meth:`advance`."""
        return float(np.sqrt(2.0 * self._p_at[0, 0]))

    def horizontal_speed_sigma(self) -> float:
        """sqrt(sigma_vN^2 + sigma_vE^2) of velocity (m/s), at the time of the last :meth:`advance`."""
        return float(np.sqrt(2.0 * self._p_at[1, 1]))
