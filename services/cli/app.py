"""The ``qhil`` command: one entry point, one subcommand per job.

The navigation core (:mod:`hil.study.cli`):

    qhil reproduce     the Monte Carlo study of Wright et al. 2022, results and a report
    qhil benchmark     speed and memory figures of the navigation core
    qhil sweep         a sweep file of cases x realisations, locally or on a Dask scheduler; Parquet results

The services (:mod:`services.cli.commands`, which lists the options they share):

    qhil run           the whole pipeline: emulators, navigator, MAVLink out; a summary and a plot
    qhil faults        the fault matrix: each fault kind through the embedded pipeline, a table
    qhil imu           IMU emulator: 200 Hz increments on CAN
    qhil cold-atom     cold-atom sensor emulator: window measurements on Zenoh
    qhil altimeter     altimeter emulator: altitude on Zenoh
    qhil router        a Zenoh router on 127.0.0.1 for the services to connect to
    qhil navigator     navigator: CAN + Zenoh in, MAVLink + Zenoh out
    qhil record        record every bus to MCAP
    qhil recover       salvage a recording whose recorder died
    qhil replay        put a recording back on the buses, or --check it against the core
    qhil export-can    a recording's CAN frames as candump .log, .asc, .blf, .csv or .trc
    qhil export-mavlink  a recording's MAVLink packets as a tlog (mavlogdump, MAVExplorer)
    qhil export-ros2   a recording as a ROS bag: rosbag2 (MCAP, CDR) or --format ros1
    qhil view          live view in Foxglove: the Zenoh key space as Foxglove WebSocket on 127.0.0.1

``qhil COMMAND --help`` gives each command's options.  Start-up is fast: only the
command being run has its parser built and its modules imported (``qhil --help``
imports neither numba nor scipy).  Logging is configured here, once: every
service's warnings go to stderr as ``LOGGER LEVEL: message`` (e.g.
``qhil.navigator WARNING: ...``); results are printed.
"""
from __future__ import annotations

import sys

from services.cli import early_stop

if __name__ == "__main__":  # python -m services.cli.app (how qhil run starts its services): before the imports below
    early_stop.stop_quietly_until_ready(early_stop.command_of(sys.argv[1:]))

import argparse  # noqa: E402  (after the early stop: see above)
import logging  # noqa: E402

from hil.study import cli as core_cli
from services.cli import command_common, commands

LOG_FORMAT = "%(name)s %(levelname)s: %(message)s"


def enable_crash_reports() -> None:
    """faulthandler on in every ``qhil`` process: a crash in native code (SIGSEGV, SIGFPE, SIGABRT, SIGBUS,
    SIGILL) prints every thread's Python stack to stderr before the process dies, and SIGUSR2 prints them
    without stopping it (``qhil run`` asks that of a service that does not stop when told, before it kills it)."""
    import faulthandler
    import io
    import signal
    # the process's own stderr: sys.stderr may be replaced by an object without a file descriptor
    # (main() called from Python with its output captured), which faulthandler cannot write to
    for stream in (sys.stderr, sys.__stderr__):
        try:
            stream.fileno()
        except (AttributeError, ValueError, io.UnsupportedOperation):
            continue
        faulthandler.enable(stream, all_threads=True)
        if hasattr(signal, "SIGUSR2"):
            faulthandler.register(signal.SIGUSR2, stream, all_threads=True)
        return


def configure_logging(level: int = logging.WARNING) -> None:
    """The command line's logging: stderr, :data:`LOG_FORMAT`, warnings and above (once per process)."""
    logging.basicConfig(level=level, format=LOG_FORMAT, stream=sys.stderr)


class OneLineParser(argparse.ArgumentParser):
    """An argparse parser whose usage errors are one line on stderr (``PROG: error: MESSAGE``), exit code 2;
    ``--help`` still prints the usage.  Subparsers are of the same class."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {' '.join(message.split())}\n")


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The ``qhil`` parser; ``only``: build that subcommand in full and the others as names only
    (None: all in full; "": none)."""
    parser = OneLineParser(prog="qhil",
                                     description="Hardware-in-the-loop emulator for quantum-aided inertial navigation")
    sub = parser.add_subparsers(dest="command", required=True)
    core_cli.add_commands(sub, only)
    commands.add_commands(sub, only)
    return parser


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    enable_crash_reports()
    command = early_stop.command_of(argv)
    early_stop.stop_quietly_until_ready(command)
    configure_logging()
    parser = build_parser(command)
    try:
        # every option's bounds (services.cli.command_common.check_options) before the command imports anything heavy
        command_common.check_options(parser.parse_args(argv))
        return core_cli.run_parsed(parser, argv)
    except ValueError as exc:
        print(f"qhil: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a file that cannot be read or written: say which, and why
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"qhil: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
