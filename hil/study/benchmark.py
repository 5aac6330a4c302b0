"""Speed and memory figures of the navigation core (``qhil benchmark``).

Prints, for the Brighton-Edinburgh flight at 200 Hz:
- the one-off truth computation (trajectory, true increments);
- one realisation: drawing the classical IMU, then navigating it uncalibrated
  and calibrated, for each mechanisation (target: at most 2 s for both runs);
- with ``--full-study``: the whole ``qhil reproduce`` with 50 realisations in a
  child process, its wall time and peak resident memory (targets: 5 min, 2 GiB).
Timings are wall-clock seconds, best of three where cheap.
"""
from __future__ import annotations

import dataclasses
import resource
import subprocess
import sys
import tempfile
import time


def _best(fn, repeat=3):
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def main(args) -> int:
    from hil.study import montecarlo as mc
    from hil import scenario
    scn = scenario.load()
    t = time.perf_counter()
    flight = mc.Flight(scn)
    t_truth = time.perf_counter() - t
    n = len(flight.imu_t)
    print(f"flight: {flight.duration_s:.0f} s, {n} increments at {scn.imu.rate_hz:.0f} Hz")
    print(f"truth (trajectory + true increments, once per study): {t_truth:6.2f} s")
    cases = {c.name: c for c in mc.paper_cases(scn, "both", "quaternion", "density")}
    rngs = lambda: mc.realisation_rngs(1, 0)  # noqa: E731
    t_imu = _best(lambda: flight.measured_imu("aviation", "density", rngs()))
    imu = flight.measured_imu("aviation", "density", rngs())
    print(f"classical IMU for one realisation (errors + noise):    {t_imu:6.2f} s")
    for mech in ("quaternion", "euler"):
        unc = dataclasses.replace(cases["uncalibrated"], navigator=dataclasses.replace(
            cases["uncalibrated"].navigator, mechanisation=mech))
        mc.navigate(flight, unc, imu, flight.alt_h, rngs)  # compile
        t_unc = _best(lambda: mc.navigate(flight, unc, imu, flight.alt_h, rngs))
        line = f"{mech:>10}: uncalibrated {t_unc:5.2f} s ({t_unc / n * 1e9:4.0f} ns/step)"
        total = t_imu + t_unc
        for mode in ("running", "window", "both"):
            cal = dataclasses.replace(cases["calibrated_perfect"], navigator=dataclasses.replace(
                cases["calibrated_perfect"].navigator, mechanisation=mech, calibration=mode))
            mc.navigate(flight, cal, imu, flight.alt_h, rngs)
            t_cal = _best(lambda: mc.navigate(flight, cal, imu, flight.alt_h, rngs))
            line += f", {mode} {t_cal:5.2f} s"
            if mode == "both":
                total += t_cal
        print(line)
        print(f"{'':>10}  one realisation, IMU + uncalibrated + calibrated (both): {total:5.2f} s (target 2 s)")
    if args.full_study:
        with tempfile.TemporaryDirectory() as out:
            cmd = [sys.executable, "-m", "hil.study.cli", "reproduce", "--out", out, "--realisations", str(args.realisations)]
            t = time.perf_counter()
            subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            wall = time.perf_counter() - t
        peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024 ** 2
        print(f"full study: qhil reproduce --realisations {args.realisations}: {wall:6.1f} s (target 300 s), "
              f"peak memory {peak:.2f} GiB (target 2 GiB)")
    return 0
