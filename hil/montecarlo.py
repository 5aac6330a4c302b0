"""Monte Carlo study: many realisations of the sensor errors, mean horizontal error vs time.

Wright et al. 2022, Section 5: 50 realisations of the aviation-grade errors over
the Brighton-Edinburgh flight, the mean horizontal position error against time,
for the cases of Sections 5.1-5.4 (:func:`paper_cases`).

The truth (trajectory, true increments, true window integrals) is computed once
per flight and shared.  Each realisation r draws its errors from
``SeedSequence([seed, r])`` through independent child streams (IMU errors, IMU
noise, cold-atom noise, misalignment, altimeter), so every case sees the same
classical IMU in realisation r (common random numbers: case differences are
not masked by sampling noise) and a run is reproducible from the seed alone.
Every navigation run goes through :class:`hil.navigator.Navigator`, the same
object the navigator service drives on the bus.
"""
from __future__ import annotations

import dataclasses
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from hil import earth
from hil.cold_atom import ColdAtomConfig, observe, true_windows
from hil.imu_model import ImuErrors, ImuNoise, grade, increment_sigma, measure
from hil.navigator import InitialState, Navigator, NavigatorConfig
from hil.scenario import Scenario
from hil.trajectory import Trajectory

STREAMS = ("imu_errors", "imu_noise", "cold_atom_noise", "misalignment", "altimeter")


def realisation_rngs(seed: int, realisation: int) -> dict[str, np.random.Generator]:
    """Independent generators, one per error source, for realisation ``realisation`` of ``seed``."""
    children = np.random.SeedSequence([seed, realisation]).spawn(len(STREAMS))
    return {name: np.random.default_rng(c) for name, c in zip(STREAMS, children)}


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
        s0 = self.trajectory.state(0.0)
        self.initial = InitialState(0, float(s0["lat"][0]), float(s0["lon"][0]), float(s0["h"][0]),
                                    s0["vel_ned"][0], s0["euler"][0])
        self._windows: dict = {}
        self._truth_epochs: dict = {}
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

    def measured_imu(self, imu_grade: str, convention: str, rngs: dict) -> np.ndarray:
        """The classical IMU's increments (n, 6) for one realisation (eqs. 3-4)."""
        g = grade(imu_grade)
        errors = ImuErrors.draw(g, rngs["imu_errors"])
        s_th, s_dv = increment_sigma(g, convention, self.dt)
        return measure(self.imu_truth, self.dt, errors, ImuNoise(s_th, s_dv, rngs["imu_noise"]))

    def altitude(self, rng: np.random.Generator) -> np.ndarray:
        """Altimeter heights (m) at ``alt_t`` for one realisation."""
        noise = self.scenario.altimeter.noise_m
        return self.alt_h + (rng.normal(0.0, noise, len(self.alt_h)) if noise > 0 else 0.0)


@dataclass(frozen=True)
class Case:
    """One configuration of the study: its name, the navigator, and the cold-atom sensor (None: uncalibrated)."""
    name: str
    navigator: NavigatorConfig
    cold_atom: ColdAtomConfig | None
    label: str = ""


@dataclass
class CaseResult:
    """Horizontal error (m) of every realisation at each epoch ``t_s`` (s), plus realisation 0's track."""
    case: Case
    t_s: np.ndarray
    errors: np.ndarray
    track_lat: np.ndarray
    track_lon: np.ndarray
    counters: dict

    @property
    def mean(self) -> np.ndarray:
        """Mean horizontal error (m) over realisations at each epoch."""
        return self.errors.mean(axis=0)


def navigate(flight: Flight, case: Case, imu: np.ndarray, alt_h: np.ndarray, rngs_factory):
    """Run one realisation of one case; returns (solutions, navigator)."""
    nav = Navigator(case.navigator, flight.initial)
    cam = None
    if case.cold_atom is not None and case.navigator.calibration != "none":
        rngs = rngs_factory()
        misalignment = case.cold_atom.draw_misalignment(rngs["misalignment"])
        cam = observe(case.cold_atom, flight.windows(case.cold_atom), misalignment, rngs["cold_atom_noise"])
    return nav.run(flight.imu_t, imu, cam, flight.alt_t, alt_h), nav


def run_study(flight: Flight, cases: list[Case], realisations: int, seed: int, workers: int = 2,
              progress=None) -> dict[str, CaseResult]:
    """Run every case over ``realisations`` realisations; returns results by case name.

    Realisation-major: each worker draws one realisation's IMU once per noise
    convention and navigates every case with it.  Cases with identical
    configurations are navigated once and share the result.  ``progress`` is
    called with the number of navigation runs finished since the last call.
    """
    unique: dict = {}
    for c in cases:
        unique.setdefault((c.navigator, c.cold_atom if c.navigator.calibration != "none" else None), c)
    keys = list(unique)
    results: dict = {}
    tracks: dict = {}
    counters: dict = {}

    def one(r: int):
        by_convention: dict = {}
        alt_h = flight.altitude(realisation_rngs(seed, r)["altimeter"])
        for key in keys:
            case = unique[key]
            conv = case.navigator.noise_convention
            if conv not in by_convention:
                by_convention[conv] = flight.measured_imu(case.navigator.imu_grade, conv, realisation_rngs(seed, r))
            sol, nav = navigate(flight, case, by_convention[conv], alt_h, lambda: realisation_rngs(seed, r))
            truth = flight.truth_at(sol.t_ns)
            err = earth.horizontal_error(sol.lat, sol.lon, sol.h, truth["lat"], truth["lon"])
            results[(key, r)] = (sol.t_ns, err)
            if r == 0:
                tracks[key] = (sol.lat.copy(), sol.lon.copy())
                counters[key] = nav.counters
            if progress is not None:
                progress(1)

    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        list(pool.map(one, range(realisations)))
    out = {}
    for c in cases:
        key = (c.navigator, c.cold_atom if c.navigator.calibration != "none" else None)
        t_ns = results[(key, 0)][0]
        errors = np.vstack([results[(key, r)][1] for r in range(realisations)])
        out[c.name] = CaseResult(c, t_ns * 1e-9, errors, *tracks[key], counters[key])
    return out


def unique_runs(cases: list[Case]) -> int:
    """How many navigation runs per realisation :func:`run_study` makes for ``cases``."""
    return len({(c.navigator, c.cold_atom if c.navigator.calibration != "none" else None) for c in cases})


def paper_cases(scenario: Scenario, calibration: str, mechanisation: str, convention: str) -> list[Case]:
    """The cases of Wright et al. 2022, Sections 5.1-5.4, under one noise convention and calibration mode.

    Perfect sensor: no noise, no misalignment, duty 0.5, 2 Hz.  Misalignment cases
    (Fig. 3): sigma 0.005/0.01/0.02 deg per axis, both sensors calibrated.  Noise
    cases (Fig. 4): misalignment 0.005 deg plus cold-atom gyro noise 0.05/0.10/0.20
    urad/s per measurement.  Section 5.4: duty 0.3-0.5 at 2 Hz; 0.5-5 Hz at duty 0.5.
    """
    nav = scenario.navigator_config(mechanisation=mechanisation, noise_convention=convention,
                                    calibration=calibration, calibrate="both")
    perfect = dataclasses.replace(scenario.cold_atom, frequency_hz=2.0, duty_cycle=0.5, gyro_noise=0.0,
                                  accel_noise=0.0, misalignment_deg=0.0)
    uncal = dataclasses.replace(nav, calibration="none")
    cases = [
        Case("uncalibrated", uncal, None, "uncalibrated"),
        Case("calibrated_perfect", nav, perfect, "calibrated, perfect cold-atom sensor"),
        Case("gyro_only", dataclasses.replace(nav, calibrate="gyro"), perfect, "gyroscopes calibrated only"),
        Case("accel_only", dataclasses.replace(nav, calibrate="accel"), perfect, "accelerometers calibrated only"),
    ]
    for m in ("0.005", "0.01", "0.02"):
        cases.append(Case(f"misalign_{m}deg", nav, dataclasses.replace(perfect, misalignment_deg=float(m)),
                          f"misalignment sigma {m} deg"))
    for q in ("0.05", "0.10", "0.20"):
        cfg = dataclasses.replace(perfect, misalignment_deg=0.005, gyro_noise=float(q) * 1e-6)
        cases.append(Case(f"gyro_noise_{q}urad", nav, cfg, f"misalignment 0.005 deg, gyro noise {q} urad/s"))
    for d in ("0.3", "0.4", "0.5"):
        cases.append(Case(f"duty_{d}", nav, dataclasses.replace(perfect, duty_cycle=float(d)), f"duty cycle {d}"))
    for f, name in ((0.5, "0.5hz"), (1.0, "1hz"), (2.0, "2hz"), (4.0, "4hz"), (5.0, "5hz")):
        cases.append(Case(f"freq_{name}", nav, dataclasses.replace(perfect, frequency_hz=f), f"{f:g} Hz"))
    return cases
