"""Cold-atom (quantum) inertial sensor model: Wright et al. 2022, Sections 3 and 5.

The sensor cycles at ``frequency_hz``; in each cycle it is sensitive for the
first ``duty_cycle`` fraction (the measurement window [t0, t1]) and blind for
the rest (dead time).  At the end of each window it reports, in its own axes,
the integral over the window of the angular rate (rad) and of the specific
force (m/s), with white measurement noise of 1-sigma ``gyro_noise`` (rad/s) and
``accel_noise`` (m/s^2) on the window-mean rate, rotated by a fixed
misalignment delta-R per realisation (eq. 14).  Outside its dynamic range (any
axis of the true rate or specific force beyond the limit during the window) it
returns a null measurement.

The noise figures are the configuration's ``gyro_noise`` and ``accel_noise``.
:class:`PhaseModel` (the interferometer phase model of eqs. 1-2) is a standalone
model: it computes the per-measurement sigmas that a given atom number, contrast,
phase noise and pulse separation imply, but nothing feeds them into the sensor
model or a scenario; to use them, put its :meth:`PhaseModel.sigmas` into the
cold-atom configuration's noise figures.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hil.rotation import small_angle_dcm


@dataclass(frozen=True)
class PhaseModel:
    """Interferometer parameters of eqs. 1-2 (a standalone model: see the module docstring).

    k_eff rad/m (two-photon Raman wave number, 4 pi / 780 nm for Rb-87 by default);
    T s (pulse separation); atoms: mean atom number N; contrast: eta;
    phase_noise_rad: sigma of the phase noise delta-phi; working_phase_rad: the
    fringe position the sensor is servoed to (0 = mid-fringe, steepest slope);
    sagnac_velocity_mps: the atoms' launch velocity across the rotation axis,
    which sets the Sagnac scale phi = 2 k_eff v T^2 Omega of the gyroscope.
    """
    k_eff: float = 4.0 * np.pi / 780.241e-9
    T: float = 0.05
    atoms: float = 1e6
    contrast: float = 0.5
    phase_noise_rad: float = 1e-3
    working_phase_rad: float = 0.0
    sagnac_velocity_mps: float = 1.0

    def phase_sigma(self, rng: np.random.Generator, shots: int = 200_000) -> float:
        """1-sigma error (rad) of the phase read back from the signal S of eq. 2, by simulation.

        S = eta (N + dN) sin(phi0 + dphi) + s0 with dN ~ N(0, N) (shot noise) and
        dphi ~ N(0, sigma_phi); the phase is recovered as arcsin((S - s0)/(eta N)).
        """
        phi0 = self.working_phase_rad
        d_n = rng.normal(0.0, np.sqrt(self.atoms), shots)
        d_phi = rng.normal(0.0, self.phase_noise_rad, shots)
        s0 = 0.0
        signal = self.contrast * (self.atoms + d_n) * np.sin(phi0 + d_phi) + s0
        phi_hat = np.arcsin(np.clip((signal - s0) / (self.contrast * self.atoms), -1.0, 1.0))
        return float(np.std(phi_hat - phi0))

    def sigmas(self, rng: np.random.Generator) -> tuple[float, float]:
        """Per-measurement 1-sigma of (rate rad/s, specific force m/s^2) from one shot per window.

        Accelerometer: phi = k_eff a T^2 (eq. 1); gyroscope: phi = 2 k_eff v T^2 Omega.
        """
        s = self.phase_sigma(rng)
        return s / (2.0 * self.k_eff * self.sagnac_velocity_mps * self.T ** 2), s / (self.k_eff * self.T ** 2)


@dataclass(frozen=True)
class ColdAtomConfig:
    """Cold-atom sensor configuration.

    frequency_hz: cycles per second; duty_cycle: sensitive fraction of a cycle (0, 1];
    gyro_noise rad/s and accel_noise m/s^2: 1-sigma on each window-mean;
    misalignment_deg: 1-sigma of each small angle of delta-R (eq. 14), deg;
    gyro_range rad/s and accel_range m/s^2: dynamic range per axis;
    offset_s: start of the first window, s.
    """
    frequency_hz: float = 2.0
    duty_cycle: float = 0.5
    gyro_noise: float = 0.0
    accel_noise: float = 0.0
    misalignment_deg: float = 0.0
    gyro_range: float = 0.01
    accel_range: float = 10.0
    offset_s: float = 0.0

    def __post_init__(self):
        if not self.frequency_hz > 0:
            raise ValueError(f"cold_atom.frequency_hz must be > 0, got {self.frequency_hz}")
        if not 0 < self.duty_cycle <= 1:
            raise ValueError(f"cold_atom.duty_cycle must be in (0, 1], got {self.duty_cycle}")
        for name in ("gyro_noise", "accel_noise", "misalignment_deg"):
            if getattr(self, name) < 0:
                raise ValueError(f"cold_atom.{name} must be >= 0, got {getattr(self, name)}")

    def windows(self, duration_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Start and end times (int64 ns) of every complete window within [0, duration_s]."""
        period_ns = 1e9 / self.frequency_hz
        k = np.arange(int(np.floor((duration_s - self.offset_s) * self.frequency_hz)) + 1)
        t0 = np.round(self.offset_s * 1e9 + k * period_ns).astype(np.int64)
        t1 = np.round(self.offset_s * 1e9 + (k + self.duty_cycle) * period_ns).astype(np.int64)
        keep = t1 <= int(round(duration_s * 1e9))
        return t0[keep], t1[keep]

    def draw_misalignment(self, rng: np.random.Generator) -> np.ndarray:
        """delta-R (3x3) for one realisation: classical sensor axes -> cold-atom sensor axes."""
        return small_angle_dcm(*rng.normal(0.0, np.radians(self.misalignment_deg), 3))


@dataclass
class ColdAtomMeasurements:
    """A batch of windows: t0, t1 (int64 ns); gyro (n, 3) rad and accel (n, 3) m/s integrals in
    the sensor's axes; gyro_valid, accel_valid (bool, False = null); gyro_sigma rad/s and
    accel_sigma m/s^2, the 1-sigma of each window-mean."""
    t0: np.ndarray
    t1: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    gyro_valid: np.ndarray
    accel_valid: np.ndarray
    gyro_sigma: float
    accel_sigma: float


def _window_sums(cum, period_ns, edges_ns):
    """Integral of a piecewise-constant-rate signal at the given times, from the cumulative sums."""
    x = edges_ns / period_ns
    i = np.clip(np.floor(x).astype(np.int64), 0, len(cum) - 2)
    frac = (x - i)[:, None]
    return cum[i] + frac * (cum[i + 1] - cum[i])


@dataclass
class TrueWindows:
    """The true window integrals of a flight for one window schedule: t0, t1 (int64 ns),
    gyro (n, 3) rad, accel (n, 3) m/s in body axes, and the largest true per-sample
    |rate| on any axis within each window: peak_gyro rad/s, peak_accel m/s^2."""
    t0: np.ndarray
    t1: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    peak_gyro: np.ndarray
    peak_accel: np.ndarray


def true_windows(cfg: ColdAtomConfig, truth_t_ns: np.ndarray, truth: np.ndarray, duration_s: float) -> TrueWindows:
    """True window integrals from the true increments (n, 6) ending at ``truth_t_ns`` (a regular grid from 0).

    Exact when windows fall on the IMU grid, linear within a straddled sample otherwise.
    """
    t0, t1 = cfg.windows(duration_s)
    period_ns = int(truth_t_ns[0])
    cum = np.vstack([np.zeros((1, 6)), np.cumsum(truth, axis=0)])
    integral = _window_sums(cum, period_ns, t1) - _window_sums(cum, period_ns, t0)
    peak = np.vstack([np.abs(truth) / (period_ns * 1e-9), np.zeros((1, 6))])
    peak = np.column_stack([peak[:, :3].max(axis=1), peak[:, 3:].max(axis=1)])
    first = np.clip(t0 // period_ns, 0, len(truth) - 1)
    last = np.clip((t1 + period_ns - 1) // period_ns, first + 1, len(truth))
    idx = np.empty(2 * len(t0), dtype=np.int64)
    idx[0::2], idx[1::2] = first, last
    peak_g = np.maximum.reduceat(peak[:, 0], idx)[0::2] if len(t0) else np.zeros(0)
    peak_a = np.maximum.reduceat(peak[:, 1], idx)[0::2] if len(t0) else np.zeros(0)
    return TrueWindows(t0, t1, integral[:, :3], integral[:, 3:], peak_g, peak_a)


def observe(cfg: ColdAtomConfig, true: TrueWindows, misalignment: np.ndarray,
            rng: np.random.Generator | None) -> ColdAtomMeasurements:
    """What the sensor reports for the true windows: rotated into its axes by delta-R, with
    noise (none when ``rng`` is None), null where the truth leaves the dynamic range."""
    tw = (true.t1 - true.t0) * 1e-9
    gyro = true.gyro @ misalignment.T
    accel = true.accel @ misalignment.T
    if rng is not None:
        gyro = gyro + rng.normal(0.0, cfg.gyro_noise, gyro.shape) * tw[:, None]
        accel = accel + rng.normal(0.0, cfg.accel_noise, accel.shape) * tw[:, None]
    return ColdAtomMeasurements(true.t0, true.t1, gyro, accel, true.peak_gyro <= cfg.gyro_range,
                                true.peak_accel <= cfg.accel_range, cfg.gyro_noise, cfg.accel_noise)


def measure(cfg: ColdAtomConfig, truth_t_ns: np.ndarray, truth: np.ndarray, duration_s: float,
            misalignment: np.ndarray, rng: np.random.Generator | None) -> ColdAtomMeasurements:
    """Cold-atom measurements over a flight from its true increments: :func:`true_windows` then :func:`observe`."""
    return observe(cfg, true_windows(cfg, truth_t_ns, truth, duration_s), misalignment, rng)
