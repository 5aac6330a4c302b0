"""``qhil sweep`` and ``qhil reproduce``: both run a sweep file (:mod:`hil.study.sweep`, :mod:`hil.study.sweep_run`).

    qhil sweep SWEEP.toml --out DIR [--scheduler tcp://HOST:PORT] [--workers N]
               [--realisations N] [--no-progress]

With no ``--scheduler`` the sweep runs on this machine, one Dask worker process per core (or
``--workers``), bound to 127.0.0.1.  ``--scheduler`` submits the same tasks to a running Dask
scheduler; a non-loopback address needs ``--scheduler-allow-remote``.  The same command started
again runs only what is missing in DIR.

``qhil reproduce`` runs the shipped ``paper-study`` sweep with its options applied (realisations,
seed, duration, noise reading, calibration mode, mechanisation, ``--no-matrix``) and writes, besides
the sweep's tables, ``results.json``, the paper-style figures and ``REPORT.md`` (:mod:`hil.study.report`).
"""
from __future__ import annotations

import argparse
import os
import shlex
import sys
import time
from pathlib import Path
from urllib.parse import urlparse

LOOPBACK = ("127.0.0.1", "localhost", "::1")


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``qhil sweep``."""
    p.add_argument("file", metavar="SWEEP.toml", help="sweep file, or the name of a shipped one (paper-study)")
    p.add_argument("--out", required=True, help="directory for results.parquet, curves.parquet, summary.md, figures/")
    p.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                   help="a running Dask scheduler (default: a local cluster on every core)")
    p.add_argument("--scheduler-allow-remote", action="store_true",
                   help="allow a scheduler address that is not on 127.0.0.1")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="local worker processes (default: one per core)")
    p.add_argument("--realisations", type=int, default=None, dest="sweep_realisations", metavar="N",
                   help="realisations per case (default: the file's)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_sweep)


def check_scheduler(address: str | None, allow_remote: bool) -> str | None:
    """The scheduler address, checked: tcp://HOST:PORT, HOST on loopback unless ``allow_remote``."""
    if address is None:
        return None
    u = urlparse(address if "://" in address else "tcp://" + address)
    if u.scheme not in ("tcp", "tls") or not u.hostname or u.port is None:
        raise ValueError(f"--scheduler: expected tcp://HOST:PORT, got {address!r}")
    if u.hostname not in LOOPBACK and not allow_remote:
        raise ValueError(f"--scheduler: {u.hostname} is not on 127.0.0.1; pass --scheduler-allow-remote to use it")
    return f"{u.scheme}://{u.hostname}:{u.port}"


def _cmd_sweep(args) -> int:
    from hil.study import sweep, sweep_run
    scheduler = check_scheduler(args.scheduler, args.scheduler_allow_remote)
    if args.workers is not None and args.workers < 1:
        raise ValueError("--workers must be at least 1")
    sw = sweep.load(args.file, realisations=args.sweep_realisations)
    t0 = time.time()
    where = scheduler or (f"a local cluster of {args.workers} worker processes" if args.workers
                          else f"a local cluster of one worker process per core ({os.cpu_count()})")
    print(f"qhil sweep: {sw.name}: {len(sw.cases)} cases x {sw.realisations} realisations on {where}",
          file=sys.stderr)
    res = sweep_run.run(sw, args.out, scheduler, args.workers, progress=not args.no_progress,
                        log=lambda m: print(m, file=sys.stderr))
    out = Path(args.out)
    print(f"Wrote {', '.join(str(out / f) for f in res['files'][:3])} and {len(res['files']) - 3} figures "
          f"in {time.time() - t0:.0f} s.")
    return 0


def paper_sweep(args):
    """The shipped paper study with ``qhil reproduce``'s options applied."""
    from hil.study import sweep
    changes = {"navigator.mechanisation": args.mechanisation, "imu.noise_convention": args.noise_convention,
               "navigator.calibration": args.calibration}
    if args.duration is not None:
        changes["duration_s"] = float(args.duration)
    if args.scenario is not None:  # a file relative to here, or a shipped name
        p = Path(args.scenario)
        changes["scenario"] = str(p.resolve()) if p.exists() else str(args.scenario)
    keep = (lambda name: not name.startswith("matrix/")) if args.no_matrix else None
    return sweep.load("paper-study", changes=changes, realisations=args.realisations, seed=args.seed, keep=keep)


def case_results(sw, store) -> dict:
    """{case name: :class:`hil.study.montecarlo.CaseResult`} from a finished sweep's files."""
    from hil.study import montecarlo as mc
    from hil.study import sweep_run
    rows = sweep_run.read_rows(store, sw.realisations)
    curves = sweep_run.read_curves(store, list(range(len(sw.cases))), sw.realisations, tracks=True)
    out = {}
    for i, sc in enumerate(sw.cases):
        sel = (rows["case_index"] == i) & (rows["realisation"] == 0)
        counters = {k: int(rows[k][sel][0]) for k in sweep_run.COUNTERS}
        d = curves[i]
        out[sc.name] = mc.CaseResult(sc.case, d["t_ns"] * 1e-9, d["errors"], d["track_lat"], d["track_lon"], counters)
    return out


def reproduce(args) -> int:
    """``qhil reproduce``: the paper study through its sweep file, then results.json, figures, REPORT.md."""
    from hil.study import montecarlo as mc
    from hil.study import report, sweep_run
    from hil.flight import Flight
    t_start = time.time()
    sw = paper_sweep(args)
    out = Path(args.out)
    print(f"qhil reproduce: {len(sw.cases)} cases x {sw.realisations} realisations of {sw.cases[0].scenario.name} "
          f"on {args.workers} local worker processes ...", file=sys.stderr)
    # the sweep's files under a name of its digest: the same command resumes, other options do not collide
    res = sweep_run.run(sw, out / f"sweep-{sw.digest[:12]}", workers=args.workers,
                        log=lambda m: print(m, file=sys.stderr))
    results = case_results(sw, res["store"])
    flight = Flight(sweep_run.flight_scenario(sw.cases[0].scenario))
    flight.scenario = sw.cases[0].scenario
    d = flight.trajectory.state([0.0, flight.duration_s])
    dist = float(report.earth.horizontal_error(d["lat"][1], d["lon"][1], 0.0, d["lat"][0], d["lon"][0]))
    runs = sum(len({mc.run_key(sw.cases[i].case) for i in t.cases}) * len(t.rs) for t in sweep_run.plan(sw)[1])
    meta = {"command": "qhil " + " ".join(shlex.quote(a) for a in sys.argv[1:]), "realisations": sw.realisations,
            "seed": sw.seed, "duration_s": flight.duration_s, "distance_km": dist / 1e3,
            "route": sw.cases[0].scenario.route.path, "mechanisation": args.mechanisation,
            "noise_convention": args.noise_convention, "calibration": args.calibration,
            "workers": args.workers, "navigation_runs": runs, "wall_s": time.time() - t_start,
            "scenario": sw.cases[0].scenario.name, "sweep": sw.source}
    report.write(out, results, meta, flight)
    unc, cal = results["uncalibrated"].mean[-1], results["calibrated_perfect"].mean[-1]
    print(f"\nMean horizontal error after {flight.duration_s / 60:.1f} min over {sw.realisations} realisations:")
    print(f"  uncalibrated                {unc:10.1f} m")
    print(f"  calibrated (perfect sensor) {cal:10.1f} m   (factor {unc / cal:.2f})")
    for c in report.claims(results):
        print(f"  [{c[3]:>10}] {c[0]}")
    print(f"Wrote {out / 'results.json'}, {out / 'REPORT.md'}, the figures and {res['store'].out} "
          f"in {time.time() - t_start:.0f} s.")
    return 0
