"""The navigation core's subcommands of ``qhil``: ``reproduce``, ``benchmark`` and ``sweep``.

    qhil reproduce --out DIR [--realisations N] [--duration SECONDS] [--seed N]
                   [--noise-convention density|per-sample] [--calibration running|window|both|ekf|bound]
                   [--mechanisation euler|quaternion] [--scenario FILE] [--no-matrix] [--workers N]
    qhil benchmark [--realisations N] [--full-study]
    qhil sweep ...   a sweep file of cases x realisations (options: hil/study/sweep_cli.py)

The ``qhil`` entry point is :func:`services.cli.app.main`, which adds these to the
services' subcommands (the layers point one way: this module knows nothing of
``services/``).  ``python -m hil.study.cli`` runs these alone (the benchmark's full
study starts ``reproduce`` that way).  Importing this module is cheap: a command's
parser is built, and the core (numba, scipy) imported, only when that command runs.
"""
from __future__ import annotations

import argparse
import sys

COMMANDS = {"reproduce": "run the Monte Carlo study of Wright et al. 2022 and write a report",
            "benchmark": "speed and memory figures of the navigation core",
            "sweep": "run a sweep file of cases x realisations on every core or a Dask scheduler; Parquet results"}
"""Subcommand -> its one-line help."""


def _reproduce(args) -> int:
    from hil.study.sweep_cli import reproduce  # the shipped paper-study sweep, then REPORT.md
    return reproduce(args)


def _benchmark(args) -> int:
    from hil.study import benchmark
    return benchmark.main(args)


CALIBRATIONS = ("running", "window", "both", "ekf", "bound")
"""``--calibration``: :data:`hil.kernel.CAL_MODES` but "none", named here so that the parser imports no numba
(tests/test_cli.py holds the two equal)."""
MECHANISATIONS = ("euler", "quaternion")
"""``--mechanisation``: the keys of :data:`hil.strapdown.MECHANISATIONS`, named here for the same reason."""


def _add_reproduce(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="output directory for results.json, REPORT.md and figures")
    p.add_argument("--realisations", type=int, default=50, help="realisations per case (default 50)")
    p.add_argument("--duration", type=float, default=None, help="flight duration in s (default: to the destination)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--scenario", default=None, help="scenario TOML file or shipped name (default brighton-edinburgh)")
    p.add_argument("--noise-convention", choices=("density", "per-sample"), default="density")
    p.add_argument("--calibration", choices=CALIBRATIONS, default="both")
    p.add_argument("--mechanisation", choices=MECHANISATIONS, default="euler")
    p.add_argument("--no-matrix", action="store_true", help="skip the noise-convention x calibration-mode matrix")
    p.add_argument("--workers", type=int, default=2, help="local worker processes (default 2)")
    p.set_defaults(func=_reproduce)


def _add_benchmark(b: argparse.ArgumentParser) -> None:
    b.add_argument("--realisations", type=int, default=50)
    b.add_argument("--full-study", action="store_true", help="also time the whole reproduce with 50 realisations")
    b.set_defaults(func=_benchmark)


def _add_sweep(p: argparse.ArgumentParser) -> None:
    from hil.study.sweep_cli import add_arguments  # qhil sweep: hil/study/sweep_cli.py
    add_arguments(p)


def add_commands(sub, only: str | None = None) -> None:
    """Register ``reproduce``, ``benchmark`` and ``sweep`` on an argparse ``add_subparsers`` object.

    ``only``: the command being run; the others get only their name and help (enough for
    ``qhil --help``), so that building the parser imports nothing heavy.  None: all in full.
    """
    for name, add in (("reproduce", _add_reproduce), ("benchmark", _add_benchmark), ("sweep", _add_sweep)):
        p = sub.add_parser(name, help=COMMANDS[name])
        if only is None or only == name:
            add(p)


def command_of(argv) -> str:
    """The subcommand named on a command line (its first word that is not an option); "" if none,
    which as ``add_commands``' ``only`` builds no command in full (``qhil --help``)."""
    return next((a for a in argv if not a.startswith("-")), "")


def run_parsed(parser: argparse.ArgumentParser, argv) -> int:
    """Parse ``argv``, check the options every command shares, run the command.

    A :class:`ValueError` from the command (a bad option or file found late) is one
    line on stderr and exit code 2.
    """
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


def main(argv=None) -> int:
    """``python -m hil.study.cli``: the core's subcommands alone (the full ``qhil`` is :func:`services.cli.app.main`)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = argparse.ArgumentParser(prog="python -m hil.study.cli", description="The navigation core's commands of qhil")
    add_commands(parser.add_subparsers(dest="command", required=True), command_of(argv))
    return run_parsed(parser, argv)


if __name__ == "__main__":
    sys.exit(main())
