"""``qhil run``: the whole pipeline, embedded in one process or as separate processes.

Embedded default (no ``--can``): every service in this process, as threads, over
python-can's ``virtual`` bus and one in-process Zenoh session that listens
nowhere, so it runs on any machine.  With ``--can INTERFACE:CHANNEL`` the same
services start as separate processes (``qhil imu``, ``qhil cold-atom``,
``qhil altimeter``, ``qhil navigator``), the navigator listening on the Zenoh
endpoint and the emulators connecting to it.

At the end it prints, for a person, the horizontal error of the calibrated
navigator against the truth beside the same IMU stream navigated without
calibration, and writes a plot (and, with ``--record``, an MCAP recording).
"""
from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from hil import earth
from hil.flight import Flight
from hil.navigator import Navigator, Solutions
from hil.scenario import Scenario
from protocols.mavlink_mapping import DEFAULT_COMPONENT_ID, DEFAULT_SYSTEM_ID
from services.cli import early_stop
from services.bus.common import DEFAULT_RATE_HZ, EMULATORS, LOCKSTEP, RunOptions
from services.bus.connections import DEFAULT_ZENOH

THREAD_JOIN_S = 5.0
"""Embedded run: wall seconds to wait for each emulator thread once the navigator has finished."""
POLL_S = 0.1
"""Process run: wall seconds between checks of the service processes and the stop event."""
RECORDER_WAIT_S = 30.0
"""Process run: wall seconds the recorder is given to stop by itself (then SIGINT, and as long again)."""
STOP_WAIT_S = 10.0
"""Process run: wall seconds a process is given to exit after SIGINT before it is killed."""
SERVICE_STOP_S = 60.0
"""Process run: wall seconds the services are given to stop cleanly after the run's SIGINT to them
(their outputs written, their sessions closed: seconds, more on a loaded machine) before those still
running are killed and the run fails."""
SIGINT_REPEAT_S = 5.0
"""Process run: while services are still running after the run's SIGINT, it is sent to them again this often
(wall seconds), each time named on stderr.  Their handlers (:func:`services.bus.common.install_signal_handlers`) only
set a stop event, so a second one changes nothing.  It was added for a navigator that did not stop after the
run's SIGINT; the cause was its input queue, not the signal (:func:`services.bus.common.input_queue`), and the
repeat stays as a net whose line says when a service was slow to stop."""
STACK_DUMP_S = 1.0
"""Process run: wall seconds a stuck service is given to print its threads' stacks (SIGUSR2) before it is killed."""


@dataclasses.dataclass
class RunResult:
    """What a pipeline run produced: the navigator's solutions, the replayed uncalibrated ones, counters."""
    calibrated: Solutions
    uncalibrated: Solutions
    counters: dict
    nav_counters: dict
    wall_s: float
    services: dict | None = None
    """Embedded runs: the service objects by name (``navigator``, ``imu-emulator``, ...), for inspection."""


def uncalibrated_replay(scenario: Scenario, initial, imu_t, imu, alt, rate_hz: float) -> Solutions:
    """The received IMU stream navigated again by the core with calibration off."""
    nav = Navigator(scenario.navigator_config(calibration="none", output_rate_hz=rate_hz), initial)
    alt_t = np.array([a[0] for a in alt], np.int64)
    alt_h = np.array([a[1] for a in alt], float)
    return nav.run(imu_t, imu, None, alt_t, alt_h)


def run_embedded(scenario: Scenario, options: RunOptions, mavlink: str | None, framing: str = "fd",
                 rate_hz: float = DEFAULT_RATE_HZ, record: str | None = None, stop: threading.Event | None = None,
                 flight: Flight | None = None, faults=None, checkpoint: str | None = None,
                 signing_key: bytes | None = None, overwrite: bool = False,
                 mavlink_out: dict | None = None, foxglove: tuple[str, int] | None = None,
                 foxglove_allow_remote: bool = False, can_auth_key: bytes | None = None,
                 log_time: str = "scenario", can_channel: str | None = None,
                 fleet: list | None = None) -> RunResult:
    """All services in this process over the virtual CAN bus and an in-process Zenoh session.

    ``record``: an MCAP file to record every bus into (:class:`services.recording.recorder.Recorder`;
    ``overwrite``: it may replace an existing file once finished;
    the navigator's MAVLink is tapped from its own connection).  ``faults``: an
    :class:`services.emulators.faults.FaultConfig` for the emulators (None: no faults).  ``checkpoint``: the
    navigator's checkpoint file (resumed from when present, see :mod:`services.navigator.checkpoint`).
    ``signing_key``: 32 bytes to sign the navigator's MAVLink 2 output with.  ``mavlink_out``: the
    navigator's MAVLink output options (``mavlink_vehicle``, ``gps_input``, ``gps_time_origin_ns`` of
    :class:`services.navigator.service.NavigatorService`); as a vehicle the link speaks as component 1.
    ``foxglove``: (host, port) to serve the live view on for the length of the run
    (:class:`services.view.foxglove_view.FoxgloveView` on the in-process session; loopback unless
    ``foxglove_allow_remote``).  ``can_auth_key``: the authenticated IMU CAN profile's 16-byte key
    (protocols/IMU_CAN_ICD.md section 6), given to the IMU emulator (signs) and the navigator (verifies).
    ``log_time``: the recording's MCAP log time, "scenario" or "receipt" (:mod:`services.recording.store`).
    ``can_channel``: the python-can virtual bus, ``virtual:NAME`` (default: a name of this run's own); another
    node opened on it in this process (a test's hostile node) is on the run's CAN bus.
    ``fleet``: one :class:`services.emulators.fleet.FleetMember` (its vehicle id, seed, IMU base identifier and MAVLink
    system id in place of ``options``'s vehicle and seed and the defaults); several: :func:`run_fleet`.
    """
    return _run_embedded(scenario, options, fleet or [_member(options)], mavlink, framing, rate_hz, record,
                         stop, flight, faults, checkpoint, signing_key, overwrite, mavlink_out, foxglove,
                         foxglove_allow_remote, can_auth_key, log_time, can_channel)[0]


def run_fleet(scenario: Scenario, options: RunOptions, fleet: list, mavlink: str | None, framing: str = "fd",
              rate_hz: float = DEFAULT_RATE_HZ, record: str | None = None, stop: threading.Event | None = None,
              flight: Flight | None = None, faults=None, signing_key: bytes | None = None,
              overwrite: bool = False, mavlink_out: dict | None = None, can_auth_key: bytes | None = None,
              log_time: str = "scenario", can_channel: str | None = None, started=None) -> list[RunResult]:
    """A fleet (:mod:`services.emulators.fleet`) in this process: every vehicle's IMU on one virtual CAN bus, its
    cold-atom sensor and altimeter on one in-process Zenoh session, its own navigator (one thread each)
    sending MAVLink as its own system id to ``mavlink``; one recording of them all.  The options are those
    of :func:`run_embedded`, for every vehicle alike; the results are in the fleet's order.  ``started``: called
    with the list of navigator services (:class:`services.navigator.service.NavigatorService`, in the fleet's order)
    before they run, for a watcher (``benchmarks/bench_fleet.py``)."""
    return _run_embedded(scenario, options, list(fleet), mavlink, framing, rate_hz, record, stop, flight, faults,
                         None, signing_key, overwrite, mavlink_out, None, False, can_auth_key, log_time, can_channel,
                         started)


def _member(options: RunOptions):
    from services.emulators.fleet import FleetMember
    return FleetMember(options.vehicle, options.seed)


def _run_embedded(scenario, options, members, mavlink, framing, rate_hz, record, stop, flight, faults, checkpoint,
                  signing_key, overwrite, mavlink_out, foxglove, foxglove_allow_remote, can_auth_key, log_time,
                  can_channel, started=None) -> list[RunResult]:
    """:func:`run_embedded` and :func:`run_fleet`: one :class:`RunResult` a member of ``members``."""
    from services.bus.connections import CanLink, open_can, open_mavlink, open_zenoh
    from services.emulators.sensors import AltimeterEmulator, ColdAtomEmulator, ImuEmulator
    from services.emulators.faults import FaultConfig
    from services.emulators.fleet import fleet_metadata
    from services.navigator.service import NavigatorService
    from services.recording.store import mavlink_topic
    faults = faults or FaultConfig()
    fault_meta = {**faults.as_dict(), "seed": members[0].seed}
    stop = stop or threading.Event()
    flight = flight or Flight(scenario, options.duration_s)
    channel = can_channel or f"virtual:qhil-{os.getpid()}-{id(stop)}"
    vehicles = [m.vehicle for m in members]
    t_start = time.monotonic()
    with open_zenoh(None, True) as session, CanLink(channel) as link_tx, contextlib.ExitStack() as buses:
        mavlink_out = dict(mavlink_out or {})
        from protocols.mavlink_mapping import VEHICLE_COMPONENT_ID
        component = VEHICLE_COMPONENT_ID if mavlink_out.get("mavlink_vehicle") else DEFAULT_COMPONENT_ID
        mavs = [open_mavlink(mavlink, m.system_id, component) if mavlink else None for m in members]
        recorder = None
        if record:
            from services.recording.recorder import Recorder
            rec_bus = open_can(channel)
            meta = {"mode": "embedded", "framing": framing, "rate_hz": rate_hz, "expect": list(EMULATORS),
                    "faults": fault_meta}
            if len(members) > 1 or members[0].base_id != _member(options).base_id \
                    or members[0].system_id != _member(options).system_id:
                meta["fleet"] = fleet_metadata(members)
            recorder = Recorder(record, session, [("virtual", rec_bus)],
                                dataclasses.replace(options, vehicle=members[0].vehicle, seed=members[0].seed),
                                scenario, overwrite=overwrite, log_time=log_time, metadata=meta,
                                fleet={m.vehicle: m.base_id for m in members})
            recorder.start()
            for m, mav in zip(members, mavs):
                if mav is not None:
                    recorder.tap_mavlink(mav, mavlink_topic(m.vehicle, vehicles))
        emulators, navs = [], []
        for m, mav in zip(members, mavs):
            opts = dataclasses.replace(options, vehicle=m.vehicle, seed=m.seed)
            emulators += [ImuEmulator(flight, opts, link_tx.bus, session, framing, faults=faults, link=link_tx,
                                      can_auth_key=can_auth_key, base_id=m.base_id),
                          ColdAtomEmulator(flight, opts, session, faults),
                          AltimeterEmulator(flight, opts, session)]
            navs.append(NavigatorService(scenario, opts, buses.enter_context(open_can(channel)), session, mav,
                                         EMULATORS, rate_hz, base_id=m.base_id, checkpoint=checkpoint,
                                         signing_key=signing_key, can_auth_key=can_auth_key, **mavlink_out))
        if options.speed == LOCKSTEP:  # the emulators send as fast as the navigators and the recorder take it
            def backlog() -> int:
                return sum(n.backlog() for n in navs) + (rec_bus.queue.qsize() if recorder is not None else 0)
            for e in emulators:
                e.backlog = backlog
        view = None
        if foxglove is not None:
            from services.view.foxglove_view import FoxgloveView
            view = FoxgloveView(session, options.vehicle, *foxglove, allow_remote=foxglove_allow_remote,
                                buses=[("virtual", open_can(channel))], imu_rate_hz=scenario.imu.rate_hz)
            print(f"qhil run: Foxglove live view on ws://{foxglove[0]}:{view.port}", file=sys.stderr, flush=True)
        threads = [threading.Thread(target=e.run, args=(stop,), name=f"{e.name}-{e.options.vehicle}", daemon=True)
                   for e in emulators]
        nav_threads = [threading.Thread(target=n.run, args=(stop,), name=f"navigator-{n.options.vehicle}",
                                        daemon=True) for n in navs[1:]]
        if started is not None:
            started(list(navs))
        for t in threads + nav_threads:
            t.start()
        try:
            navs[0].run(stop)
            for t in nav_threads:
                t.join()
        finally:
            stop.set()
            for t in threads + nav_threads:
                t.join(THREAD_JOIN_S)
            if view is not None:
                view.close()
            for e in emulators:
                if not isinstance(e, ImuEmulator):
                    e.close()
            if recorder is not None:
                recorder.stop()
            for mav in mavs:
                if mav is not None:
                    mav.close()
    wall = time.monotonic() - t_start
    out = []
    for i, nav in enumerate(navs):
        imu_t, imu = nav.received_imu()
        unc = uncalibrated_replay(scenario, nav.initial, imu_t, imu, nav.alt_log, rate_hz)
        out.append(RunResult(nav.all_solutions(), unc, nav.counters.snapshot(), nav.nav.counters, wall,
                             {"navigator": nav, **{e.name: e for e in emulators[3 * i:3 * i + 3]}}))
    return out


def _forward(stream) -> None:
    """Copy a child's piped stderr to ours, line by line, until it closes."""
    for line in stream:
        sys.stderr.write(line)


def run_processes(scenario_path: str | None, options: RunOptions, can: str, zenoh: str | None, mavlink: str | None,
                  framing: str, rate_hz: float, out_dir: Path, record: str | None = None,
                  stop: threading.Event | None = None, checkpoint: str | None = None,
                  signing_key_file: str | None = None, zenoh_config: str | None = None,
                  fault_args: list[str] | None = None, overwrite: bool = False,
                  navigator_args: list[str] | None = None, can_auth_key_file: str | None = None,
                  log_time: str = "scenario", fleet: list | None = None) -> int:
    """Start each service as its own ``qhil`` process and wait for them; returns the worst exit code.

    Without ``zenoh_config`` a ``qhil router`` process listens on ``zenoh`` first and every
    service connects to it, so any one of them can die and come back without cutting the
    others off.  With ``zenoh_config`` (TLS, credentials: a client's file) the services connect
    as the file says, to a router started beforehand (``qhil router --zenoh-config ...``).
    ``signing_key_file``: passed to the navigator as ``--mavlink-signing-key``; ``fault_args``
    (``--fault``/``--faults`` options) to the IMU and cold-atom emulators; ``can_auth_key_file``: to the IMU
    emulator and the navigator as ``--can-auth-key``.

    ``fleet``: the vehicles (:class:`services.emulators.fleet.FleetMember`, default the one of ``options``): four
    services each (``--vehicle``, ``--seed``, ``--base-id``, the navigator's ``--system-id``), a navigator's
    saved run in ``out_dir`` (one vehicle) or ``out_dir/<vehicle>`` (a fleet), one recorder for them all."""
    exe = [sys.executable, "-m", "services.cli.app"]
    members = list(fleet or [_member(options)])
    shared = ["--speed", str(options.speed)]
    shared += ["--zenoh", zenoh] if zenoh else []
    shared += ["--zenoh-config", zenoh_config] if zenoh_config else []
    if options.duration_s:
        shared += ["--duration", str(options.duration_s)]
    if scenario_path:
        shared += ["--scenario", scenario_path]
    faults = list(fault_args or [])
    can_auth = ["--can-auth-key", can_auth_key_file] if can_auth_key_file else []
    cmds, names = [], []
    for m in members:
        common = ["--vehicle", m.vehicle, "--seed", str(m.seed)] + shared
        nav_out = out_dir if len(members) == 1 else out_dir / m.vehicle
        nav_out.mkdir(parents=True, exist_ok=True)
        (nav_out / "navigator.npz").unlink(missing_ok=True)  # an earlier run's: never summarised as this run's
        imu_id = ["--base-id", str(m.base_id)]
        nav_cmd = (exe + ["navigator", "--can", can, "--rate", str(rate_hz), "--out", str(nav_out)] + common
                   + can_auth + imu_id + ["--system-id", str(m.system_id)])
        if checkpoint:
            nav_cmd += ["--checkpoint", checkpoint]
        nav_cmd += list(navigator_args or [])  # the navigator's own options (MAVLink output: --gps-input, ...)
        if mavlink:
            nav_cmd += ["--mavlink", mavlink]
            if signing_key_file:
                nav_cmd += ["--mavlink-signing-key", signing_key_file]
        cmds += [nav_cmd,
                 exe + ["imu", "--can", can, "--framing", framing] + common + faults + can_auth + imu_id,
                 exe + ["cold-atom"] + common + faults,
                 exe + ["altimeter"] + common]
        tag = "" if len(members) == 1 else f" ({m.vehicle})"
        names += [f"{n}{tag}" for n in ("navigator", "imu", "cold-atom", "altimeter")]
    n_main = len(cmds)
    if record:
        first = members[0]
        cmds.append(exe + ["record", record, "--can", can, "--rate", str(rate_hz), "--until-done",
                           "--log-time", log_time, "--vehicle", first.vehicle, "--seed", str(first.seed),
                           "--base-id", str(first.base_id), "--vehicles", str(len(members))] + shared + faults
                    + (["--overwrite"] if overwrite else []))
        names.append("record")
    router = None if zenoh_config else exe + ["router", "--zenoh", zenoh or DEFAULT_ZENOH]
    procs, services = [], []
    try:
        if router is not None:
            procs.append(early_stop.spawn(router, stderr=subprocess.PIPE, text=True))
            line = procs[0].stderr.readline()  # "qhil router: ... listening" once it listens
            if procs[0].poll() is not None or "listening" not in line:
                print(line.rstrip() + procs[0].stderr.read(), file=sys.stderr)
                return procs[0].wait() or 1
            threading.Thread(target=_forward, args=(procs[0].stderr,), daemon=True).start()  # never let it block
        for c in cmds:
            if stop is not None and stop.is_set():  # stopped while they were being started: start no more
                break
            services.append(early_stop.spawn(c))  # SIGINT held until it can stop quietly (services.cli.early_stop)
            procs.append(services[-1])
        n_main = min(n_main, len(services))
        names = names[:len(services)]
        signalled = None  # the monotonic time of the SIGINT to the services
        while any(p.poll() is None for p in services[:n_main]):
            failed = any(p.poll() for p in services)  # a service that failed (exit != 0) ends the run
            if ((stop is not None and stop.is_set()) or failed) and signalled is None:  # once: each stops cleanly
                signalled = resent = time.monotonic()
                for p in services:
                    if p.poll() is None:
                        p.send_signal(signal.SIGINT)
            elif signalled is not None and time.monotonic() - signalled > SERVICE_STOP_S:
                _kill_stuck(services[:n_main], names, SERVICE_STOP_S)
            elif signalled is not None and time.monotonic() - resent > SIGINT_REPEAT_S:
                resent = time.monotonic()  # a lost SIGINT is sent again (the services' handlers take it twice)
                for p, name in zip(services, names):
                    if p.poll() is None:
                        print(f"qhil run: qhil {name} still running {resent - signalled:.0f} s after SIGINT; "
                              "sent again", file=sys.stderr)
                        p.send_signal(signal.SIGINT)
            time.sleep(POLL_S)
        for p in services[n_main:]:  # the recorder stops by itself once every emulator is done
            try:
                p.wait(RECORDER_WAIT_S)
            except subprocess.TimeoutExpired:
                p.send_signal(signal.SIGINT)
                p.wait(RECORDER_WAIT_S)
        stopped = stop is not None and stop.is_set()
        for p, name in zip(services, names):
            if p.returncode and not (stopped and p.returncode == -signal.SIGINT):
                print(f"qhil run: qhil {name} exited with code {p.returncode}", file=sys.stderr)
        # a service killed by a signal fails the run; but one that the run's own SIGINT ended before Python had
        # set its handlers (in its first milliseconds: the run was stopped as it started them) merely stopped
        codes = [0 if stopped and p.returncode == -signal.SIGINT else p.returncode for p in services[:n_main]]
        if not codes:
            return 0
        return max(codes) if min(codes) >= 0 else 1
    finally:
        for p in reversed(procs):  # the router last: the others close their sessions first
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
                try:
                    p.wait(STOP_WAIT_S)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()


def _kill_stuck(procs, names, waited_s: float) -> None:
    """Kill the processes still running ``waited_s`` after their SIGINT, one line each on stderr; each is first
    sent SIGUSR2, on which its faulthandler (:func:`services.cli.app.enable_crash_reports`) prints every thread's
    stack to the stderr it shares with this one: where it hung."""
    stuck = [(p, name) for p, name in zip(procs, names) if p.poll() is None]
    for p, _ in stuck:
        if hasattr(signal, "SIGUSR2"):
            p.send_signal(signal.SIGUSR2)
    if stuck:
        time.sleep(STACK_DUMP_S)
    for p, name in stuck:
        print(f"qhil run: qhil {name} did not stop within {waited_s:g} s of SIGINT (its threads' stacks above); "
              "killed", file=sys.stderr)
        p.kill()
        p.wait()


def save_navigator_run(nav, path: Path) -> None:
    """Save a navigator service's solutions, accepted inputs and counters (``navigator.npz``)."""
    sol = nav.all_solutions()
    imu_t, imu = nav.received_imu()
    alt = np.array(nav.alt_log, float).reshape(-1, 2)
    import io
    from services.navigator.checkpoint import write_atomic
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    np.savez(buf, t_ns=sol.t_ns, rows=sol.rows, imu_t=imu_t, imu=imu, alt_t=alt[:, 0].astype(np.int64),
             alt_h=alt[:, 1], initial=np.array([nav.initial.lat, nav.initial.lon, nav.initial.h,
                                                 *nav.initial.vel_ned, *nav.initial.euler]),
             counters=json.dumps(nav.counters.snapshot()), nav_counters=json.dumps(nav.nav.counters))
    write_atomic(path, buf.getvalue())  # a crash mid-write leaves the previous file, never half of one


def load_navigator_run(path: Path, scenario: Scenario, rate_hz: float) -> RunResult:
    """A :class:`RunResult` from a saved ``navigator.npz``; the uncalibrated replay is recomputed."""
    from hil.navigator import InitialState
    d = np.load(path)
    ini = d["initial"]
    initial = InitialState(0, float(ini[0]), float(ini[1]), float(ini[2]), ini[3:6].copy(), ini[6:9].copy())
    alt = list(zip(d["alt_t"].tolist(), d["alt_h"].tolist()))
    unc = uncalibrated_replay(scenario, initial, d["imu_t"], d["imu"], alt, rate_hz)
    return RunResult(Solutions(d["t_ns"], d["rows"]), unc, json.loads(str(d["counters"])),
                     json.loads(str(d["nav_counters"])), float("nan"))


def horizontal_errors(flight: Flight, sol: Solutions) -> np.ndarray:
    """Horizontal error (m) of each solution row against the flight's truth."""
    truth = flight.trajectory.state(sol.t_ns * 1e-9)
    return earth.horizontal_error(sol.lat, sol.lon, sol.h, truth["lat"], truth["lon"])


def summary(flight: Flight, result: RunResult, out_dir: Path, plot: bool = True) -> str:
    """The result a person reads; the solutions (``run_solutions.npz``) and, with ``plot``, a plot of both errors
    against time (``run_error.png``) in ``out_dir``.  Without ``plot`` matplotlib is not imported (seconds of a
    run's end on a slow machine: 16 s in the QEMU guest of ``tests/vm_harness.py``)."""
    if not len(result.calibrated.t_ns):
        c = result.counters
        return (f"qhil run: stopped before the first solution (IMU samples received {c.get('imu.received', 0)}); "
                "nothing to plot")
    e_cal = horizontal_errors(flight, result.calibrated)
    e_unc = horizontal_errors(flight, result.uncalibrated)
    c = result.counters
    t = result.calibrated.t_ns * 1e-9
    wall = (f" in {result.wall_s:.1f} s wall ({t[-1] / max(result.wall_s, 1e-9):.0f}x real time)"
            if np.isfinite(result.wall_s) else "")
    lines = [f"qhil run: {t[-1]:.0f} s of flight{wall}",
             f"  IMU samples received {c.get('imu.received', 0)}, rejected {c.get('imu.rejected', 0)}, "
             f"lost {c.get('imu.lost', 0)}; cold-atom windows applied "
             f"{result.nav_counters['windows_applied_gyro']} (gyro), {result.nav_counters['windows_applied_accel']} (accel), "
             f"null {result.nav_counters['windows_null_gyro']}; altimeter fixes applied "
             f"{result.nav_counters['altitude_fixes']}",
             f"  horizontal error at {t[-1] / 60:.1f} min:  uncalibrated {e_unc[-1]:8.1f} m   "
             f"calibrated online {e_cal[-1]:8.1f} m"]
    out_dir.mkdir(parents=True, exist_ok=True)
    # each file whole or not at all (temp file, then rename): a run stopped here leaves no half-written output
    from services.navigator.checkpoint import write_atomic
    npz = io.BytesIO()
    np.savez(npz, t_ns=result.calibrated.t_ns, rows=result.calibrated.rows,
             unc_t_ns=result.uncalibrated.t_ns, unc_rows=result.uncalibrated.rows)
    write_atomic(out_dir / "run_solutions.npz", npz.getvalue())
    if not plot:
        lines.append(f"  wrote {out_dir / 'run_solutions.npz'}")
        return "\n".join(lines)
    fig, ax = _figure()
    ax.plot(result.uncalibrated.t_ns / 60e9, e_unc, "b-", label="uncalibrated (same IMU stream)")
    ax.plot(t / 60, e_cal, "r-", label="calibrated online with the cold-atom sensor")
    _save_figure(fig, ax, "horizontal error (m)", out_dir / "run_error.png")
    lines.append(f"  wrote {out_dir / 'run_error.png'} and {out_dir / 'run_solutions.npz'}")
    return "\n".join(lines)


def _figure():
    """A new figure and axes for an error plot (matplotlib, headless)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt.subplots(figsize=(7, 4))


def _save_figure(fig, ax, ylabel: str, path: Path) -> None:
    """Label ``ax`` (time in minutes against ``ylabel``), write ``fig`` to ``path`` as PNG (whole or not at all),
    close it."""
    import matplotlib.pyplot as plt
    from services.navigator.checkpoint import write_atomic
    ax.set_xlabel("time (min)")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    png = io.BytesIO()
    fig.savefig(png, format="png", dpi=110)
    plt.close(fig)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, png.getvalue())


def fleet_summary(flight: Flight, members: list, results: list[RunResult], out_dir: Path, plot: bool = True) -> str:
    """A fleet's result (:func:`run_fleet`): a line a vehicle (its identities, its navigator's inputs, the
    other vehicles' frames and samples it ignored, its error uncalibrated and calibrated at the end) and,
    with ``plot``, one plot of every vehicle's calibrated error (``fleet_error.png``) in ``out_dir``."""
    from services.navigator.gate_io import OTHER_CAN_PREFIX, OTHER_ZENOH_PREFIX
    t_end = max((r.calibrated.t_ns[-1] * 1e-9 for r in results if len(r.calibrated.t_ns)), default=0.0)
    wall = results[0].wall_s
    pace = f" in {wall:.1f} s wall ({t_end / max(wall, 1e-9):.0f}x real time)" if np.isfinite(wall) else ""
    lines = [f"qhil run: {len(members)} vehicles, {t_end:.0f} s of flight{pace}",
             "  vehicle   base  sysid  IMU recv  rej  lost  other CAN  other Zenoh  "
             "uncalibrated (m)  calibrated (m)"]
    fig, ax = _figure() if plot else (None, None)
    for m, r in zip(members, results):
        c = r.counters
        other_can = sum(n for k, n in c.items() if k.startswith(OTHER_CAN_PREFIX))
        other_z = sum(n for k, n in c.items() if k.startswith(OTHER_ZENOH_PREFIX))
        if len(r.calibrated.t_ns):
            e_cal, e_unc = horizontal_errors(flight, r.calibrated), horizontal_errors(flight, r.uncalibrated)
            errs = f"{e_unc[-1]:16.1f}  {e_cal[-1]:14.1f}"
            if plot:
                ax.plot(r.calibrated.t_ns / 60e9, e_cal, label=f"{m.vehicle} (seed {m.seed})")
        else:
            errs = f"{'-':>16}  {'-':>14}"
        lines.append(f"  {m.vehicle:<8} 0x{m.base_id:03X}  {m.system_id:5d}  {c.get('imu.received', 0):8d} "
                     f"{c.get('imu.rejected', 0):4d} {c.get('imu.lost', 0):5d} {other_can:10d} {other_z:12d}  {errs}")
    if plot:
        _save_figure(fig, ax, "horizontal error, calibrated online (m)", out_dir / "fleet_error.png")
        lines.append(f"  wrote {out_dir / 'fleet_error.png'}")
    return "\n".join(lines)

