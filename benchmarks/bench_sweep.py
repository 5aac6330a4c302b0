"""Speed and memory of sweeps (issue 11): prints figures, asserts nothing.

    .venv/bin/python benchmarks/bench_sweep.py [--only floor,study,profile,scaling,memory]
        [--realisations 50] [--scaling-realisations 1440] [--memory-realisations 10000]

- floor: this file's own compiled floor, a naive strapdown step (quaternion, velocity, position;
  numba) that draws its own noise (float32 normals in blocks, as the IMU model does), in one
  process and in two at once (both cores): M steps/s (two processes: the sum of their rates), and
  what 1100 flights of the paper study would take at that rate;
- study: the paper study (the ``paper-study`` sweep's paper cases and matrix, 50 realisations: 22
  distinct navigation runs per realisation = 1100 flights; ``--whole-file`` adds the file's
  ``estimator/`` cases) through ``hil.study.sweep_run.run`` on 2 local workers: wall time and its
  ratio to the floor's time for the same number of steps;
- profile: where the time goes, one realisation in this process: drawing the IMU per noise
  reading, each distinct navigation run by calibration mode, the errors; then the CPU seconds
  per realisation against the study's wall time x 2 cores (the rest is start-up, truth,
  assembly, imbalance and the machine's other load);
- scaling: the same small sweep (600 s flights, 2 cases) on 1 and on 2 local workers: the
  throughput ratio in the steady state (realisations finished per second over the second half
  of the tasks; 1440 realisations by default: that half lasts about 25 s on 2 workers, where 360
  gave 6 s and ratios from 1.67 to 1.85 in one sitting);
- memory: ``qhil sweep`` of ``--memory-realisations`` realisations of a 600 s flight (2 cases) in
  a child process: peak resident memory of it and its workers together (sampled every 0.2 s)
  and the wall time.

The machine is shared: run it on a quiet machine for figures to compare, and say the load.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from numba import njit

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hil.study import montecarlo as mc  # noqa: E402
from hil.study import sweep, sweep_run  # noqa: E402
from hil.flight import realisation_rngs  # noqa: E402


@njit(cache=True, nogil=True)
def _steps(noise, sd_th, sd_dv, dt, st):
    """Naive strapdown steps over a block of unit normals (n, 6); the state ``st`` (10,) carries on."""
    q0, q1, q2, q3, vn, ve, vd, lat, lon, h = st[0], st[1], st[2], st[3], st[4], st[5], st[6], st[7], st[8], st[9]
    a, e2 = 6378137.0, 6.69437999014e-3
    for i in range(noise.shape[0]):
        th0 = 1e-7 + sd_th * noise[i, 0]
        th1 = sd_th * noise[i, 1]
        th2 = sd_th * noise[i, 2]
        dv0 = sd_dv * noise[i, 3]
        dv1 = sd_dv * noise[i, 4]
        dv2 = -9.81 * dt + sd_dv * noise[i, 5]
        # attitude: first-order quaternion update, normalised
        r0 = q0 - 0.5 * (q1 * th0 + q2 * th1 + q3 * th2)
        r1 = q1 + 0.5 * (q0 * th0 + q2 * th2 - q3 * th1)
        r2 = q2 + 0.5 * (q0 * th1 - q1 * th2 + q3 * th0)
        r3 = q3 + 0.5 * (q0 * th2 + q1 * th1 - q2 * th0)
        s = 1.0 / np.sqrt(r0 * r0 + r1 * r1 + r2 * r2 + r3 * r3)
        q0, q1, q2, q3 = r0 * s, r1 * s, r2 * s, r3 * s
        # velocity: dv rotated into NED, plus gravity
        x = (1 - 2 * (q2 * q2 + q3 * q3)) * dv0 + 2 * (q1 * q2 - q0 * q3) * dv1 + 2 * (q1 * q3 + q0 * q2) * dv2
        y = 2 * (q1 * q2 + q0 * q3) * dv0 + (1 - 2 * (q1 * q1 + q3 * q3)) * dv1 + 2 * (q2 * q3 - q0 * q1) * dv2
        z = 2 * (q1 * q3 - q0 * q2) * dv0 + 2 * (q2 * q3 + q0 * q1) * dv1 + (1 - 2 * (q1 * q1 + q2 * q2)) * dv2
        vn += x
        ve += y
        vd += z + 9.81 * dt
        # position: WGS-84 radii of curvature
        sl = np.sin(lat)
        w = 1.0 - e2 * sl * sl
        rn = a * (1 - e2) / (w * np.sqrt(w))
        re = a / np.sqrt(w)
        lat += vn * dt / (rn + h)
        lon += ve * dt / ((re + h) * np.cos(lat))
        h -= vd * dt
    st[0], st[1], st[2], st[3], st[4], st[5], st[6], st[7], st[8], st[9] = q0, q1, q2, q3, vn, ve, vd, lat, lon, h


def _floor(n: int, seed: int, block: int = 65536) -> float:
    """n naive strapdown steps that draw their own noise (float32 unit normals in blocks, as
    :class:`hil.imu_model.ImuNoise` does); returns steps/s."""
    rng = np.random.default_rng(seed)
    st = np.array([1.0, 0.0, 0.0, 0.0, 100.0, 0.0, 0.0, 0.9, 0.0, 3000.0])
    _steps(rng.standard_normal((16, 6), dtype=np.float32), 1e-7, 1e-6, 0.005, st)  # compile / load
    t = time.perf_counter()
    for k in range(0, n, block):
        _steps(rng.standard_normal((min(block, n - k), 6), dtype=np.float32), 1e-7, 1e-6, 0.005, st)
    return n / (time.perf_counter() - t)


def floor(steps: int) -> tuple[float, float]:
    """(M steps/s in one process, M steps/s in two processes at once: both cores)."""
    from concurrent.futures import ProcessPoolExecutor
    one = _floor(steps, 1) / 1e6
    with ProcessPoolExecutor(2) as pool:
        list(pool.map(_floor, (1000, 1000), (0, 0)))  # start and compile both
        two = sum(pool.map(_floor, (steps, steps), (2, 3))) / 1e6
    return one, two


def load() -> str:
    la = os.getloadavg()
    return f"load average {la[0]:.1f} / {la[1]:.1f} / {la[2]:.1f} on {os.cpu_count()} cores"


def paper_only(name: str) -> bool:
    """The paper's cases and the matrix: the 1100 flights issue 11's target counts (the file's
    ``estimator/`` cases, issue 12's, are beyond the paper)."""
    return not name.startswith("estimator/")


def study(realisations: int, workers: int = 2, everything: bool = False) -> tuple[float, int, int]:
    """(wall s, flights, steps per flight) of the paper study through the sweep runner: the
    paper's cases and the matrix, or with ``everything`` the whole shipped file."""
    sw = sweep.load("paper-study", realisations=realisations, keep=None if everything else paper_only)
    flights = mc.unique_runs([c.case for c in sw.cases]) * realisations
    steps = int(round(sw.cases[0].scenario.imu.rate_hz * mc.Flight(sweep_run.flight_scenario(
        sw.cases[0].scenario)).duration_s))
    with tempfile.TemporaryDirectory() as out:
        t = time.perf_counter()
        sweep_run.run(sw, out, workers=workers, progress=False)
        return time.perf_counter() - t, flights, steps


def profile(everything: bool = False) -> float:
    """Where one realisation's time goes (this process, one thread); returns its CPU seconds."""
    sw = sweep.load("paper-study", realisations=1, keep=None if everything else paper_only)
    t = time.perf_counter()
    flight = mc.Flight(sweep_run.flight_scenario(sw.cases[0].scenario))
    print(f"  truth of the route (once per sweep, on one worker): {time.perf_counter() - t:6.2f} s")
    runs: dict = {}
    for sc in sw.cases:
        runs.setdefault(mc.run_key(sc.case), sc.case)
    rngs = realisation_rngs(1, 0)
    imus = {}
    total = 0.0
    for conv in ("density", "per-sample"):
        t = time.perf_counter()
        imus[conv] = flight.measured_imu("aviation", conv, realisation_rngs(1, 0))
        dt = time.perf_counter() - t
        total += dt
        print(f"  classical IMU, {conv:>10} reading (once per realisation): {dt:6.2f} s")
    t = time.perf_counter()
    configs = {c.cold_atom for c in runs.values() if c.cold_atom is not None and c.navigator.calibration != "none"}
    for cfg in configs:
        flight.windows(cfg)
    schedules = len({(c.frequency_hz, c.duty_cycle, c.offset_s, c.gyro_range, c.accel_range) for c in configs})
    print(f"  true cold-atom windows, {schedules} schedules (once per schedule and worker): "
          f"{time.perf_counter() - t:6.2f} s")
    mc.navigate(flight, next(iter(runs.values())), imus["density"], flight.alt_h, lambda: rngs)  # compile
    by_mode: dict = {}
    for case in runs.values():
        t = time.perf_counter()
        sol, _ = mc.navigate(flight, case, imus[case.navigator.noise_convention], flight.alt_h,
                             lambda: realisation_rngs(1, 0))
        truth = flight.truth_at(sol.t_ns)
        mc.earth.horizontal_error(sol.lat, sol.lon, sol.h, truth["lat"], truth["lon"])
        dt = time.perf_counter() - t
        total += dt
        m = by_mode.setdefault(case.navigator.calibration, [0, 0.0])
        m[0] += 1
        m[1] += dt
    n = len(flight.imu_t)
    for mode, (k, dt) in by_mode.items():
        print(f"  navigation, calibration {mode:>7}: {k:2d} runs, {dt:6.2f} s ({dt / k / n * 1e9:4.0f} ns/step)")
    print(f"  one realisation of the study, IMU + {len(runs)} runs: {total:6.2f} s CPU")
    return total


def scaling(realisations: int) -> tuple[float, float, int]:
    """Steady-state realisations per second on 1 and on 2 local workers for the same sweep, and
    the realisations per task (:data:`hil.study.sweep_run.TASK_S`)."""
    text = ('[sweep]\nname = "scaling"\nrealisations = %d\nseed = 2\n[base]\nduration_s = 600.0\n'
            'navigator.mechanisation = "euler"\n[grid]\nnavigator.calibration = ["none", "both"]\n' % realisations)
    rates = []
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "scaling.sweep.toml"
        p.write_text(text)
        sw = sweep.load(p)
        per_task = max(len(t.rs) for t in sweep_run.plan(sw)[1])
        for w in (1, 2):
            stamps = []
            sweep_run.run(sw, Path(d) / f"w{w}", workers=w, progress=False,
                          on_task=lambda n: stamps.append(time.perf_counter()))
            half = len(stamps) // 2  # the second half: both workers started, the truth on each
            rates.append((len(stamps) - 1 - half) * per_task / (stamps[-1] - stamps[half]))
    return rates[0], rates[1], per_task


def memory(realisations: int) -> tuple[float, float]:
    """(peak GiB of qhil sweep and its workers, wall s) for ``realisations`` of a 600 s flight."""
    import psutil
    text = ('[sweep]\nname = "memory"\nrealisations = %d\nseed = 3\n[base]\nduration_s = 600.0\n'
            'navigator.mechanisation = "euler"\n[grid]\nnavigator.calibration = ["none", "both"]\n' % realisations)
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "memory.sweep.toml"
        p.write_text(text)
        cmd = [sys.executable, "-m", "hil.study.cli", "sweep", str(p), "--out", str(Path(d) / "out"), "--workers", "2",
               "--no-progress"]
        t = time.perf_counter()
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        peak = [0]
        parent = psutil.Process(proc.pid)

        def sample():
            while proc.poll() is None:
                try:
                    procs = [parent, *parent.children(recursive=True)]
                    rss = 0
                    for q in procs:
                        try:
                            rss += q.memory_info().rss
                        except psutil.Error:
                            pass
                    peak[0] = max(peak[0], rss)
                except psutil.Error:
                    pass
                time.sleep(0.2)
        th = threading.Thread(target=sample, daemon=True)
        th.start()
        err = proc.stderr.read()
        proc.wait()
        th.join()
        wall = time.perf_counter() - t
        if proc.returncode:
            raise SystemExit(f"qhil sweep failed: {err.decode()[-2000:]}")
    return peak[0] / 2 ** 30, wall


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", default="floor,study,profile,scaling",
                    help="comma-separated sections: floor, study, profile, scaling, memory (default all but memory)")
    ap.add_argument("--realisations", type=int, default=50, help="realisations of the paper study (default 50)")
    ap.add_argument("--scaling-realisations", type=int, default=1440)
    ap.add_argument("--memory-realisations", type=int, default=10_000)
    ap.add_argument("--whole-file", action="store_true",
                    help="study: the whole paper-study file, its estimator cases too (default: the paper's "
                         "cases and the matrix, 22 runs per realisation)")
    args = ap.parse_args()
    only = set(args.only.split(","))
    print(f"bench_sweep: {load()}")
    steps_per_flight = 1_210_400
    rate2 = None
    if "floor" in only:
        one, two = floor(steps_per_flight)
        rate2 = two
        print(f"floor (naive compiled strapdown step drawing its own noise): {one:5.2f} M steps/s in one process, "
              f"{two:5.2f} M steps/s in two at once; 1100 flights of {steps_per_flight} steps: "
              f"{1100 * steps_per_flight / two / 1e6:6.1f} s")
    if "study" in only:
        wall, flights, steps = study(args.realisations, everything=args.whole_file)
        what = "the whole paper-study file" if args.whole_file else "paper study (its cases and the matrix)"
        line = (f"{what} via the sweep runner, {args.realisations} realisations ({flights} flights of "
                f"{steps} steps) on 2 local workers: {wall:6.1f} s (target 150 s at 50 realisations)")
        if rate2:
            floor_s = flights * steps / rate2 / 1e6
            line += f"; the floor for the same steps: {floor_s:6.1f} s, ratio {wall / floor_s:4.2f}"
        print(line)
        print(f"  ({load()} after the study)")
    if "profile" in only:
        print("where the time goes (one realisation, this process):")
        cpu = profile(args.whole_file)
        if "study" in only:
            ideal = cpu * args.realisations / 2
            print(f"  {args.realisations} realisations on 2 cores at that rate: {ideal:6.1f} s; the study took "
                  f"{wall:6.1f} s: the remaining {wall - ideal:6.1f} s are start-up, the truth, assembly, "
                  "imbalance and the machine's other load")
    if "scaling" in only:
        r1, r2, k = scaling(args.scaling_realisations)
        print(f"scaling ({args.scaling_realisations} realisations x 2 cases of a 600 s flight, {k} realisations "
              f"per task): {r1:5.1f} realisations/s on 1 worker, {r2:5.1f} on 2: {r2 / r1:4.2f}x (target 1.8x)")
    if "memory" in only:
        gib, wall = memory(args.memory_realisations)
        print(f"memory: qhil sweep of {args.memory_realisations} realisations x 2 cases of a 600 s flight on 2 "
              f"workers: peak {gib:5.2f} GiB for the driver and its workers together (target 2 GiB), "
              f"wall {wall:7.1f} s")
    print(f"bench_sweep: {load()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
