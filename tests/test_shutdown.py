"""SIGINT and SIGTERM stop the services cleanly: exit code 0, sessions closed, outputs written.

Real processes, real signals: ``qhil run`` (embedded) mid-flight, a
``qhil navigator`` process that has started the clock with its emulators
connected over Zenoh on a free loopback port, and ``qhil run --can`` (process
mode: a router and four service processes) stopped with one signal.
"""
from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from procs import describe, kill_collect, kill_group, popen

QHIL = [sys.executable, "-m", "services.cli.app"]


def _listening(endpoint: str) -> bool:
    """Whether something accepts TCP connections on a ``tcp/127.0.0.1:PORT`` endpoint."""
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", int(endpoint.rsplit(":", 1)[1]))) == 0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for_line(proc: subprocess.Popen, needle: str, timeout_s: float) -> list[str]:
    """Read ``proc``'s stderr until a line contains ``needle``; the lines read."""
    lines, deadline = [], time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        if not line:
            break
        lines.append(line)
        if needle in line:
            return lines
    raise AssertionError(f"no {needle!r} within {timeout_s} s: {''.join(lines)}")


def wait_until(cond, timeout_s: float, what: str, poll_s: float = 0.1):
    """Poll ``cond()`` until it is true; fail naming ``what`` was waited for after ``timeout_s`` s."""
    deadline = time.monotonic() + timeout_s
    while True:
        got = cond()
        if got:
            return got
        if time.monotonic() > deadline:
            raise AssertionError(f"waited {timeout_s} s for {what}; it did not happen")
        time.sleep(poll_s)


class AltimeterWatch:
    """A Zenoh client session on ``endpoint`` counting the altimeter samples on the bus (the emulators'
    clock has started once one is there)."""

    def __init__(self, endpoint: str):
        from protocols import zenoh_messages as zm
        from services.bus.connections import open_zenoh
        self.n = 0
        self._session = open_zenoh(endpoint, False, mode="client")
        self._sub = self._session.declare_subscriber(zm.key_altimeter("qhil1"), self._got)

    def _got(self, _sample) -> None:
        self.n += 1

    def close(self) -> None:
        self._sub.undeclare()
        self._session.close()


def mavlink_position_count(sock: socket.socket) -> int:
    """GLOBAL_POSITION_INT (id 33) packets read so far from a non-blocking UDP socket: one per solution."""
    n = 0
    while True:
        try:
            data = sock.recv(65536)
        except BlockingIOError:
            return n
        if len(data) >= 10 and data[0] == 0xFD and int.from_bytes(data[7:10], "little") == 33:
            n += 1


def _signal_and_wait(p: subprocess.Popen, sig) -> tuple[str, str]:
    """Send ``sig`` to ``p``; its (stdout, stderr) once it has exited, with exit code 0.

    Waited on for longer than ``qhil run`` gives its services to stop (SERVICE_STOP_S, then the stuck one's
    stacks on SIGUSR2 and a kill): a service that hangs in its shutdown then fails the test with its threads'
    stacks in the message, not with a bare timeout (seen once in a clean-clone CI: the process-mode navigator
    had not exited 60 s after the run's SIGINT: its input queue, services.bus.common.input_queue)."""
    from services.cli.pipeline import SERVICE_STOP_S, STACK_DUMP_S
    p.send_signal(sig)
    try:
        stdout, stderr = p.communicate(timeout=SERVICE_STOP_S + STACK_DUMP_S + 30)
    except subprocess.TimeoutExpired as exc:
        raise AssertionError(f"{describe(p)!r} had not exited {exc.timeout:g} s after {sig!r}:\n"
                             f"{(exc.stderr or b'')[-6000:]!r}") from None
    assert p.returncode == 0, stderr
    return stdout, stderr


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_qhil_run_embedded_stops_cleanly_mid_run(tmp_path, sig):
    out = tmp_path / "run"
    mav = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    mav.bind(("127.0.0.1", 0))
    mav.setblocking(False)
    p = popen(QHIL + ["run", "--speed", "1", "--duration", "600", "--mavlink",
                      f"udpout:127.0.0.1:{mav.getsockname()[1]}", "--out", str(out)],
              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_for_line(p, "embedded pipeline", 120)
        seen = [0]

        def two_solutions_or_exit() -> bool:
            seen[0] += mavlink_position_count(mav)
            return seen[0] >= 2 or p.poll() is not None

        # mid-flight: the navigator has put out solutions (counted on its MAVLink stream)
        wait_until(two_solutions_or_exit, 120, "two GLOBAL_POSITION_INT solutions on the MAVLink stream")
        assert p.poll() is None, "qhil run ended before it was signalled"
        t0 = time.monotonic()
        stdout, stderr = _signal_and_wait(p, sig)
    finally:
        mav.close()
        kill_group(p)  # exited on the signal, or left running by a failed check: waited for (30 s at most)
    assert time.monotonic() - t0 < 60  # _signal_and_wait's own limit: it stopped, not timed out
    assert "qhil run:" in stdout and "IMU samples received" in stdout
    sol = np.load(out / "run_solutions.npz")
    assert 0 < len(sol["t_ns"]) < 600 * 10  # stopped mid-run, what it had is saved


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_navigator_process_stops_cleanly_with_emulators_connected(tmp_path, sig):
    zenoh = f"tcp/127.0.0.1:{free_port()}"
    common = ["--speed", "1", "--duration", "600", "--zenoh", zenoh]
    nav = popen(QHIL + ["navigator", "--can", f"virtual:nav-{sig}", "--listen", "--out",
                        str(tmp_path)] + common, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    emus, watch = [], None
    try:
        wait_until(lambda: nav.poll() is not None or _listening(zenoh), 120, f"the navigator listening on {zenoh}")
        emus = [popen(QHIL + cmd + common, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                for cmd in (["imu", "--can", f"virtual:imu-{sig}"], ["cold-atom"], ["altimeter"])]
        watch = AltimeterWatch(zenoh)
        # the clock has started and the navigator has had altimeter samples: three on the bus (1 Hz of
        # data) means the navigator's subscriber, on the same session graph, has had at least two
        wait_until(lambda: watch.n >= 3 or nav.poll() is not None, 180, "three altimeter samples on the bus")
        assert nav.poll() is None and all(e.poll() is None for e in emus)
        nav.send_signal(sig)
        _, nav_err = nav.communicate(timeout=30)
        assert nav.returncode == 0, nav_err
        assert "navigator:" in nav_err
        assert (tmp_path / "navigator.npz").exists()
        counters = json.loads(str(np.load(tmp_path / "navigator.npz")["counters"]))
        assert counters["altimeter.received"] > 0  # the clock had started: the emulators were streaming
        for e in emus:
            e.send_signal(sig)
        for e in emus:
            _, err = e.communicate(timeout=30)
            assert e.returncode == 0, err
    finally:
        if watch is not None:
            watch.close()
        for p in [nav] + emus:
            kill_group(p)  # exited on the signal, or left running by a failed check: waited for (30 s at most)


def _processes_with(token: str) -> list[str]:
    """Command lines of the live processes whose arguments contain ``token``."""
    out = []
    for pid in filter(str.isdigit, __import__("os").listdir("/proc")):
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                args = f.read().decode(errors="replace").split("\0")
            with open(f"/proc/{pid}/stat") as f:
                if f.read().rsplit(")", 1)[1].split()[0] == "Z":
                    continue
        except OSError:
            continue
        if token in args:
            out.append(" ".join(args))
    return out


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_qhil_run_process_mode_stops_every_process_cleanly(tmp_path, sig):
    """``qhil run --can`` starts a router and four service processes; one signal to it stops them all,
    each with exit code 0 (the run repeats its SIGINT every SIGINT_REPEAT_S to those still running: their handlers take it twice), and leaves none behind.
    The CAN channel is python-can ``virtual`` (per process: the navigator gets no IMU data), which is
    enough for the processes, their Zenoh sessions through the router and the shutdown path."""
    zenoh = f"tcp/127.0.0.1:{free_port()}"
    p = popen(QHIL + ["run", "--can", f"virtual:pm-{sig}", "--speed", "1", "--duration", "600",
                      "--mavlink", "", "--zenoh", zenoh, "--out", str(tmp_path / "run")],
              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while len(_processes_with(zenoh)) < 6:  # run, router, navigator, imu, cold-atom, altimeter
            assert time.monotonic() < deadline and p.poll() is None, _processes_with(zenoh)
            time.sleep(0.2)
        watch = AltimeterWatch(zenoh)
        try:  # the emulators are streaming: the clock has started and altimeter samples are on the bus
            wait_until(lambda: watch.n >= 2 or p.poll() is not None, 180, "two altimeter samples via the router")
        finally:
            watch.close()
        assert p.poll() is None
        stdout, stderr = _signal_and_wait(p, sig)
        assert "exited with code" not in stderr, stderr
        for name in ("imu-emulator: sent", "cold-atom-emulator: sent", "altimeter-emulator: sent", "navigator:"):
            assert name in stderr, stderr
        assert "qhil run:" in stdout
        assert _processes_with(zenoh) == []
    finally:
        # only now, after the check that the run itself left none behind: its process group (the run had it
        # not stopped, and any service it left) killed
        kill_group(p)


STORM = """
import sys, threading, time
sys.path.insert(0, {root!r})
from services.bus.common import install_signal_handlers
stop = threading.Event()
install_signal_handlers(stop)
print("ready", flush=True)
seen, end = 0, time.monotonic() + {run_s}
while time.monotonic() < end:
    stop.wait(0.0002)  # the pacer's sleep, where a signal lands most of the time
    if stop.is_set():
        seen += 1
        stop.clear()
print(seen, flush=True)
"""


def test_a_storm_of_signals_never_deadlocks_the_stop_event(tmp_path):
    """Thousands of SIGINTs (one every 0-1 ms for 3 s) at random moments of ``stop.wait()``: each sets the
    event and none hangs or kills the process.  A handler that set the event itself, in the main thread,
    waited forever for the lock that its own interrupted ``wait`` held whenever a signal fell between
    the re-acquire and the release (seen: an altimeter emulator that never stopped), and the signals
    that came meanwhile nested handlers until a RecursionError: that handler failed this test in 2 of
    3 runs here, by a hang or by dying of the signal."""
    from pathlib import Path
    proc = popen([sys.executable, "-c", STORM.format(root=str(Path(__file__).resolve().parents[1]), run_s=4.0)],
                 stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        rng = np.random.default_rng(7)
        end = time.monotonic() + 3.0
        sent = 0
        while time.monotonic() < end:
            proc.send_signal(signal.SIGINT)
            sent += 1
            time.sleep(rng.uniform(0.0, 0.001))
        try:
            out, _ = proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            kill_collect(proc)
            pytest.fail(f"the process hung in its stop event after {sent} signals (waited 30 s for its exit)")
    finally:
        kill_group(proc)
    assert proc.returncode == 0
    assert int(out.strip()) >= 1, "no signal set the event"


EARLY = """
import os, signal, sys, time
sys.path.insert(0, {root!r})
signal.signal(signal.SIGINT, {sigint_at_start})
from services.cli import early_stop
early_stop.stop_quietly_until_ready({command!r})
os.kill(os.getpid(), signal.{sig})
time.sleep(10)
print("not stopped", flush=True)
"""


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
@pytest.mark.parametrize("command", ["navigator", "replay"])
def test_a_service_signalled_before_it_is_ready_stops_quietly(command, sig):
    """A service command signalled before its own handlers exist (while it imports) exits 0 at once with one
    line and no traceback; a command that ``qhil run`` does not start keeps Python's behaviour (SIGINT:
    KeyboardInterrupt, which exits with -SIGINT; SIGTERM: killed by it).  Started as from a terminal (SIGINT
    at Python's default, whatever this test process inherited)."""
    from pathlib import Path
    code = EARLY.format(root=str(Path(__file__).resolve().parents[1]), command=command, sig=sig,
                        sigint_at_start="signal.default_int_handler")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    if command == "navigator":
        assert (r.returncode, r.stdout) == (0, ""), r
        assert r.stderr == f"qhil navigator: stopped before it started ({sig})\n"
    else:
        assert r.returncode == -getattr(signal, sig) and r.stdout == "", r


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_a_service_started_with_sigint_ignored_keeps_it_ignored_but_stops_on_sigterm(sig):
    """A service started with SIGINT ignored (a shell's background job, ``nohup``) keeps ignoring it while
    it starts (the launcher's choice), and SIGTERM still stops it quietly."""
    from pathlib import Path
    code = EARLY.format(root=str(Path(__file__).resolve().parents[1]), command="navigator", sig=sig,
                        sigint_at_start="signal.SIG_IGN").replace("time.sleep(10)", "time.sleep(1)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    if sig == "SIGINT":
        assert (r.returncode, r.stdout, r.stderr) == (0, "not stopped\n", ""), r
    else:
        assert (r.returncode, r.stdout) == (0, ""), r
        assert r.stderr == "qhil navigator: stopped before it started (SIGTERM)\n"


SLOW_START = """
import os, signal, sys, time
sys.path.insert(0, {root!r})
open({ready!r}, "w").close()
time.sleep(1.0)  # the interpreter's start-up and the first imports, before services/cli/app.py installs its handler
from services.cli import early_stop
early_stop.stop_quietly_until_ready("imu")
time.sleep(10)
print("not stopped", flush=True)
"""


@pytest.mark.parametrize("sig", ["SIGINT", "SIGTERM"])
def test_a_service_spawned_by_qhil_run_holds_a_signal_sent_during_its_start_up(tmp_path, sig):
    """What ``qhil run`` sends a service before its first line has run: started by ``early_stop.spawn`` (as
    services/cli/pipeline.py starts every service), the signal waits until the early handler is there, which then
    ends it quietly (one line, exit 0).  Started by a bare ``Popen`` the same signal lands in the start-up: a
    KeyboardInterrupt traceback for SIGINT (and Python's exit by -SIGINT), death by SIGTERM (a failed service
    to ``qhil run``;
    seen in a loaded host-suite run, SIGINT during ``import logging``)."""
    from pathlib import Path
    from services.cli import early_stop
    ready = tmp_path / "ready"
    code = SLOW_START.format(root=str(Path(__file__).resolve().parents[1]), ready=str(ready))
    for start in (early_stop.spawn, subprocess.Popen):
        ready.unlink(missing_ok=True)
        # started as from a terminal: SIGINT not ignored, whatever this process inherited (a CI shell's background
        # job ignores it, and a child would inherit that and keep it ignored, by the early stop's own rule)
        inherited = signal.signal(signal.SIGINT, signal.default_int_handler)
        try:
            p = start([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        finally:
            signal.signal(signal.SIGINT, inherited)
        wait_until(ready.exists, 60, "the child's first line")
        p.send_signal(getattr(signal, sig))
        out, err = p.communicate(timeout=60)
        if start is early_stop.spawn:
            assert (p.returncode, out, err) == (0, "", f"qhil imu: stopped before it started ({sig})\n")
        elif sig == "SIGINT":
            assert p.returncode == -signal.SIGINT and "KeyboardInterrupt" in err, (p.returncode, err)
        else:
            assert p.returncode == -signal.SIGTERM, (p.returncode, err)
    # the parent's own mask is as it was
    assert not signal.pthread_sigmask(signal.SIG_BLOCK, set()) & early_stop.HELD


def test_qhil_run_process_mode_stopped_while_its_services_start(tmp_path):
    """``qhil run --can`` stopped half a second after its services were spawned (they are importing: a second
    or more here) exits 0, says it was stopped before the navigator started, leaves no process and prints no
    traceback.  Before, the services died of KeyboardInterrupt wherever their imports were and the run failed
    with exit code 1 (seen with a SIGINT 8 s after a run's start on a loaded machine)."""
    zenoh = f"tcp/127.0.0.1:{free_port()}"
    p = popen(QHIL + ["run", "--can", "virtual:early", "--speed", "1", "--duration", "600",
                      "--mavlink", "", "--zenoh", zenoh, "--out", str(tmp_path / "run")],
              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_until(lambda: len(_processes_with(zenoh)) >= 6 or p.poll() is not None, 120,
                   "the run, its router and its four services as processes")
        time.sleep(0.5)
        assert p.poll() is None
        stdout, stderr = _signal_and_wait(p, signal.SIGINT)
        assert "Traceback" not in stderr and "exited with code" not in stderr, stderr
        assert "stopped" in stdout + stderr, (stdout, stderr)  # by one of the early ways, whichever it met
        assert _processes_with(zenoh) == []
    finally:
        kill_group(p)


SLOW_HANDLER = """
import queue, signal, sys, threading, time
sys.path.insert(0, {root!r})
from services.bus.common import input_queue
q = input_queue()
signal.signal(signal.SIGALRM, lambda signum, frame: time.sleep(0.05))  # a handler that outlasts the timeout
timer = threading.Timer(5.0, q.put, args=("a put 5 s later",))
timer.daemon = True
timer.start()
signal.setitimer(signal.ITIMER_REAL, 0.005)  # lands inside the get
t = time.monotonic()
try:
    got = q.get(timeout=0.02)
except queue.Empty:
    got = "Empty"
print(got.replace(" ", "_"), round(time.monotonic() - t, 3), flush=True)
"""


def test_the_input_queue_times_out_when_a_signal_handler_outlasts_its_timeout():
    """The services' input queue (``services.bus.common.input_queue``, the navigator's loop polls it every 20 ms)
    times out as asked when a signal lands in ``get(timeout=0.02)`` and its handler takes 50 ms, with no item
    ever put in that time.  CPython 3.10-3.12's ``queue.SimpleQueue``, which the navigator used, waits there
    until the next put instead (5 s later in this test; forever in a navigator whose inputs had stopped: its
    SIGINT handler ran, but the loop never came back to see the stop event)."""
    from pathlib import Path
    code = SLOW_HANDLER.format(root=str(Path(__file__).resolve().parents[1]))
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    got, seconds = r.stdout.rsplit(maxsplit=1)
    assert got == "Empty" and float(seconds) < 2.0, r.stdout
