"""A run's or a service's first seconds: SIGINT or SIGTERM before it can stop cleanly ends it quietly.

``qhil run`` starts each service as a ``python -m services.cli.app COMMAND`` process and stops them all with
SIGINT (services/cli/pipeline.py); a run stopped in its first seconds finds them still importing.  This module
imports nothing but the standard library, so ``services/cli/app.py`` installs its handler before its own imports.
Even that leaves the interpreter's own start-up (tens of ms, seconds on a loaded machine) before the first
line of ``services/cli/app.py``, where a SIGINT raised KeyboardInterrupt in an import (seen once in ten loaded
host-suite runs).  So ``qhil run`` starts each service with SIGINT and SIGTERM blocked (:func:`spawn`): a
signal sent before the handler is there stays pending, and :func:`stop_quietly_until_ready` unblocks them
once it is, when the pending one is taken by it.
"""
from __future__ import annotations

import os
import signal
import threading

COMMANDS = ("run", "navigator", "imu", "cold-atom", "altimeter", "record", "router")
"""``qhil run`` and the commands it starts as processes (services/cli/pipeline.py), which it stops with SIGINT."""


def stop_quietly_until_ready(command: str) -> None:
    """For one of :data:`COMMANDS`, SIGINT or SIGTERM before the command installs its own handlers (while it
    imports and opens its buses: tens of seconds on a slow machine) ends it at once with exit code 0 and one
    line on stderr: nothing has started yet, so nothing is lost.  Without this, Python's default handler raised
    KeyboardInterrupt wherever the import was (tracebacks, exit 1 or -2, and so a failed ``qhil run`` when it
    was stopped in its first seconds: seen with a SIGINT to a process-mode run 8 s after its start).  The
    service's own handler (:func:`services.bus.common.install_signal_handlers`) replaces this one; like the
    truth's (:func:`services.cli.command_common._flight`), it leaves with ``os._exit`` and raises nothing.  Only in
    the main thread, and each signal only over its default disposition: a caller's own handler is left alone,
    and so is a signal the process was started with ignored (SIGINT in a shell's background job or under
    ``nohup``), which the service's own handler takes over later as before."""
    if command not in COMMANDS or threading.current_thread() is not threading.main_thread():
        return

    def stopped(signum, frame):
        os.write(2, f"qhil {command}: stopped before it started ({signal.Signals(signum).name})\n".encode())
        os._exit(0)
    for sig, default in ((signal.SIGINT, signal.default_int_handler), (signal.SIGTERM, signal.SIG_DFL)):
        if signal.getsignal(sig) is default:
            signal.signal(sig, stopped)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, HELD)  # started by spawn(): a signal held until now is taken here


HELD = {signal.SIGINT, signal.SIGTERM}
"""The signals a service is started with blocked (:func:`spawn`)."""


def spawn(cmd, **popen_kwargs):
    """``subprocess.Popen(cmd, **popen_kwargs)`` of a ``python -m services.cli.app COMMAND`` process with
    :data:`HELD` blocked from its first instruction (a child inherits the signal mask of the thread that
    starts it; the mask is restored here at once): what is sent to it before
    :func:`stop_quietly_until_ready` stays pending until that handler is there."""
    import subprocess
    old = signal.pthread_sigmask(signal.SIG_BLOCK, HELD)
    try:
        return subprocess.Popen(cmd, **popen_kwargs)
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def command_of(argv) -> str:
    """The subcommand named on a command line: its first word that is not an option ("" if none)."""
    return next((a for a in argv if not a.startswith("-")), "")
