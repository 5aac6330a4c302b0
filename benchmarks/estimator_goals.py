"""Issue 12's goals for the ``ekf`` calibration (hil/estimator.py): prints figures, asserts nothing.

    .venv/bin/python benchmarks/estimator_goals.py [--realisations 50] [--only errors,bound,limit,nees,speed]

Full flights (Brighton -> Edinburgh, ~6052 s), aviation grade, realisations r = 0..N-1 of seed 1
(common random numbers: realisation r has the same classical IMU in every case):
- errors: with the calibration manoeuvre (scenario brighton-edinburgh-calibration), the mean
  horizontal error's final value and maximum for ``ekf`` at misalignment sigma 0, 0.02 and 0.1 deg,
  ``both`` at 0.02 deg, and the uncalibrated navigator;
- bound: the straight route, aligned, ``ekf`` and ``both`` against ``bound`` (the filter told each
  realisation's true IMU errors and misalignment), under both readings of the noise figures;
- limit: what the windows allow against that bound, on the same straight, aligned cases: ``limit``
  is the bound's navigator told, instead of the true errors, the ``ekf`` filter's own estimate at the
  end of the flight (from every window of the realisation), from the first sample on.  No estimator
  that learns the IMU's errors from the windows does better at the end of the flight: the final
  position error is linear in the error of the biases applied, and the best estimate of the biases
  from all the windows is the filter's last one (constant biases, linear measurements: the Kalman
  filter's last estimate is the smoothed one).  ``limit (gyro)`` and ``limit (accel)`` tell the
  truth but for the gyro or the accelerometer biases, to show which costs what.  The final gyro-bias
  sigma is printed beside the Cramer-Rao value sigma = (1/s0^2 + N / r)^-1/2 of N windows of T s,
  each a sample of b_g with variance r = (classical noise over T) / T^2 + (cold-atom sigma)^2
  (``tests/test_estimator.py`` checks the filter against it);
- nees: the normalised estimation error squared of the bias and misalignment states (every state
  with a non-zero prior), averaged over the realisations at 60 epochs (every 100 s; the run is cut
  there, in the cold-atom sensor's dead time, which changes nothing: streaming equals batch), then
  over time; against the 95 % band of the ensemble average, chi2(N n) / N;
- speed: one calibrated flight, ``both`` and ``ekf``, best of 3 (the truth and the IMU drawn once).
The misalignment prior of each case is the sigma its realisations are drawn with (the installation's
tolerance); cold-atom noise is that of Wright et al. 2022, Section 5.3 (gyro 0.1 urad/s).
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hil import earth, estimator as est, scenario  # noqa: E402
from hil.study import montecarlo as mc
from hil.cold_atom import ColdAtomMeasurements  # noqa: E402
from hil.flight import altitude, realisation_rngs  # noqa: E402
from hil.imu_model import grade, increment_sigma  # noqa: E402

SEED = 1
GYRO_NOISE = 1e-7  # rad/s per window, Section 5.3's middle case


def case(flight, calibration, misalignment_deg, convention="density"):
    s = flight.scenario
    cold = dataclasses.replace(s.cold_atom, misalignment_deg=misalignment_deg, gyro_noise=GYRO_NOISE)
    nav = s.navigator_config(calibration=calibration, misalignment_sigma_deg=misalignment_deg,
                             noise_convention=convention)
    return mc.Case(f"{calibration}@{misalignment_deg}", nav, cold)


def errors(flight, cases, n, workers=2):
    """Mean horizontal error (m) against time, per case: {name: (final, max)}."""
    res = mc.run_study(flight, cases, n, SEED, workers=workers)
    return {name: (float(r.mean[-1]), float(r.mean.max())) for name, r in res.items()}


def nees_of(flight, c, r, every_s=100.0):
    """NEES at epochs every ``every_s`` of realisation ``r`` of case ``c`` (states with a prior)."""
    rng = lambda: realisation_rngs(SEED, r)  # noqa: E731
    imu = flight.measured_imu(c.navigator.imu_grade, c.navigator.noise_convention, rng())
    nav, cam = mc.prepare(flight, c, rng)
    truth = mc.true_state(c, rng)
    keep = np.diag(nav.estimator_covariance)[:9] > 0
    out = []
    t_end = flight.imu_t[-1]
    a = 0
    cut = int(every_s * 1e9) + 400_000_000  # in the dead time of 2 Hz windows at duty 0.5
    while a < t_end:
        b = min(cut, t_end)
        i = (flight.imu_t > a) & (flight.imu_t <= b)
        w = (cam.t0 >= a) & (cam.t1 <= b)
        assert not np.any((cam.t0 < b) & (cam.t1 > b)), "no window straddles a cut"
        j = (flight.alt_t > a) & (flight.alt_t <= b)
        part = ColdAtomMeasurements(cam.t0[w], cam.t1[w], cam.gyro[w], cam.accel[w], cam.gyro_valid[w],
                                       cam.accel_valid[w], cam.gyro_sigma, cam.accel_sigma)
        nav.run(flight.imu_t[i], imu[i], part, flight.alt_t[j], flight.alt_h[j])
        e = (nav.estimator_state - truth)[:9][keep]
        p = nav.estimator_covariance[:9, :9][np.ix_(keep, keep)]
        out.append(float(e @ np.linalg.solve(p, e)))
        a, cut = b, cut + int(every_s * 1e9)
    return np.array(out), int(keep.sum())


def limits(flight, n, conv):
    """Mean horizontal error (m) against time of ``ekf``, ``bound`` and the limits (see the module's
    docstring) over realisations 0..n-1 of the straight, aligned case; and (the filter's final
    gyro-bias sigma, its Cramer-Rao value, rad/s, and the gyro windows applied) of realisation 0."""
    ce, cb = case(flight, "ekf", 0.0, conv), case(flight, "bound", 0.0, conv)
    names = ("ekf", "bound", "limit", "limit (gyro)", "limit (accel)")

    def one(r):
        rng = lambda: realisation_rngs(SEED, r)  # noqa: E731
        imu = flight.measured_imu("aviation", conv, rng())
        alt = altitude(flight.alt_h, flight.scenario.altimeter.noise_m, rng()["altimeter"])

        def fly(c, told=None):
            nav, cam = mc.prepare(flight, c, rng)
            if told is not None:
                nav.know_errors(told)
            sol = nav.run(flight.imu_t, imu, cam, flight.alt_t, alt)
            truth = flight.truth_at(sol.t_ns)
            return earth.horizontal_error(sol.lat, sol.lon, sol.h, truth["lat"], truth["lon"]), nav

        e_ekf, nav = fly(ce)
        final = nav.estimator_state.copy()
        sig = float(np.sqrt(nav.estimator_covariance[est.BG, est.BG]))
        truth = mc.true_state(cb, rng)
        gyro, accel = truth.copy(), truth.copy()
        gyro[est.BG:est.BG + 3] = final[est.BG:est.BG + 3]
        accel[est.BA:est.BA + 3] = final[est.BA:est.BA + 3]
        return [e_ekf, fly(cb)[0], fly(cb, final)[0], fly(cb, gyro)[0], fly(cb, accel)[0]], \
            (sig, nav.counters["windows_applied_gyro"])

    with ThreadPoolExecutor(2) as pool:
        runs = list(pool.map(one, range(n)))
    sig, windows = runs[0][1]
    g, cold = grade("aviation"), ce.cold_atom
    tw, dt = cold.duty_cycle / cold.frequency_hz, 1.0 / flight.scenario.imu.rate_hz
    s_th, _ = increment_sigma(g, conv, dt)
    r_window = (tw / dt) * s_th ** 2 / tw ** 2 + cold.gyro_noise ** 2
    cramer_rao = (1.0 / g.gyro_bias ** 2 + windows / r_window) ** -0.5
    return {k: np.mean([r[0][i] for r in runs], axis=0) for i, k in enumerate(names)}, (sig, cramer_rao, windows)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--realisations", type=int, default=50)
    ap.add_argument("--only", default="errors,bound,limit,nees,speed")
    args = ap.parse_args()
    only = set(args.only.split(","))
    n = args.realisations
    t0 = time.time()
    man = mc.Flight(scenario.load("brighton-edinburgh-calibration"))
    straight = mc.Flight(scenario.load("brighton-edinburgh"))
    print(f"truth: {time.time() - t0:.1f} s; flights {man.duration_s:.0f} s (manoeuvre) and {straight.duration_s:.0f} s")
    if "errors" in only:
        cs = [case(man, "ekf", 0.0), case(man, "ekf", 0.02), case(man, "ekf", 0.1), case(man, "both", 0.02),
              case(man, "both", 0.0), case(man, "bound", 0.02), dataclasses.replace(case(man, "none", 0.0), name="none")]
        t = time.time()
        e = errors(man, cs, n)
        print(f"\n## errors, with the calibration manoeuvre, {n} realisations ({time.time() - t:.0f} s)")
        print("| case | final mean error (m) | largest mean error (m) |\n|---|---:|---:|")
        for k, (f, m) in e.items():
            print(f"| {k} | {f:.0f} | {m:.0f} |")
        a, m = e["ekf@0.0"], e["ekf@0.02"]
        print(f"ekf 0.02 deg / aligned: final {m[0] / a[0]:.3f}, largest {m[1] / a[1]:.3f} (goal <= 1.25); "
              f"ekf 0.1 deg largest {e['ekf@0.1'][1]:.0f} m vs uncalibrated {e['none'][1]:.0f} m")
    if "bound" in only:
        for conv in ("density", "per-sample"):
            cs = [case(straight, "ekf", 0.0, conv), case(straight, "both", 0.0, conv), case(straight, "bound", 0.0, conv)]
            t = time.time()
            e = errors(straight, cs, n)
            b = e["bound@0.0"]
            print(f"\n## straight, aligned, {conv} reading, {n} realisations ({time.time() - t:.0f} s)")
            print("| case | final (m) | largest (m) | final / bound | largest / bound |\n|---|---:|---:|---:|---:|")
            for k, (f, m) in e.items():
                print(f"| {k} | {f:.0f} | {m:.0f} | {f / b[0]:.3f} | {m / b[1]:.3f} |")
    if "limit" in only:
        for conv in ("density", "per-sample"):
            t = time.time()
            res, (sig, cramer_rao, windows) = limits(straight, n, conv)
            b = res["bound"]
            print(f"\n## straight, aligned, {conv} reading: what the windows allow, {n} realisations ({time.time() - t:.0f} s)")
            print("| case | final (m) | largest (m) | final / bound | largest / bound |\n|---|---:|---:|---:|---:|")
            for k, m in res.items():
                print(f"| {k} | {m[-1]:.0f} | {m.max():.0f} | {m[-1] / b[-1]:.3f} | {m.max() / b.max():.3f} |")
            print(f"final gyro-bias sigma of the filter {sig:.3e} rad/s; Cramer-Rao from {windows} windows "
                  f"{cramer_rao:.3e}; prior {grade('aviation').gyro_bias:.1e}")
    if "nees" in only:
        from scipy.stats import chi2
        for flight, label, mis in ((man, "manoeuvre, 0.02 deg", 0.02), (man, "manoeuvre, 0.1 deg", 0.1),
                                   (straight, "straight, 0.02 deg", 0.02), (straight, "straight, aligned", 0.0)):
            c = case(flight, "ekf", mis)
            t = time.time()
            with ThreadPoolExecutor(2) as pool:
                runs = list(pool.map(lambda r: nees_of(flight, c, r), range(n)))
            dim = runs[0][1]
            per_epoch = np.mean([x for x, _ in runs], axis=0)
            lo, hi = chi2.ppf([0.025, 0.975], n * dim) / n
            inside = np.mean((per_epoch >= lo) & (per_epoch <= hi))
            print(f"NEES {label}: {dim} states, time-averaged {per_epoch.mean():.2f} (band {lo:.2f}-{hi:.2f}); "
                  f"epochs inside {inside:.0%}; first {per_epoch[0]:.2f}, last {per_epoch[-1]:.2f} ({time.time() - t:.0f} s)")
    if "speed" in only:
        rngs = realisation_rngs(SEED, 0)
        imu = straight.measured_imu("aviation", "density", rngs)
        for cal in ("both", "ekf"):
            c = case(straight, cal, 0.02)
            best = 1e9
            for _ in range(3):
                nav, cam = mc.prepare(straight, c, lambda: realisation_rngs(SEED, 0))
                t = time.perf_counter()
                nav.run(straight.imu_t, imu, cam, straight.alt_t, straight.alt_h)
                best = min(best, time.perf_counter() - t)
            print(f"speed {cal}: {best:.3f} s per flight (best of 3)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
