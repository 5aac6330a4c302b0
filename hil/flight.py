"""The shared truth of one flight, and the seeds of its realisations.

:class:`Flight` is what the emulators (``services/emulators/sensors.py``) and the Monte
Carlo runner (:mod:`hil.study.montecarlo`, :mod:`hil.study.sweep_run`) fly: the true
trajectory of a scenario's route (:class:`hil.trajectory.Trajectory`), the true
200 Hz increments, the altimeter epochs and heights, and caches of the true
cold-atom windows and of the truth at solution epochs.  It is computed once per
route and shared: between threads (a lock guards the caches) and between
processes (it pickles without its lock; a Dask sweep computes it once as a task
whose result every worker fetches).

Each realisation r of seed s draws its errors from ``SeedSequence([s, r])``
through independent child streams (:data:`STREAMS`), so every consumer of
realisation r sees the same classical IMU (common random numbers) and a run is
reproducible from the seed alone.

:func:`initial_state` is the one place that turns the truth at t = 0 into the
navigator's :class:`hil.navigator.InitialState`.

Units: s, ns (int64 time tags), rad, m, m/s.
"""
from __future__ import annotations

import functools
import threading

import numpy as np

from hil.cold_atom import ColdAtomConfig, true_windows
from hil.imu_model import ImuErrors, ImuNoise, grade, increment_sigma, measure
from hil.navigator import InitialState
from hil.scenario import Scenario
from hil.trajectory import Route, Trajectory

STREAMS = ("imu_errors", "imu_noise", "cold_atom_noise", "misalignment", "altimeter")


def realisation_rngs(seed: int, realisation: int) -> dict[str, np.random.Generator]:
    """Independent generators, one per error source, for realisation ``realisation`` of ``seed``."""
    children = np.random.SeedSequence([seed, realisation]).spawn(len(STREAMS))
    return {name: np.random.default_rng(c) for name, c in zip(STREAMS, children)}


def initial_state_of(trajectory: Trajectory) -> InitialState:
    """The navigator's initial condition: the truth of ``trajectory`` at t = 0 (t_ns = 0)."""
    s0 = trajectory.state(0.0)
    return InitialState(0, float(s0["lat"][0]), float(s0["lon"][0]), float(s0["h"][0]),
                        s0["vel_ned"][0], s0["euler"][0])


def initial_state(route: Route, duration_s: float | None = None) -> InitialState:
    """The navigator's initial condition for ``route`` flown for ``duration_s`` s (None or 0: to
    the destination): the truth at t = 0, exactly as :class:`Flight` gives it.  A fresh object each
    call (its arrays are the caller's); the trajectory behind it is solved once per route and duration."""
    s = _initial_state(route, duration_s or None)
    return InitialState(s.t_ns, s.lat, s.lon, s.h, s.vel_ned.copy(), s.euler.copy())


@functools.lru_cache(maxsize=8)
def _initial_state(route: Route, duration_s: float | None) -> InitialState:
    """:func:`initial_state`, solved (the route's shooting and a dense solve: 0.4 s for the paper's route)."""
    return initial_state_of(Trajectory(route, duration_s))


def altitude(alt_h: np.ndarray, noise_m: float, rng: np.random.Generator) -> np.ndarray:
    """Altimeter heights (m): the true heights ``alt_h`` plus white noise of 1-sigma ``noise_m`` (m)."""
    return alt_h + (rng.normal(0.0, noise_m, len(alt_h)) if noise_m > 0 else 0.0)


class Flight:
    """The shared truth of one scenario: trajectory, true increments, altimeter epochs, truth at solution epochs."""

    def __init__(self, scenario: Scenario, duration_s: float | None = None):
        self.scenario = scenario
        dur = duration_s or scenario.duration_s or None
        self.trajectory = Trajectory(scenario.route, dur)
        self.duration_s = self.trajectory.duration_s
        self.dt = 1.0 / scenario.imu.rate_hz
        self.imu_t, self.imu_truth = self.trajectory.imu_increments(scenario.imu.rate_hz)
        alt_period_ns = int(round(1e9 / scenario.altimeter.rate_hz))
        self.alt_t = np.arange(1, int(self.imu_t[-1] // alt_period_ns) + 1, dtype=np.int64) * alt_period_ns
        self.alt_h = self.trajectory.state(self.alt_t * 1e-9)["h"]
        self.initial = initial_state_of(self.trajectory)
        self._windows: dict = {}
        self._truth_epochs: dict = {}
        self._lock = threading.Lock()

    def __getstate__(self):
        state = self.__dict__.copy()
        del state["_lock"]
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._lock = threading.Lock()

    def windows(self, cfg: ColdAtomConfig):
        """True window integrals for the window schedule and dynamic range of ``cfg`` (cached)."""
        key = (cfg.frequency_hz, cfg.duty_cycle, cfg.offset_s, cfg.gyro_range, cfg.accel_range)
        with self._lock:
            if key not in self._windows:
                self._windows[key] = true_windows(cfg, self.imu_t, self.imu_truth, self.duration_s)
            return self._windows[key]

    def truth_at(self, t_ns: np.ndarray) -> dict:
        """True state at solution epochs ``t_ns`` (cached per distinct epoch array length and end)."""
        key = (len(t_ns), int(t_ns[0]) if len(t_ns) else 0, int(t_ns[-1]) if len(t_ns) else 0)
        with self._lock:
            if key not in self._truth_epochs:
                self._truth_epochs[key] = self.trajectory.state(np.asarray(t_ns) * 1e-9)
            return self._truth_epochs[key]

    def truth_samples(self, t_ns: np.ndarray) -> dict:
        """The true state at times ``t_ns`` (int ns) as the bus's ``TruthSample`` carries it: lat, lon
        (rad), h (m), vel_ned (n, 3) m/s and quat_nb (n, 4) w, x, y, z body to NED (from the 3-2-1 Euler
        angles, :func:`hil.rotation.euler_to_quat`'s formula)."""
        s = self.trajectory.state(np.asarray(t_ns) * 1e-9)
        half = 0.5 * s["euler"]
        cr, cp, cy = np.cos(half).T
        sr, sp, sy = np.sin(half).T
        q = np.stack([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                      cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy], axis=-1)
        return {"lat": s["lat"], "lon": s["lon"], "h": s["h"], "vel_ned": s["vel_ned"], "quat_nb": q}

    def measured_imu(self, imu_grade: str, convention: str, rngs: dict) -> np.ndarray:
        """The classical IMU's increments (n, 6) for one realisation (eqs. 3-4)."""
        g = grade(imu_grade)
        errors = ImuErrors.draw(g, rngs["imu_errors"])
        s_th, s_dv = increment_sigma(g, convention, self.dt)
        return measure(self.imu_truth, self.dt, errors, ImuNoise(s_th, s_dv, rngs["imu_noise"]))

    def altitude(self, rng: np.random.Generator) -> np.ndarray:
        """Altimeter heights (m) at ``alt_t`` for one realisation."""
        return altitude(self.alt_h, self.scenario.altimeter.noise_m, rng)
