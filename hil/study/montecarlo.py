"""Monte Carlo study: many realisations of the sensor errors, mean horizontal error vs time.

Wright et al. 2022, Section 5: 50 realisations of the aviation-grade errors over
the Brighton-Edinburgh flight, the mean horizontal position error against time,
for the cases of Sections 5.1-5.4 (:func:`paper_cases`).

The truth (:class:`hil.flight.Flight`: trajectory, true increments, true window
integrals) is computed once per flight and shared.  Each realisation r draws its
errors from ``SeedSequence([seed, r])`` through independent child streams (IMU
errors, IMU noise, cold-atom noise, misalignment, altimeter:
:func:`hil.flight.realisation_rngs`), so every case sees the same classical IMU
in realisation r (common random numbers: case differences are not masked by
sampling noise) and a run is reproducible from the seed alone.
:func:`realisation` is the unit of work: one realisation of a list of cases,
the IMU drawn once per grade and noise reading and every distinct run
(:func:`run_key`) navigated once; :func:`run_study` and the sweep runner
(:mod:`hil.study.sweep_run`) both call it, so where or in what order it ran cannot
change a result.
Every navigation run goes through :class:`hil.navigator.Navigator`, the same
object the navigator service drives on the bus.
"""
from __future__ import annotations

import dataclasses
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from hil import earth
from hil import estimator as est
from hil.cold_atom import ColdAtomConfig, observe
from hil.imu_model import ImuErrors, grade
from hil.flight import STREAMS, Flight, altitude, initial_state, realisation_rngs  # noqa: F401 (re-exported)
from hil.navigator import Navigator, NavigatorConfig
from hil.scenario import Scenario

@dataclass(frozen=True)
class Case:
    """One configuration of the study: its name, the navigator, and the cold-atom sensor (None: uncalibrated)."""
    name: str
    navigator: NavigatorConfig
    cold_atom: ColdAtomConfig | None
    label: str = ""
    altimeter_noise_m: float | None = None
    """1-sigma altimeter noise (m); None: the flight scenario's ``altimeter.noise_m``."""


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
    nav, cam = prepare(flight, case, rngs_factory)
    return nav.run(flight.imu_t, imu, cam, flight.alt_t, alt_h), nav


def prepare(flight: Flight, case: Case, rngs_factory):
    """The navigator of one realisation of one case and its cold-atom measurements (None when
    uncalibrated).  A ``bound`` case's navigator is told the realisation's true IMU errors and
    misalignment (redrawn from the same streams the IMU and the cold-atom sensor drew them from)."""
    nav = Navigator(case.navigator, flight.initial)
    cam = None
    if case.cold_atom is not None and case.navigator.calibration != "none":
        rngs = rngs_factory()
        misalignment = case.cold_atom.draw_misalignment(rngs["misalignment"])
        cam = observe(case.cold_atom, flight.windows(case.cold_atom), misalignment, rngs["cold_atom_noise"])
        if case.navigator.calibration == "bound":
            nav.know_errors(true_state(case, rngs_factory))
    return nav, cam


def true_state(case: Case, rngs_factory) -> np.ndarray:
    """The realisation's true errors as the ``ekf`` filter's state (:func:`hil.estimator.state_of_errors`):
    the classical IMU's (the draw of :meth:`hil.flight.Flight.measured_imu`) and the cold-atom sensor's
    misalignment (that of :func:`prepare`), from fresh copies of the realisation's streams."""
    rngs = rngs_factory()
    errors = ImuErrors.draw(grade(case.navigator.imu_grade), rngs["imu_errors"])
    misalignment = case.cold_atom.draw_misalignment(rngs["misalignment"]) if case.cold_atom else np.eye(3)
    return est.state_of_errors(errors.gyro_bias, errors.accel_bias, misalignment, errors.gyro_matrix,
                               errors.accel_matrix)


def run_key(case: Case) -> tuple:
    """What a case's navigation run depends on besides the flight and the seed: cases with equal keys
    give the same result and are navigated once.  Uncalibrated runs ignore the cold-atom sensor, the
    sensors to calibrate, the bias filter's process noise and the misalignment prior, so all of them
    share one key."""
    nav = case.navigator
    if nav.calibration == "none":
        nav = dataclasses.replace(nav, calibrate="both", gyro_bias_walk=0.0, accel_bias_walk=0.0,
                                  misalignment_sigma_deg=None)
        return (nav, None, case.altimeter_noise_m)
    return (nav, case.cold_atom, case.altimeter_noise_m)


@dataclass
class RunResult:
    """One realisation of one run: solution epochs (int64 ns), horizontal error (m) at each, the
    navigator's counters, and the track (lat, lon rad) when it was asked for."""
    t_ns: np.ndarray
    error: np.ndarray
    counters: dict
    track_lat: np.ndarray | None = None
    track_lon: np.ndarray | None = None


def realisation(flight: Flight, cases: list[Case], seed: int, r: int, track: bool = False,
                progress=None) -> list[RunResult]:
    """Realisation ``r`` of ``seed`` for every case (same order), on the truth ``flight``.

    The classical IMU is drawn once per (grade, noise reading) and the altimeter once per noise
    level; cases with equal :func:`run_key` are navigated once and share the result.  Each result is
    a pure function of (flight, case, seed, r).  ``progress`` is called with 1 after each run.
    """
    imus: dict = {}
    alts: dict = {}
    done: dict = {}
    out = []
    for case in cases:
        key = run_key(case)
        if key not in done:
            nav_cfg = case.navigator
            ik = (nav_cfg.imu_grade, nav_cfg.noise_convention)
            if ik not in imus:
                imus[ik] = flight.measured_imu(nav_cfg.imu_grade, nav_cfg.noise_convention, realisation_rngs(seed, r))
            noise = flight.scenario.altimeter.noise_m if case.altimeter_noise_m is None else case.altimeter_noise_m
            if noise not in alts:
                alts[noise] = altitude(flight.alt_h, noise, realisation_rngs(seed, r)["altimeter"])
            sol, nav = navigate(flight, case, imus[ik], alts[noise], lambda: realisation_rngs(seed, r))
            truth = flight.truth_at(sol.t_ns)
            err = earth.horizontal_error(sol.lat, sol.lon, sol.h, truth["lat"], truth["lon"])
            done[key] = RunResult(sol.t_ns, err, nav.counters, sol.lat.copy() if track else None,
                                  sol.lon.copy() if track else None)
            if progress is not None:
                progress(1)
        out.append(done[key])
    return out


def run_study(flight: Flight, cases: list[Case], realisations: int, seed: int, workers: int = 2,
              progress=None) -> dict[str, CaseResult]:
    """Run every case over ``realisations`` realisations; returns results by case name.

    Realisation-major: each worker thread runs one :func:`realisation` of every case at a time.
    ``progress`` is called with the number of navigation runs finished since the last call.
    """
    results: dict = {}

    def one(r: int):
        results[r] = realisation(flight, cases, seed, r, track=(r == 0), progress=progress)

    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        list(pool.map(one, range(realisations)))
    out = {}
    for i, c in enumerate(cases):
        first = results[0][i]
        errors = np.vstack([results[r][i].error for r in range(realisations)])
        out[c.name] = CaseResult(c, first.t_ns * 1e-9, errors, first.track_lat, first.track_lon, first.counters)
    return out


def unique_runs(cases: list[Case]) -> int:
    """How many navigation runs per realisation :func:`realisation` makes for ``cases``."""
    return len({run_key(c) for c in cases})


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
    # the ekf calibration's misalignment prior: the sigma each case draws with (Scenario.navigator_config)
    return [c if c.cold_atom is None else dataclasses.replace(
        c, navigator=dataclasses.replace(c.navigator, misalignment_sigma_deg=c.cold_atom.misalignment_deg))
        for c in cases]
