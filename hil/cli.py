"""The ``qhil`` command: one entry point, one subcommand per job.

    qhil reproduce --out DIR [--realisations N] [--duration SECONDS] [--seed N]
                   [--noise-convention density|per-sample] [--calibration running|window|both]
                   [--mechanisation euler|quaternion] [--scenario FILE] [--no-matrix] [--workers N]
    qhil benchmark           speed and memory figures of the navigation core
    qhil run | imu | cold-atom | altimeter | navigator   the services (see services/commands.py)
"""
from __future__ import annotations

import argparse
import dataclasses
import shlex
import sys
import time
from pathlib import Path

from hil.kernel import CAL_MODES
from hil.strapdown import MECHANISATIONS


def _reproduce(args) -> int:
    from tqdm import tqdm

    from hil import montecarlo as mc
    from hil import report, scenario
    scn = scenario.load(args.scenario)
    t_start = time.time()
    print(f"qhil reproduce: computing the truth of {scn.name} ...", file=sys.stderr)
    flight = mc.Flight(scn, args.duration)
    cases = mc.paper_cases(scn, args.calibration, args.mechanisation, args.noise_convention)
    if not args.no_matrix:
        for conv in ("density", "per-sample"):
            for mode in ("none", "running", "window", "both"):
                base = cases[0] if mode == "none" else cases[1]
                nav = dataclasses.replace(base.navigator, noise_convention=conv, calibration=mode)
                name = "uncalibrated" if mode == "none" else "calibrated_perfect"
                cases.append(mc.Case(f"matrix/{conv}/{mode}/{name}", nav, base.cold_atom, f"{conv}, {mode}"))
    runs = mc.unique_runs(cases) * args.realisations
    with tqdm(total=runs, desc="navigation runs", unit="run", file=sys.stderr) as bar:
        results = mc.run_study(flight, cases, args.realisations, args.seed, args.workers, bar.update)
    d = flight.trajectory.state([0.0, flight.duration_s])
    dist = float(report.earth.horizontal_error(d["lat"][1], d["lon"][1], 0.0, d["lat"][0], d["lon"][0]))
    meta = {"command": "qhil " + " ".join(shlex.quote(a) for a in sys.argv[1:]), "realisations": args.realisations,
            "seed": args.seed, "duration_s": flight.duration_s, "distance_km": dist / 1e3,
            "route": scn.route.path, "mechanisation": args.mechanisation,
            "noise_convention": args.noise_convention, "calibration": args.calibration,
            "workers": args.workers, "navigation_runs": runs, "wall_s": time.time() - t_start,
            "scenario": scn.name}
    out = Path(args.out)
    report.write(out, results, meta, flight)
    unc, cal = results["uncalibrated"].mean[-1], results["calibrated_perfect"].mean[-1]
    print(f"\nMean horizontal error after {flight.duration_s / 60:.1f} min over {args.realisations} realisations:")
    print(f"  uncalibrated                {unc:10.1f} m")
    print(f"  calibrated (perfect sensor) {cal:10.1f} m   (factor {unc / cal:.2f})")
    for c in report.claims(results):
        print(f"  [{c[3]:>10}] {c[0]}")
    print(f"Wrote {out / 'results.json'}, {out / 'REPORT.md'} and the figures in {time.time() - t_start:.0f} s.")
    return 0


def _benchmark(args) -> int:
    from hil import benchmark
    return benchmark.main(args)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="qhil", description="Hardware-in-the-loop emulator for quantum-aided inertial navigation")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("reproduce", help="run the Monte Carlo study of Wright et al. 2022 and write a report")
    p.add_argument("--out", required=True, help="output directory for results.json, REPORT.md and figures")
    p.add_argument("--realisations", type=int, default=50, help="realisations per case (default 50)")
    p.add_argument("--duration", type=float, default=None, help="flight duration in s (default: to the destination)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--scenario", default=None, help="scenario TOML file or shipped name (default brighton-edinburgh)")
    p.add_argument("--noise-convention", choices=("density", "per-sample"), default="density")
    p.add_argument("--calibration", choices=[m for m in CAL_MODES if m != "none"], default="both")
    p.add_argument("--mechanisation", choices=list(MECHANISATIONS), default="euler")
    p.add_argument("--no-matrix", action="store_true", help="skip the noise-convention x calibration-mode matrix")
    p.add_argument("--workers", type=int, default=2, help="worker threads (default 2)")
    p.set_defaults(func=_reproduce)
    b = sub.add_parser("benchmark", help="speed and memory figures of the navigation core")
    b.add_argument("--realisations", type=int, default=50)
    b.add_argument("--full-study", action="store_true", help="also time the whole reproduce with 50 realisations")
    b.set_defaults(func=_benchmark)
    from hil.sweep_cli import add_arguments  # qhil sweep: hil/sweep_cli.py
    add_arguments(sub.add_parser("sweep", help="run a sweep file of cases x realisations on every core or a Dask "
                                               "scheduler; Parquet results"))
    from services.commands import add_commands
    add_commands(sub)
    args = parser.parse_args(argv)
    if getattr(args, "realisations", 1) < 1:
        parser.error("--realisations must be at least 1")
    if getattr(args, "duration", None) is not None and args.duration <= 0:
        parser.error("--duration must be > 0 seconds")
    try:
        return args.func(args)
    except ValueError as exc:
        print(f"qhil: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
