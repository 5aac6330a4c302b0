"""Subprocesses of the tests: each in a process group of its own, every wait bounded, the group killed at the end.

A ``qhil run`` the test starts may itself start a router and service processes; when the test ends, fails
or times out, killing only the process it started would leave those behind (holding ports, CPU, the test's
pipes).  So every process a test starts goes through :func:`popen` (a new session: its own process group,
which its children inherit) and is cleaned up with :func:`kill_group` (SIGKILL to that whole group, then a
bounded wait).  Signals a test *means* to send (SIGINT, SIGTERM, SIGKILL as the thing under test) still go
to the process itself with ``p.send_signal``; the group kill is for cleanup and timeouts only.

- ``popen(args, **kw)``: ``subprocess.Popen(args, start_new_session=True, **kw)``.
- ``kill_group(p, timeout=30)``: SIGKILL to ``p``'s process group (whether ``p`` is still running or has
  exited: its group may still hold children), wait for ``p`` at most ``timeout`` s, close its pipes.
- ``kill_collect(p, timeout=30)``: the group killed, and ``(stdout, stderr)``: what ``p`` had written (what an
  earlier ``communicate`` that timed out had read included), read for at most ``timeout`` s.
- ``finish(p, timeout)``: ``p.communicate(timeout=timeout)``; when ``p`` has not finished by then its group is
  killed and an AssertionError names the command, the limit and the tail of its stderr and stdout.
- ``started(args, **kw)``: a context manager: the :func:`popen` process, its group killed on exit.

The group's id is ``p.pid``.  While ``p`` has not been reaped (``p.returncode is None``) that id cannot be
reused; once it has been reaped and its group is empty, the id could in principle be given to an unrelated
new group leader before the cleanup (a full wrap of the kernel's pid numbers in between): accepted here.
"""
from __future__ import annotations

import contextlib
import os
import signal
import subprocess
from typing import Iterator

TAIL_CHARS = 3000
"""How much of a timed-out process's stderr and stdout the failure message shows (its end)."""


def popen(args, **kw) -> subprocess.Popen:
    """``subprocess.Popen(args, **kw)`` in a new session (its own process group, inherited by its children)."""
    return subprocess.Popen(args, start_new_session=True, **kw)


def _killpg(p: subprocess.Popen) -> None:
    try:
        os.killpg(p.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):  # the group is empty (or, once reaped, not ours any more)
        pass


def _close_pipes(p: subprocess.Popen) -> None:
    for f in (p.stdin, p.stdout, p.stderr):
        if f is not None:
            with contextlib.suppress(OSError, ValueError):
                f.close()


def kill_group(p: subprocess.Popen, timeout: float = 30.0) -> None:
    """SIGKILL to ``p``'s whole process group (``p`` and whatever it started that is still there), then wait
    for ``p`` at most ``timeout`` s (raises ``subprocess.TimeoutExpired`` past that) and close its pipes."""
    _killpg(p)
    try:
        p.wait(timeout)
    finally:
        _close_pipes(p)


def kill_collect(p: subprocess.Popen, timeout: float = 30.0) -> tuple:
    """Kill ``p``'s group and return ``(stdout, stderr)`` as :meth:`~subprocess.Popen.communicate` gives them
    (``None`` for a stream not piped), read for at most ``timeout`` s; the group is killed again after."""
    _killpg(p)
    try:
        out, err = p.communicate(timeout=timeout)
    except (subprocess.TimeoutExpired, ValueError, OSError):  # a pipe held open elsewhere, or already closed
        out, err = None, None
    kill_group(p, timeout)
    return out, err


def _tail(data) -> str:
    if data is None:
        return ""
    if isinstance(data, bytes):
        data = data.decode(errors="replace")
    return data[-TAIL_CHARS:]


def describe(p: subprocess.Popen) -> str:
    """The command line of ``p``, as one string."""
    args = p.args
    return args if isinstance(args, (str, bytes)) else " ".join(map(str, args))


def finish(p: subprocess.Popen, timeout: float) -> tuple:
    """``p.communicate(timeout=timeout)``: ``(stdout, stderr)`` once ``p`` has exited.  When it has not within
    ``timeout`` s its process group is killed and an AssertionError says so, with the end of its output."""
    try:
        return p.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        out, err = kill_collect(p)
        raise AssertionError(f"TIMEOUT: {describe(p)!r} did not finish within {timeout:g} s (its process group "
                             f"was killed)\n--- stderr (end) ---\n{_tail(err)}\n--- stdout (end) ---\n{_tail(out)}"
                             ) from None


@contextlib.contextmanager
def started(args, **kw) -> Iterator[subprocess.Popen]:
    """``with started(args, ...) as p:`` the :func:`popen` process; its whole group killed when the block ends."""
    p = popen(args, **kw)
    try:
        yield p
    finally:
        kill_group(p)
