"""Classical IMU error model: Wright et al. 2022, eqs. 3-4 and Table 1.

Measured increments over an interval dt (s), body = sensor axes:
    dtheta~ = (I + M_g) dtheta + b_g dt + w_g,     dv~ = (I + M_a) dv + b_a dt + w_a
with b the static biases (rad/s, m/s^2), M the scale-factor (diagonal) and
non-orthogonality (off-diagonal) matrix, and w white noise, all drawn once per
realisation except w, drawn per sample.

Noise convention.  The paper is ambiguous here: Table 1 (Section 4.2) gives the
measurement noise in units of a density (micro-g/sqrt(Hz), micro-rad/s/sqrt(Hz)), while
the text after eqs. 3-4 says only that the noise sigma is proportional to sqrt(dt)
at the 200 Hz integration rate.  Both readings are offered (the README's study
table shows what each gives):
- ``density`` (default, physically standard): the Table 1 figure N is a noise
  density (rad/s/sqrt(Hz), m/s^2/sqrt(Hz)); an increment's sigma is N sqrt(dt)
  (angle / velocity random walk).
- ``per-sample`` (the authors' toolbox): the figure is the sigma of each rate
  sample at the IMU rate; an increment's sigma is N dt, sqrt(1/dt) ~ 14x less at 200 Hz.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MICRO_G = 9.80665e-6
"""One micro-g in m/s^2."""
DEG_PER_HOUR = np.pi / 180.0 / 3600.0
"""One degree per hour in rad/s."""
DEG_PER_ROOT_HOUR = np.pi / 180.0 / 60.0
"""One degree per root-hour (angle random walk) in rad/s/sqrt(Hz) = rad/sqrt(s)."""
NOISE_CONVENTIONS = ("density", "per-sample")


@dataclass(frozen=True)
class ImuGrade:
    """1-sigma error figures of a classical IMU grade.

    accel_bias m/s^2, accel_nonorthogonality rad, accel_scale dimensionless,
    accel_noise m/s^2/sqrt(Hz) (density reading); gyro_bias rad/s,
    gyro_nonorthogonality rad, gyro_scale dimensionless, gyro_noise
    rad/s/sqrt(Hz); ``source`` names where the figures come from.
    """
    name: str
    accel_bias: float
    accel_nonorthogonality: float
    accel_scale: float
    accel_noise: float
    gyro_bias: float
    gyro_nonorthogonality: float
    gyro_scale: float
    gyro_noise: float
    source: str


GRADES = {
    "aviation": ImuGrade(
        "aviation", 30 * MICRO_G, 10e-6, 10e-6, 15 * MICRO_G, 0.05e-6, 10e-6, 10e-6, 2.0e-6,
        "Wright et al. 2022, Table 1"),
    "marine": ImuGrade(
        "marine", 10 * MICRO_G, 5e-6, 5e-6, 5 * MICRO_G, 0.001 * DEG_PER_HOUR, 5e-6, 5e-6,
        0.0005 * DEG_PER_ROOT_HOUR,
        "Groves 2013, Section 4.4: marine-grade bias ~10 ug and ~0.001 deg/h; noise and "
        "scale figures at the better end of the navigation-grade ranges there"),
    "tactical": ImuGrade(
        "tactical", 1000 * MICRO_G, 500e-6, 300e-6, 100 * MICRO_G, 1.0 * DEG_PER_HOUR, 500e-6, 300e-6,
        0.1 * DEG_PER_ROOT_HOUR,
        "Groves 2013, Section 4.4: tactical-grade bias 1-10 mg and 1-100 deg/h, scale "
        "factor 100-1000 ppm, angle random walk ~0.1 deg/sqrt(h); the lower end taken"),
}


def grade(name: str) -> ImuGrade:
    """The :class:`ImuGrade` called ``name``; a clear error naming the known grades otherwise."""
    try:
        return GRADES[name]
    except KeyError:
        raise ValueError(f"unknown IMU grade {name!r}; known grades: {', '.join(GRADES)}") from None


def increment_sigma(g: ImuGrade, convention: str, dt: float) -> tuple[float, float]:
    """1-sigma of one increment's white noise: (delta-angle rad, delta-velocity m/s) over ``dt`` s."""
    if convention == "density":
        return g.gyro_noise * np.sqrt(dt), g.accel_noise * np.sqrt(dt)
    if convention == "per-sample":
        return g.gyro_noise * dt, g.accel_noise * dt
    raise ValueError(f"noise convention must be one of {NOISE_CONVENTIONS}, not {convention!r}")


@dataclass(frozen=True)
class ImuErrors:
    """One realisation's fixed errors: biases (rad/s, m/s^2) and I + M matrices (dimensionless)."""
    gyro_bias: np.ndarray
    accel_bias: np.ndarray
    gyro_matrix: np.ndarray
    accel_matrix: np.ndarray

    @classmethod
    def draw(cls, g: ImuGrade, rng: np.random.Generator) -> "ImuErrors":
        """Draw biases, scale factors and non-orthogonalities from their 1-sigma figures."""
        def matrix(scale, nonorth):
            m = rng.normal(0.0, nonorth, (3, 3))
            np.fill_diagonal(m, rng.normal(0.0, scale, 3))
            return np.eye(3) + m
        accel_bias = rng.normal(0.0, g.accel_bias, 3)
        gyro_bias = rng.normal(0.0, g.gyro_bias, 3)
        return cls(gyro_bias, accel_bias, matrix(g.gyro_scale, g.gyro_nonorthogonality),
                   matrix(g.accel_scale, g.accel_nonorthogonality))

    @classmethod
    def none(cls) -> "ImuErrors":
        """Error-free sensors."""
        return cls(np.zeros(3), np.zeros(3), np.eye(3), np.eye(3))


class ImuNoise:
    """The white-noise stream of one realisation; successive calls continue the same stream.

    Drawing n samples in one call or in several gives the same numbers, so an
    emulator streaming block by block and a Monte Carlo run over the whole
    flight produce identical measurements from the same seed.
    """

    def __init__(self, sigma_dtheta: float, sigma_dv: float, rng: np.random.Generator):
        self.scale = np.array([sigma_dtheta] * 3 + [sigma_dv] * 3)
        self.rng = rng

    def draw(self, n: int) -> np.ndarray:
        """The next ``n`` noise rows (n, 6): rad for columns 0-2, m/s for 3-5.

        Unit normals are drawn in single precision (twice as fast; a resolution of
        2^-24 of a sigma is far below anything the study resolves), scaled in double.
        """
        return self.rng.standard_normal((n, 6), dtype=np.float32) * self.scale


def measure(truth: np.ndarray, dt: float, errors: ImuErrors, noise: ImuNoise | None) -> np.ndarray:
    """Measured increments (n, 6) from true ones (n, 6) over intervals of ``dt`` s (eqs. 3-4)."""
    out = np.empty_like(truth)
    out[:, :3] = truth[:, :3] @ errors.gyro_matrix.T + errors.gyro_bias * dt
    out[:, 3:] = truth[:, 3:] @ errors.accel_matrix.T + errors.accel_bias * dt
    if noise is not None:
        out += noise.draw(len(truth))
    return out
