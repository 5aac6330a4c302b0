"""The navigator's own estimate of its error: a Schuler-loop model of the horizontal, and the
altimeter-held vertical channel.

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

The vertical channel (:class:`VerticalErrorModel`) is the one of ``hil/kernel.py``'s ``_advance``: each
altimeter fix resets the height to the fix, and from the second fix on the vertical velocity to the
difference of the last two fixes over their interval.  Between fixes the height error e (m, up), its
rate v (m/s) and the vertical accelerometer bias b (m/s^2) follow the free-inertial vertical channel
(Titterton & Weston 2004, Section 12.3.3; Groves 2013, Section 5.7.2):

    de/dt = v,   dv/dt = (2 g / R) e + b + w_a,   b constant,

whose positive feedback is the vertical instability (time constant sqrt(R / 2g), about 570 s).  Just
after a fix k with white altimeter noise n_k of 1-sigma ``noise_m``: e = n_k, and with a previous
fix a period T before it, v = (n_k - n_{k-1}) / T, so var(e) = noise^2, cov(e, v) = noise^2 / T,
var(v) = 2 noise^2 / T^2.  Over a time tau after the fix, without the small b, w_a and 2g/R terms, the
height 1-sigma is therefore noise * sqrt((1 + tau/T)^2 + (tau/T)^2): noise at the fix, sqrt(5) noise
one period on.  Without any fix (no altimeter, or before the first) the channel is free-inertial from
the initial state, exact at the start.  A climbing or descending vehicle adds the lag of a differenced
velocity (half the period times the vertical acceleration), which the model leaves out (level flight).
"""
from __future__ import annotations

import numpy as np
from scipy.linalg import expm

from hil import earth


def van_loan(f: np.ndarray, q: np.ndarray, tau: float) -> tuple[np.ndarray, np.ndarray]:
    """Transition matrix Phi and noise covariance Qd over ``tau`` s of dx/dt = F x + w, E[w w^T] = Q
    delta(t) (Van Loan, IEEE Trans. Autom. Control 23(3), 1978): both from one matrix exponential."""
    n = len(f)
    vl = np.zeros((2 * n, 2 * n))
    vl[:n, :n], vl[:n, n:], vl[n:, n:] = -f, q, f.T
    e = expm(vl * tau)
    phi = e[n:, n:].T
    return phi, phi @ e[:n, n:]


def radius_gravity(lat_rad: float, h_m: float) -> tuple[float, float]:
    """(R m, g m/s^2) of both models: the Gaussian mean radius sqrt(R_N R_E) plus the height, and normal
    gravity, at latitude ``lat_rad`` and height ``h_m``."""
    rn, re = earth.radii(lat_rad)
    return float(np.sqrt(rn * re) + h_m), float(earth.gravity(lat_rad, h_m))


class _StepCache:
    """(Phi, Qd) of one model by step length in ns: the steps repeat (a solution grid, a fix grid)."""

    def __init__(self, f: np.ndarray, q: np.ndarray):
        self.f, self.q, self._by_ns = f, q, {}

    def __call__(self, tau_ns: int) -> tuple[np.ndarray, np.ndarray]:
        got = self._by_ns.get(tau_ns)
        if got is None:
            if len(self._by_ns) > 1000:
                self._by_ns.clear()
            got = self._by_ns[tau_ns] = van_loan(self.f, self.q, tau_ns * 1e-9)
        return got


class HorizontalErrorModel:
    """Propagates the 5-state error covariance of one horizontal axis.

    lat_rad, h_m: where the radius and gravity are taken; vrw m/s^2/sqrt(Hz) and
    arw rad/s/sqrt(Hz): white-noise densities; accel_bias m/s^2 and gyro_bias
    rad/s: initial 1-sigma of the biases; step_s: propagation step (s); position_sigma m, velocity_sigma
    m/s and tilt_sigma rad: the initial state's 1-sigma on the axis (0: an exact initial state).
    """

    def __init__(self, lat_rad: float, h_m: float, vrw: float, arw: float, accel_bias: float, gyro_bias: float,
                 step_s: float = 1.0, *, position_sigma: float = 0.0, velocity_sigma: float = 0.0,
                 tilt_sigma: float = 0.0):
        r, g = radius_gravity(lat_rad, h_m)
        f = np.zeros((5, 5))
        f[0, 1] = 1.0
        f[1, 2], f[1, 3] = -g, 1.0
        f[2, 1], f[2, 4] = 1.0 / r, 1.0
        q = np.zeros((5, 5))
        q[1, 1], q[2, 2] = vrw ** 2, arw ** 2
        self.phi, self.qd = van_loan(f, q, step_s)
        self._partial = _StepCache(f, q)
        self.step_s = step_s
        self.p = np.diag([position_sigma ** 2, velocity_sigma ** 2, tilt_sigma ** 2, accel_bias ** 2, gyro_bias ** 2])
        self.t_s = 0.0
        self._p_at = self.p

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
            phi, qd = self._partial(tau_ns)
            self._p_at = phi @ self.p @ phi.T + qd
        return self.horizontal_sigma()

    def horizontal_sigma(self) -> float:
        """sqrt(sigma_N^2 + sigma_E^2) of position (m), at the time of the last :meth:`advance`."""
        return float(np.sqrt(2.0 * self._p_at[0, 0]))

    def horizontal_speed_sigma(self) -> float:
        """sqrt(sigma_vN^2 + sigma_vE^2) of velocity (m/s), at the time of the last :meth:`advance`."""
        return float(np.sqrt(2.0 * self._p_at[1, 1]))


class VerticalErrorModel:
    """Height and vertical-velocity 1-sigma of the altimeter-held vertical channel (module docstring).

    lat_rad, h_m: where the radius and gravity are taken; noise_m: the altimeter's white-noise 1-sigma
    (m); vrw m/s^2/sqrt(Hz): the velocity random walk density; accel_bias m/s^2: the 1-sigma of the
    vertical accelerometer bias; t0_s: the time (s) of the initial state, whose height and vertical velocity
    have 1-sigma ``height_sigma`` m and ``velocity_sigma`` m/s (0: exact).
    :meth:`fix` is told each altimeter fix the navigator accepts (in time order) with the accuracy the
    altimeter states for it, :meth:`at` the time of each solution (in time order; fixes may be told ahead
    of it).  The height 1-sigma :meth:`at` gives is never below the stated accuracy of the last fix held:
    the white-noise model sees the altimeter's noise, not the errors it states beside (a barometric
    altimeter's are mostly slow), so the stated accuracy is the floor.
    """

    def __init__(self, lat_rad: float, h_m: float, noise_m: float, vrw: float, accel_bias: float, t0_s: float,
                 *, height_sigma: float = 0.0, velocity_sigma: float = 0.0):
        r, g = radius_gravity(lat_rad, h_m)
        f = np.zeros((3, 3))
        f[0, 1], f[1, 0], f[1, 2] = 1.0, 2.0 * g / r, 1.0
        self._step = _StepCache(f, np.diag([0.0, vrw ** 2, 0.0]))
        self.noise_var = float(noise_m) ** 2
        self.bias_var = float(accel_bias) ** 2
        self.t0_ns = int(round(t0_s * 1e9))
        self.initial_var = (float(height_sigma) ** 2, float(velocity_sigma) ** 2)
        self._fixes: list[int] = []  # ns: the last two fixes at or before the last solution time, and later ones
        self._stated: list[float] = []  # m: the accuracy stated with each of them

    def set_bias_variance(self, accel_var: float) -> None:
        """Replace the accelerometer bias variance (m^2/s^4) by the calibration filter's."""
        self.bias_var = max(float(accel_var), 0.0)

    def fix(self, t_s: float, stated_sigma_m: float = 0.0) -> None:
        """An accepted altimeter fix at ``t_s`` (s), its accuracy stated as ``stated_sigma_m`` (m, 1-sigma; a
        value that is not finite and positive states nothing)."""
        t = int(round(t_s * 1e9))
        if not self._fixes or t > self._fixes[-1]:
            self._fixes.append(t)
            s = float(stated_sigma_m)
            self._stated.append(s if np.isfinite(s) and s > 0 else 0.0)

    def state(self) -> dict:
        """What later accuracies depend on (a checkpoint's part): the fixes kept (ns) and their stated
        accuracies (m), the bias variance."""
        return {"fixes": list(self._fixes), "stated": list(self._stated), "bias_var": self.bias_var}

    def restore(self, doc: dict) -> None:
        """Put back what :meth:`state` returned (a state without stated accuracies: none stated)."""
        self._fixes = [int(t) for t in doc["fixes"]]
        self._stated = [float(s) for s in doc.get("stated", [0.0] * len(self._fixes))]
        self.bias_var = float(doc["bias_var"])

    def at(self, t_s: float) -> tuple[float, float]:
        """(height 1-sigma m, vertical velocity 1-sigma m/s) at ``t_s`` (s)."""
        t = int(round(t_s * 1e9))
        while len(self._fixes) > 2 and self._fixes[2] <= t:
            del self._fixes[0]
            del self._stated[0]
        held = [f for f in self._fixes[:2] if f <= t]
        floor = self._stated[len(held) - 1] if held else 0.0
        b = self.bias_var
        if len(held) == 2:  # height and velocity from the fixes (module docstring)
            period = (held[1] - held[0]) * 1e-9
            n = self.noise_var
            p, since = np.array([[n, n / period, 0.0], [n / period, 2.0 * n / period ** 2, 0.0], [0.0, 0.0, b]]), held[1]
        else:
            p, since = np.diag([*self.initial_var, b]), self.t0_ns  # free-inertial from the initial state
            if held:  # one fix: the height reset, the velocity still the free-inertial one
                phi, qd = self._step(held[0] - since)
                p = phi @ p @ phi.T + qd
                p[0, :] = p[:, 0] = 0.0
                p[0, 0], since = self.noise_var, held[0]
        if t > since:
            phi, qd = self._step(t - since)
            p = phi @ p @ phi.T + qd
        return max(float(np.sqrt(max(p[0, 0], 0.0))), floor), float(np.sqrt(max(p[1, 1], 0.0)))
