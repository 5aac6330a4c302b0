"""The service subcommands of ``qhil`` (the entry point is :mod:`services.cli`): run, faults, imu,
cold-atom, altimeter, router, navigator, record, recover, replay, export-can, export-mavlink, view.

Every command takes the same options where they apply:

    --scenario FILE       scenario TOML (or a shipped name; default brighton-edinburgh)
    --vehicle ID          key-space chunk for this vehicle (default qhil1)
    --speed FACTOR        1.0 = wall clock (default 1.0; ``qhil run`` embedded: 200)
    --duration SECONDS    scenario time to fly (default: the scenario's)
    --seed N              realisation-0 seed of the sensors' errors (default 1)
    --zenoh ENDPOINT      tcp/127.0.0.1:PORT or tls/127.0.0.1:PORT (loopback only unless
                          --zenoh-allow-remote); default tcp/127.0.0.1:7447, or the
                          --zenoh-config file's own endpoints when it has any
    --zenoh-config FILE   Zenoh JSON5 config (TLS, credentials, access control; examples in
                          services/zenoh-configs/), checked at start-up
    --can INTERFACE:CHANNEL   python-can bus, e.g. socketcan:vcan0
    --mavlink CONNECTION  pymavlink string, e.g. udpout:127.0.0.1:14550
    --checkpoint FILE     navigator (and run): resume from FILE if present, rewrite it every
                          --checkpoint-period s (services/checkpoint.py)
    --mavlink-signing-key FILE   sign MAVLink 2 output with this 32-byte key (navigator, run)
    --can-auth-key FILE   imu, navigator, run: the authenticated IMU CAN profile's 16-byte key (the
                          IMU signs every sample, the navigator believes only verified ones); replay
                          --check/--bless: verify the recorded frames with it, as the live navigator did
    --mavlink-vehicle     navigator, run: appear to a ground station as a vehicle (HEARTBEAT
                          MAV_TYPE_FIXED_WING / MAV_AUTOPILOT_GENERIC from component 1)
    --gps-input           navigator, run: also send GPS_INPUT (an autopilot's external position
                          source, ArduPilot GPS_TYPE 14); --gps-time-origin UTC sets its GPS time
    --fault KEY=VALUE, --faults FILE   inject faults (services/faults.py): run, imu, cold-atom

A bad option fails at start-up with one line (exit code 2).  SIGINT and SIGTERM
stop a service cleanly: sessions closed, files finished, exit code 0.

Each command's parser is built by its own ``_add_*`` function, and only for the
command being run (:func:`add_commands`' ``only``), so that start-up imports only
what that command needs; the handlers ``_cmd_*`` import the rest.
"""
from __future__ import annotations

import argparse
import sys
import threading
from pathlib import Path

from services.common import DEFAULT_RATE_HZ
from services.connections import DEFAULT_FOXGLOVE, DEFAULT_MAVLINK, DEFAULT_ZENOH

PROCESS_SPEED = 200.0
"""``qhil run --can``'s default speed factor (services as processes, paced by the wall clock)."""
POLL_S = 0.1
"""Wall seconds between a waiting command's checks of its stop event (record, router)."""
QUIET_S = 1.0
"""``qhil record --until-done``: wall seconds without a new message, after every emulator is done, before it stops."""
DEFAULT_FLUSH_PERIOD_S = 0.5
"""``qhil record``: wall seconds between chunk flushes (the most a SIGKILL can lose)."""


def _speed(text: str) -> float:
    """``--speed``: a factor (1.0 = wall clock) or ``max`` (lockstep: as fast as the services run)."""
    from services.common import LOCKSTEP
    if text.strip().lower() == "max":
        return LOCKSTEP
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number or max, got {text!r}") from None


def _common(p: argparse.ArgumentParser, zenoh_default: str | None = DEFAULT_ZENOH, speed: float | None = 1.0) -> None:
    p.add_argument("--scenario", default=None, help="scenario TOML file or shipped name (default brighton-edinburgh)")
    p.add_argument("--vehicle", default="qhil1", help="vehicle id in the Zenoh key space (default qhil1)")
    if speed is None:  # qhil run
        p.add_argument("--speed", type=_speed, default=None,
                       help="speed factor, 1.0 = wall clock, or max (default: max embedded, "
                            f"{PROCESS_SPEED:g} with --can)")
    else:
        p.add_argument("--speed", type=float, default=speed, help=f"speed factor, 1.0 = wall clock (default {speed:g})")
    p.add_argument("--duration", type=float, default=None, help="scenario seconds to fly (default: the scenario's)")
    p.add_argument("--seed", type=int, default=1, help="seed of the sensors' errors (default 1)")
    p.add_argument("--zenoh", default=None,
                   help=f"Zenoh endpoint (default {zenoh_default}, or the --zenoh-config file's endpoints)"
                   if zenoh_default else "Zenoh endpoint")
    p.set_defaults(zenoh_default=zenoh_default)
    p.add_argument("--zenoh-config", default=None, help="Zenoh JSON5 config file (TLS, credentials, access control)")
    p.add_argument("--zenoh-allow-remote", action="store_true", help="allow a non-loopback Zenoh endpoint")


def check_options(args) -> None:
    """Every numeric option's bounds, for whichever command was parsed (hil.validation; one line naming the
    option and the accepted range).  Called by :func:`services.cli.main` before the command starts; the
    checks that need the scenario (``--duration`` at least one IMU sample, ``--rate`` at most the IMU's)
    are in :func:`_scenario`."""
    from hil import validation as v
    from services.common import LOCKSTEP
    get = lambda name: getattr(args, name, None)  # noqa: E731
    if get("duration") is not None:
        v.duration("--duration", args.duration)
    if get("speed") is not None:
        if args.command == "run" and args.speed == LOCKSTEP:
            pass  # --speed max / inf: lockstep (the embedded run; --can is refused in _cmd_run)
        else:
            v.positive("--speed", args.speed, why="1.0 = wall clock" + (", or max" if args.command == "run" else ""))
    if get("seed") is not None:
        v.integer("--seed", args.seed, 0, 2 ** 63 - 1, why="numpy seeds are non-negative")
    if get("rate") is not None:
        v.positive("--rate", args.rate, "Hz", hi=v.IMU_RATE_MAX_HZ, why="at most one solution per IMU sample")
    for name in ("checkpoint_period", "flush_period", "max_wall"):
        if get(name) is not None:
            v.positive("--" + name.replace("_", "-"), get(name), "s")
    for name, unit in (("tol_position", "m"), ("tol_velocity", "m/s"), ("tol_attitude", "rad")):
        if get(name) is not None:
            v.non_negative("--" + name.replace("_", "-"), get(name), unit)
    for name in ("workers", "realisations"):
        if get(name) is not None:
            v.integer("--" + name, get(name), 1)
    if get("system_id") is not None:
        v.integer("--system-id", args.system_id, 1, 255, why="a MAVLink system id; 0 is broadcast")
    if get("component_id") is not None:
        v.integer("--component-id", args.component_id, 0, 255, why="a MAVLink component id is one byte")
    if get("gps_time_origin") is not None:
        _utc_ns(args.gps_time_origin, "--gps-time-origin")
    for name in ("gps_input", "mavlink_vehicle", "gps_time_origin"):
        if get(name) and not get("mavlink"):
            raise ValueError(f"--{name.replace('_', '-')} needs a --mavlink output")


    _check_paths(args)


OUT_DIR_COMMANDS = ("run", "navigator", "faults", "reproduce", "sweep")
"""Commands whose --out is a directory (replay's --out is a file: the blessed recording)."""


def _check_paths(args) -> None:
    """Output paths can be written (not a directory where a file is meant, not /proc, ...) before anything
    starts; nothing is created here."""
    from services.recording import check_output_dir, check_output_file
    get = lambda name: getattr(args, name, None)  # noqa: E731
    if get("out") is not None:
        if args.command in OUT_DIR_COMMANDS:
            check_output_dir(args.out, "--out")
        elif args.command == "replay":
            check_output_file(args.out, "--out")
    if get("record") is not None:
        check_output_file(args.record, "--record", make_parents=True)  # the recorder makes its directory
        _check_not_there(args.record, "--record", args)
    if get("checkpoint") is not None:
        check_output_file(args.checkpoint, "--checkpoint")
    if args.command == "record":
        check_output_file(args.file, "record: file", make_parents=True)
        _check_not_there(args.file, "record: file", args)


def _check_not_there(path: str, option: str, args) -> None:
    """A recording is never written over an existing file unless ``--overwrite`` says so."""
    if Path(path).exists() and not getattr(args, "overwrite", False):
        raise ValueError(f"{option} {path}: exists; give another file name, or --overwrite to replace it "
                         "(the old file stays until the new recording is finished)")


def _options(args):
    from services.common import RunOptions
    return RunOptions(vehicle=args.vehicle, speed=args.speed, duration_s=args.duration, seed=args.seed)


def _scenario(args):
    """The scenario, and the options whose bounds depend on it."""
    from hil import scenario, validation
    scn = scenario.load(args.scenario)
    if getattr(args, "duration", None) is not None:
        validation.duration("--duration", args.duration, scn.imu.rate_hz)
    if getattr(args, "rate", None) is not None:
        validation.positive("--rate", args.rate, "Hz", hi=scn.imu.rate_hz,
                            why="at most one solution per IMU sample (the scenario's imu.rate_hz)")
        if getattr(args, "command", None) in RATE_NOTE_COMMANDS and (note := study_rate_note(scn, args.rate)):
            print(f"qhil {args.command}: {note}", file=sys.stderr)
    return scn


RATE_NOTE_COMMANDS = ("run", "navigator")
"""The commands whose navigator publishes solutions at ``--rate``."""


def study_rate_note(scn, rate_hz: float) -> str | None:
    """One line when the scenario's ``[navigator] output_rate_hz`` was changed from its default (1 Hz) to
    something other than the services' ``--rate`` (Hz): that key sets the solution rows of the batch
    navigator (``qhil reproduce``, ``qhil sweep``), while the navigator service publishes at ``--rate``, so a
    user who set it for the live run is told which rate applies.  None when there is nothing to say."""
    from hil.navigator import NavigatorConfig
    study = scn.navigator.output_rate_hz
    if study == NavigatorConfig.output_rate_hz or study == rate_hz:
        return None
    return (f"the scenario's [navigator] output_rate_hz = {study:g} Hz sets the batch navigator's solution rows "
            f"(qhil reproduce, qhil sweep); the navigator service publishes at --rate {rate_hz:g} Hz "
            f"(give --rate {study:g} for that rate)")


def _session(args, listen: bool):
    from services.connections import open_zenoh
    return open_zenoh(zenoh_endpoint(args), listen, args.zenoh_config, args.zenoh_allow_remote)


def zenoh_endpoint(args) -> str | None:
    """--zenoh if given; else None when a --zenoh-config file supplies the endpoints; else the default."""
    if args.zenoh:
        return args.zenoh
    return None if args.zenoh_config else getattr(args, "zenoh_default", DEFAULT_ZENOH)


def _flight(make, scn, duration_s):
    """The flight's truth; SIGINT or SIGTERM while it is computed (a 78 h flight takes minutes) ends the
    command at once with exit code 0 and one line: nothing has started yet."""
    import signal

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    try:
        old = [(sig, signal.signal(sig, interrupt)) for sig in (signal.SIGINT, signal.SIGTERM)]
    except ValueError:  # not the main thread: leave the handlers alone
        old = []
    try:
        return make(scn, duration_s)
    except KeyboardInterrupt:  # stopped cleanly, as the services do: exit code 0
        print("qhil: stopped while computing the flight; nothing was started", file=sys.stderr)
        raise SystemExit(0) from None
    finally:
        for sig, handler in old:
            signal.signal(sig, handler)


def _stop_event() -> threading.Event:
    from services.common import install_signal_handlers
    stop = threading.Event()
    install_signal_handlers(stop)
    return stop


def _cmd_imu(args) -> int:
    from hil.flight import Flight
    from services.connections import CanLink, load_can_auth_key, parse_can
    from services.emulators import ImuEmulator
    options, scn = _options(args), _scenario(args)
    faults = _faults(args, scn)
    parse_can(args.can)
    can_key = load_can_auth_key(args.can_auth_key)
    flight = _flight(Flight, scn, options.duration_s)
    stop = _stop_event()
    with CanLink(args.can, fd=args.framing == "fd") as link:
        if faults.imu_bus_down_s > 0:  # before Zenoh: a local problem is said first
            link.check_can_cycle("imu_bus_down")
        with _session(args, args.zenoh_listen) as session:
            emu = ImuEmulator(flight, options, link.bus, session, args.framing, faults=faults, link=link,
                              can_auth_key=can_key)
            sent = emu.run(stop)
    print(f"imu-emulator: sent {sent} samples ({args.framing}), send errors {emu.send_errors}, "
          f"link cycles {link.cycles}", file=sys.stderr)
    return 0


def _cmd_zenoh_emulator(args, make) -> int:
    from hil.flight import Flight
    options, scn = _options(args), _scenario(args)
    flight = _flight(Flight, scn, options.duration_s)
    stop = _stop_event()
    with _session(args, args.zenoh_listen) as session:
        emu = make(flight, options, session)
        try:
            sent = emu.run(stop)
        finally:
            emu.close()
    print(f"{emu.name}: sent {sent} {emu.unit}", file=sys.stderr)
    return 0


def _cmd_cold_atom(args) -> int:
    from services.emulators import ColdAtomEmulator
    faults = _faults(args)
    return _cmd_zenoh_emulator(args, lambda flight, options, session: ColdAtomEmulator(flight, options, session, faults))


def _cmd_altimeter(args) -> int:
    from services.emulators import AltimeterEmulator
    return _cmd_zenoh_emulator(args, AltimeterEmulator)


def _cmd_router(args) -> int:
    import time
    from services.connections import open_zenoh
    stop = _stop_event()
    with open_zenoh(zenoh_endpoint(args), args.zenoh_listen, args.zenoh_config, args.zenoh_allow_remote,
                    mode="router") as session:
        print(f"qhil router: Zenoh router {session.zid()} listening on "
              f"{zenoh_endpoint(args) or 'the --zenoh-config endpoints'} (Ctrl-C to stop)", file=sys.stderr, flush=True)
        t0 = time.monotonic()
        while not stop.wait(POLL_S):
            if args.max_wall and time.monotonic() - t0 >= args.max_wall:
                break
    return 0


def _cmd_navigator(args) -> int:
    from services.common import EMULATORS
    from services.connections import check_mavlink, load_signing_key, open_can, open_mavlink, parse_can
    from services.navigator import NavigatorService
    from services.pipeline import save_navigator_run
    options, scn = _options(args), _scenario(args)
    expect = tuple(e for e in EMULATORS if e not in (args.without or []))
    key = load_signing_key(args.mavlink_signing_key)
    from services.connections import load_can_auth_key
    can_key = load_can_auth_key(args.can_auth_key)
    if args.mavlink:
        check_mavlink(args.mavlink, args.mavlink_allow_remote)
    parse_can(args.can)  # every connection string is checked before anything is opened
    _precheck_checkpoint(args, scn)
    stop = _stop_event()
    with _session(args, args.zenoh_listen) as session, open_can(args.can, receiver=True) as bus:
        out_opts = _mavlink_out(args)
        mav = open_mavlink(args.mavlink, args.system_id, _component_id(args), args.mavlink_allow_remote) \
            if args.mavlink else None
        try:
            nav = NavigatorService(scn, options, bus, session, mav, expect, args.rate, signing_key=key,
                                   checkpoint=args.checkpoint, checkpoint_period_s=args.checkpoint_period,
                                   can_auth_key=can_key, **out_opts)
            nav.run(stop)
        finally:
            if mav is not None:
                mav.close()
    c = nav.counters.snapshot()
    print(f"navigator: {len(nav.all_solutions().t_ns)} solutions; IMU received {c['imu.received']}, "
          f"rejected {c['imu.rejected']}, lost {c['imu.lost']}", file=sys.stderr)
    if args.out:
        save_navigator_run(nav, Path(args.out) / "navigator.npz")
    return 0


def _mavlink_out_options(p: argparse.ArgumentParser) -> None:
    """The navigator's MAVLink output options (navigator, run): identity and GPS_INPUT."""
    p.add_argument("--mavlink-vehicle", action="store_true",
                   help="appear to a ground station (QGroundControl) as a vehicle: HEARTBEAT MAV_TYPE_FIXED_WING, "
                        "MAV_AUTOPILOT_GENERIC, from component 1 (default: a navigation component, 191, "
                        "MAV_AUTOPILOT_INVALID)")
    p.add_argument("--gps-input", action="store_true",
                   help="also send GPS_INPUT with every solution: the navigator as an autopilot's position source "
                        "(ArduPilot GPS_TYPE 14), accuracies from its own covariance")
    p.add_argument("--gps-time-origin", default=None, metavar="UTC",
                   help="GPS_INPUT's GPS time: the UTC of scenario time 0, ISO 8601 with a zone, e.g. "
                        "2026-06-01T12:00:00Z (default: the run's start, the wall clock)")


def _utc_ns(text: str, option: str) -> int:
    """An ISO 8601 time with a zone -> ns since the Unix epoch (exact, integer arithmetic)."""
    import datetime as dt
    try:
        t = dt.datetime.fromisoformat(text.strip())
    except ValueError:
        raise ValueError(f"{option} {text!r}: expected an ISO 8601 time, e.g. 2026-06-01T12:00:00Z") from None
    if t.tzinfo is None:
        raise ValueError(f"{option} {text!r}: give the zone, e.g. 2026-06-01T12:00:00Z (UTC)")
    d = t - dt.datetime(1970, 1, 1, tzinfo=dt.timezone.utc)
    ns = (d.days * 86400 + d.seconds) * 1_000_000_000 + d.microseconds * 1000
    from protocols.mavlink_mapping import GPS_EPOCH_UNIX_S
    if ns < GPS_EPOCH_UNIX_S * 1_000_000_000:
        raise ValueError(f"{option} {text!r}: before the GPS epoch, 1980-01-06")
    return ns


def _mavlink_out(args) -> dict:
    """The navigator's MAVLink output options as :class:`services.navigator.NavigatorService` keywords."""
    origin = getattr(args, "gps_time_origin", None)
    return {"mavlink_vehicle": bool(getattr(args, "mavlink_vehicle", False)),
            "gps_input": bool(getattr(args, "gps_input", False)),
            "gps_time_origin_ns": None if origin is None else _utc_ns(origin, "--gps-time-origin")}


def _mavlink_out_args(args) -> list[str]:
    """The same options for a ``qhil navigator`` process."""
    out = ["--mavlink-vehicle"] if getattr(args, "mavlink_vehicle", False) else []
    out += ["--gps-input"] if getattr(args, "gps_input", False) else []
    out += ["--gps-time-origin", args.gps_time_origin] if getattr(args, "gps_time_origin", None) else []
    return out


def _component_id(args) -> int:
    """--component-id, else 1 as a vehicle (--mavlink-vehicle), else the onboard computer's 191."""
    from protocols.mavlink_mapping import DEFAULT_COMPONENT_ID, VEHICLE_COMPONENT_ID
    if args.component_id is not None:
        return args.component_id
    return VEHICLE_COMPONENT_ID if args.mavlink_vehicle else DEFAULT_COMPONENT_ID


def _cmd_run(args) -> int:
    from hil.flight import Flight
    from services import pipeline
    from services.common import LOCKSTEP
    from services.connections import ConfigError, check_can_interface, check_mavlink, load_signing_key
    if args.speed is None:
        args.speed = LOCKSTEP if args.can is None else PROCESS_SPEED
    elif args.speed == LOCKSTEP and args.can is not None:
        raise ConfigError("--speed max (lockstep) is for the embedded run; with --can give a factor, e.g. --speed 50")
    if args.can is None and (args.zenoh or args.zenoh_config):  # not silently ignored: the embedded run has none
        raise ConfigError("--zenoh / --zenoh-config: the embedded run (no --can) uses an in-process Zenoh "
                          "session and no endpoint; give --can for services as processes")
    foxglove = _foxglove(args)
    options, scn = _options(args), _scenario(args)
    if args.mavlink:
        check_mavlink(args.mavlink)
    key = load_signing_key(args.mavlink_signing_key)
    if key is not None and not args.mavlink:
        raise ConfigError("--mavlink-signing-key needs a --mavlink output to sign")
    from services.connections import load_can_auth_key
    can_key = load_can_auth_key(args.can_auth_key)
    faults = _faults(args, scn)  # checked here, once, before anything starts
    _precheck_checkpoint(args, scn)
    if args.can is not None:
        check_can_interface(args.can)  # before any service starts: a missing vcan0 is said at once
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    flight = _flight(Flight, scn, options.duration_s)
    stop = _stop_event()
    if args.can is None:
        if not args.mavlink:
            print("qhil run: no MAVLink output (--mavlink '')", file=sys.stderr)
        pace = "as fast as it runs (lockstep)" if options.speed == LOCKSTEP else f"paced at {options.speed:g}x"
        print(f"qhil run: embedded pipeline (virtual CAN, in-process Zenoh), {flight.duration_s:.0f} s of "
              f"{scn.name}, {pace}", file=sys.stderr)
        result = pipeline.run_embedded(scn, options, args.mavlink, args.framing, args.rate, args.record, stop, flight,
                                       faults, checkpoint=args.checkpoint, signing_key=key, overwrite=args.overwrite,
                                       mavlink_out=_mavlink_out(args), foxglove=foxglove,
                                       foxglove_allow_remote=args.foxglove_allow_remote, can_auth_key=can_key,
                                       log_time=args.log_time)
    else:
        zenoh = args.zenoh or (None if args.zenoh_config else DEFAULT_ZENOH)
        print(f"qhil run: services as processes on {args.can}, Zenoh {zenoh or args.zenoh_config}", file=sys.stderr)
        fault_args = [x for item in args.fault or [] for x in ("--fault", item)]
        fault_args += ["--faults", args.faults] if args.faults else []
        fault_args += [f"--fault=imu_drop_every={args.imu_drop_every}"] if args.imu_drop_every else []
        fault_args += [f"--fault=imu_corrupt_every={args.imu_corrupt_every}"] if args.imu_corrupt_every else []
        close_view = None
        if foxglove is not None:  # in this process, a client of the run's router like the services
            from services.foxglove_view import start_beside
            close_view = start_beside(zenoh, args.zenoh_config, args.zenoh_allow_remote, options.vehicle, *foxglove,
                                      allow_remote=args.foxglove_allow_remote, can=args.can)
        try:
            rc = pipeline.run_processes(args.scenario, options, args.can, zenoh, args.mavlink, args.framing,
                                        args.rate, out, args.record, stop, checkpoint=args.checkpoint,
                                        signing_key_file=args.mavlink_signing_key, zenoh_config=args.zenoh_config,
                                        fault_args=fault_args, overwrite=args.overwrite,
                                        navigator_args=_mavlink_out_args(args), can_auth_key_file=args.can_auth_key,
                                        log_time=args.log_time)
        finally:
            if close_view is not None:
                close_view()
        if rc != 0:
            print(f"qhil run: a service exited with code {rc}", file=sys.stderr)
            return rc
        result = pipeline.load_navigator_run(out / "navigator.npz", scn, args.rate)
    print(pipeline.summary(flight, result, out))
    if args.record:
        print(f"  recorded every bus to {args.record}")
    return 0


def _cmd_view(args) -> int:
    import time
    from services.foxglove_view import FoxgloveView
    from services.connections import check_can_interface, open_can
    from services.foxglove_view import can_bus_name
    host, port = _foxglove(args)
    for spec in args.can or []:
        check_can_interface(spec)
    stop = _stop_event()
    with _session(args, args.zenoh_listen) as session, \
            FoxgloveView(session, args.vehicle, host, port, allow_remote=args.foxglove_allow_remote,
                         buses=[(can_bus_name(spec), open_can(spec, receiver=True)) for spec in args.can or []],
                         imu_rate_hz=args.imu_rate) as view:
        print(f"qhil view: Foxglove WebSocket on ws://{host}:{view.port} for qhil/{args.vehicle}/** on "
              f"{zenoh_endpoint(args) or args.zenoh_config} (Foxglove: Open connection, Foxglove WebSocket; "
              "layout services/foxglove-layout.json); Ctrl-C to stop", file=sys.stderr, flush=True)
        t0 = time.monotonic()
        while not stop.wait(POLL_S):
            if args.max_wall and time.monotonic() - t0 >= args.max_wall:
                break
    counts = view.counts
    print(f"qhil view: {sum(counts.values())} messages on {len(counts)} topics"
          + (f", {view.dropped} dropped" if view.dropped else ""), file=sys.stderr)
    return 0


def _cmd_record(args) -> int:
    import time
    from services.common import EMULATORS, PeerWatch
    from services.connections import check_mavlink, open_can
    from services.recorder import Recorder
    options, scn = _options(args), _scenario(args)
    if args.mavlink:
        check_mavlink(args.mavlink)
    stop = _stop_event()
    expect = [e for e in EMULATORS if e not in (args.without or [])]
    buses = [(spec.split(":", 1)[1].replace("/", "_"), open_can(spec, receiver=True)) for spec in (args.can or [])]
    meta = {"mode": "record", "rate_hz": args.rate, "expect": expect, "can": args.can or [],
            "zenoh": zenoh_endpoint(args)}
    if args.fault or args.faults:  # the emulators' fault configuration, as they were given it
        meta["faults"] = {**_faults(args).as_dict(), "seed": options.seed}
    with _session(args, args.zenoh_listen) as session:
        rec = Recorder(args.file, session, buses, options, scn, args.mavlink, metadata=meta,
                       flush_period_s=args.flush_period, overwrite=args.overwrite, log_time=args.log_time)
        watch = PeerWatch(session, options.vehicle) if args.until_done else None
        rec.start()
        print(f"qhil record: recording to {args.file} (Ctrl-C to stop)", file=sys.stderr)
        t0 = time.monotonic()
        last_n, last_change = 0, time.monotonic()
        try:
            while not stop.wait(POLL_S):
                now = time.monotonic()
                if args.max_wall and now - t0 >= args.max_wall:
                    break
                if rec.received != last_n:
                    last_n, last_change = rec.received, now
                if watch is not None and watch.finished(expect) and now - last_change > QUIET_S:
                    break
        finally:
            if watch is not None:
                watch.close()
            counts = rec.stop()
    total = sum(counts.values())
    print(f"qhil record: {total} messages on {len(counts)} channels in {args.file}", file=sys.stderr)
    for topic, n in sorted(counts.items()):
        print(f"  {n:9d}  {topic}", file=sys.stderr)
    return 0


def _cmd_recover(args) -> int:
    from services.recorder import recover
    counts = recover(args.broken, args.fixed)
    kept, skipped = counts["messages"], counts["skipped"]
    chunks = [d for d in counts["damage"] if d.kind == "chunk"]
    tail = [d for d in counts["damage"] if d.kind == "tail"]
    print(f"qhil recover: wrote {args.fixed}: kept {kept} messages"
          + (f" of at least {kept + skipped}" if skipped else "")
          + f", {counts['channels']} channels, {counts['metadata']} metadata records"
          + (f"; skipped {len(chunks)} damaged chunk(s) holding {skipped} messages" if chunks else "")
          + (f"; {tail[0].text()}" if tail else "") + f"; {args.broken} left as it was")
    return 0


def _nav_changes(items) -> dict:
    from services.connections import ConfigError
    out = {}
    for item in items or []:
        if "=" not in item:
            raise ConfigError(f"--nav-set {item!r}: expected KEY=VALUE, e.g. gyro_bias_walk=1e-7")
        k, v = (x.strip() for x in item.split("=", 1))
        try:
            out[k] = float(v) if any(ch in v for ch in ".eE") or v.lstrip("-").isdigit() else v
        except ValueError:
            out[k] = v
    if out:
        _check_nav_changes(out)
    return out


def _check_nav_changes(changes: dict) -> None:
    """--nav-set keys are NavigatorConfig fields, of its types, within hil.validation's bounds."""
    import dataclasses
    from hil import validation
    from hil.navigator import NavigatorConfig
    from services.connections import ConfigError
    fields = {f.name: f.default for f in dataclasses.fields(NavigatorConfig)}
    for k, v in changes.items():
        if k not in fields:
            raise ConfigError(f"--nav-set {k}: no such navigator setting; known: {', '.join(fields)}")
        if isinstance(fields[k], float) and not isinstance(v, float):
            raise ConfigError(f"--nav-set {k}={v}: expected a number")
        if isinstance(fields[k], str) and not isinstance(v, str):
            raise ConfigError(f"--nav-set {k}={v!r}: expected a name, not a number")
    try:
        cfg = NavigatorConfig(**{**fields, **changes})
        validation.check_navigator(cfg, prefix="--nav-set ")
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"--nav-set: {exc}") from None


def _cmd_replay(args) -> int:
    from protocols.mavlink_mapping import DEFAULT_COMPONENT_ID, DEFAULT_SYSTEM_ID
    from services import recording, replayer
    from services.connections import check_mavlink, load_can_auth_key, open_can, open_mavlink
    can_key = load_can_auth_key(args.can_auth_key)  # a bad key file: one line, before the recording is read
    changes = _nav_changes(args.nav_set)
    if args.check or args.bless:
        tol = (args.tol_position, args.tol_velocity, args.tol_attitude)
        result = replayer.check(args.file, tol, can_auth_key=can_key, **changes)
        print(result.text())
        if args.bless:
            replayer.bless(args.file, args.out, result, can_auth_key=can_key, **changes)
            print(f"blessed: {args.out or args.file} now holds the current navigator's solutions "
                  f"(they moved by up to {result.max_position_m:.3e} m, {result.max_velocity_mps:.3e} m/s, "
                  f"{result.max_attitude_rad:.3e} rad)")
            return 0
        return 0 if result.passed else 1
    if can_key is not None:
        raise ValueError("replay: --can-auth-key verifies the recorded frames with --check or --bless; onto the "
                         "buses the frames go as recorded (the navigator there needs the key itself)")
    if not (args.can or args.zenoh or args.zenoh_config or args.mavlink):
        raise ValueError("replay: nothing to replay onto; give --can, --zenoh and/or --mavlink (or --check)")
    rec = recording.read(args.file)
    stop = _stop_event()
    if args.mavlink:
        check_mavlink(args.mavlink)
    bus = open_can(args.can) if args.can else None
    mav = open_mavlink(args.mavlink, DEFAULT_SYSTEM_ID, DEFAULT_COMPONENT_ID) if args.mavlink else None
    try:
        if args.zenoh or args.zenoh_config:
            with _session(args, args.zenoh_listen) as session:
                stats = replayer.replay_to_buses(rec, args.speed, bus, session, mav, args.inputs_only,
                                                 args.as_emulators, stop)
        else:
            stats = replayer.replay_to_buses(rec, args.speed, bus, None, mav, args.inputs_only, False, stop)
    finally:
        if bus is not None:
            bus.shutdown()
        if mav is not None:
            mav.close()
    print(f"qhil replay: {sum(stats.sent.values())} messages in {stats.wall_s:.1f} s, send errors {stats.send_errors}",
          file=sys.stderr)
    for topic, n in sorted(stats.sent.items()):
        print(f"  {n:9d}  {topic}", file=sys.stderr)
    return 0


def _export(args, command: str, tmp_name: str, write) -> int:
    """An export of recording ``args.file`` to ``args.out``: never onto its input, written as ``tmp_name``
    beside it and renamed when complete; ``write(rec, tmp)`` writes it and returns the line to print."""
    import os
    from services import recording
    rec = recording.read(args.file)
    out = Path(args.out)
    if out.exists() and os.path.samefile(out, args.file):
        raise ValueError(f"{command} {args.file} {out}: the output is the input; give another file")
    recording.check_output_file(out, f"{command}: output")
    tmp = out.with_name(tmp_name)
    try:
        line = write(rec, tmp)
        tmp.replace(out)
    finally:
        tmp.unlink(missing_ok=True)
    print(f"qhil {command}: {line}")
    return _damage_status(command, rec)


def _cmd_export_can(args) -> int:
    from services import replayer
    topic = f"/can/{args.bus}" if args.bus else None
    out = Path(args.out)

    def write(rec, tmp):
        n = replayer.export_can(rec, str(tmp), args.clock, topic, channel=args.channel,
                                relative=args.timestamps == "relative")
        return f"{n} frames to {args.out}"
    # the suffix picks the format, so the temporary name keeps it
    return _export(args, "export-can", f".{out.stem}.partial{out.suffix}", write)


def _cmd_export_mavlink(args) -> int:
    from services import replayer

    def write(rec, tmp):
        n, bad = replayer.export_mavlink(rec, tmp, args.clock, args.topic)
        return f"{n} packets to {args.out}" + (f"; {bad} recorded packets do not parse as MAVLink 2" if bad else "")
    return _export(args, "export-mavlink", f".{Path(args.out).name}.partial", write)


def _damage_status(command: str, rec) -> int:
    """Exit code 1, and one line on stderr, when a recording had damaged chunks (each already named by a
    qhil.recording warning): the output holds everything readable, but not everything recorded."""
    chunks = [d for d in rec.damaged if d.kind == "chunk"]
    if not chunks:
        return 0
    print(f"qhil {command}: {rec.path}: {len(chunks)} damaged chunk(s) skipped, {rec.skipped} messages lost; "
          "the rest was used", file=sys.stderr)
    return 1


def _precheck_checkpoint(args, scn) -> None:
    if getattr(args, "checkpoint", None):
        from services.checkpoint import precheck
        precheck(args.checkpoint, scn.name, args.vehicle, args.seed)


def _checkpoint_options(p: argparse.ArgumentParser) -> None:
    from services.defaults import CHECKPOINT_PERIOD_S as DEFAULT_PERIOD_S
    p.add_argument("--checkpoint", default=None, metavar="FILE",
                   help="navigator state file: resume from it if it exists (same scenario and options), and "
                        "rewrite it atomically every --checkpoint-period s; a corrupt or foreign file is an error")
    p.add_argument("--checkpoint-period", type=float, default=DEFAULT_PERIOD_S, metavar="SECONDS",
                   help=f"wall seconds between checkpoints (default {DEFAULT_PERIOD_S:g})")


def _fault_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--fault", action="append", default=None, metavar="KEY=VALUE",
                   help="inject a fault (services/faults.py), e.g. imu_loss_rate=0.01 (repeatable)")
    p.add_argument("--faults", default=None, metavar="FILE", help="a TOML file with a [faults] table")


def _faults(args, scn=None):
    """The run's :class:`services.faults.FaultConfig`: ``--faults FILE`` ([faults] table), then
    ``--fault KEY=VALUE`` items, then ``--imu-drop-every`` / ``--imu-corrupt-every`` (``qhil run``'s
    short forms of ``imu_drop_every`` / ``imu_corrupt_every``)."""
    from services.connections import ConfigError
    from services.faults import FaultConfig
    drop, corrupt = getattr(args, "imu_drop_every", 0), getattr(args, "imu_corrupt_every", 0)
    try:
        base = FaultConfig.from_toml(args.faults) if args.faults else FaultConfig()
        items = list(args.fault or [])
        items += [f"imu_drop_every={drop}"] if drop else []
        items += [f"imu_corrupt_every={corrupt}"] if corrupt else []
        cfg = FaultConfig.from_items(items, base)
    except (OSError, ValueError) as exc:
        raise ConfigError(f"faults: {exc}") from None
    if scn is not None and cfg.imu_burst_rate > scn.imu.rate_hz:
        raise ConfigError(f"faults: fault imu_burst_rate = {cfg.imu_burst_rate:g}: must be in [0, "
                          f"{scn.imu.rate_hz:g}] bursts/s (at most one burst per IMU sample, the scenario's "
                          "imu.rate_hz)")
    return cfg


def _cmd_faults(args) -> int:
    from services import fault_matrix
    from services.connections import ConfigError
    unknown = [n for n in args.only or [] if n not in fault_matrix.MATRIX]
    if unknown:
        raise ConfigError(f"--only {', '.join(unknown)}: no such fault; known: {', '.join(fault_matrix.MATRIX)}")
    names = args.only or None
    rows = fault_matrix.run_matrix(args.duration, args.speed, args.seed, names, args.framing, args.scenario,
                                   Path(args.out) if args.out else None,
                                   log=lambda m: print(m, file=sys.stderr))
    print(f"qhil faults: {args.duration:g} s of flight per run at {args.speed:g}x, seed {args.seed}, {args.framing}")
    print(fault_matrix.table(rows))
    bad = [r.name for r in rows if r.crash or (isinstance(r.wrong, int) and r.wrong)
           or (isinstance(r.rec_lost, int) and r.rec_lost)]
    if bad:
        print(f"qhil faults: targets missed by {', '.join(bad)}")
    return 1 if bad else 0


def _add_run(r: argparse.ArgumentParser) -> None:
    _common(r, zenoh_default=None, speed=None)
    r.add_argument("--can", default=None, help="INTERFACE:CHANNEL; absent = embedded default (virtual bus, one process)")
    r.add_argument("--mavlink", default=DEFAULT_MAVLINK, help=f"MAVLink output (default {DEFAULT_MAVLINK})")
    r.add_argument("--mavlink-signing-key", default=None, help="file with the 32-byte MAVLink 2 signing key (hex or raw)")
    _can_auth_option(r)
    _mavlink_out_options(r)
    r.add_argument("--framing", choices=("fd", "classic"), default="fd", help="IMU CAN framing (default fd)")
    _rate(r, "solution rate in Hz")
    r.add_argument("--record", default=None, help="record every bus to this MCAP file (a new file, or --overwrite)")
    _overwrite(r)
    _log_time(r)
    r.add_argument("--imu-drop-every", type=int, default=0, metavar="N",
                   help="do not send every Nth IMU sample (a lost frame; the fault imu_drop_every; default 0 = off)")
    r.add_argument("--imu-corrupt-every", type=int, default=0, metavar="M",
                   help="flip one payload bit of every Mth IMU sample (a CRC failure; the fault imu_corrupt_every; "
                        "default 0 = off)")
    r.add_argument("--out", default="out/run", help="directory for the plot and solutions (default out/run)")
    _checkpoint_options(r)
    _fault_options(r)
    _foxglove_options(r, optional=True)
    r.set_defaults(func=_cmd_run)


def _can_auth_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--can-auth-key", default=None, metavar="FILE",
                   help="the authenticated IMU CAN profile's 16-byte AES-128 key (32 hex digits or 16 raw bytes; "
                        "protocols/IMU_CAN_ICD.md section 6): the IMU signs every sample, the navigator believes "
                        "only those whose MAC verifies")


def _add_faults(fm: argparse.ArgumentParser) -> None:
    fm.add_argument("--duration", type=float, default=120.0, help="scenario seconds per run (default 120)")
    fm.add_argument("--speed", type=float, default=100.0, help="speed factor (default 100)")
    fm.add_argument("--seed", type=int, default=1, help="seed of the sensors' errors and of the faults (default 1)")
    fm.add_argument("--scenario", default=None, help="scenario TOML file or shipped name")
    fm.add_argument("--framing", choices=("fd", "classic"), default="fd")
    fm.add_argument("--only", action="append", default=None, help="run only this fault (repeatable)")
    fm.add_argument("--out", default=None, help="keep the runs' MCAP recordings in this directory")
    fm.set_defaults(func=_cmd_faults)


def _add_imu(i: argparse.ArgumentParser) -> None:
    _common(i)
    i.add_argument("--can", required=True, help="INTERFACE:CHANNEL, e.g. socketcan:vcan0")
    i.add_argument("--framing", choices=("fd", "classic"), default="fd")
    _can_auth_option(i)
    _zenoh_listen(i)
    _fault_options(i)
    i.set_defaults(func=_cmd_imu)


def _add_cold_atom(e: argparse.ArgumentParser) -> None:
    _common(e)
    _zenoh_listen(e)
    _fault_options(e)
    e.set_defaults(func=_cmd_cold_atom)


def _add_altimeter(e: argparse.ArgumentParser) -> None:
    _common(e)
    _zenoh_listen(e)
    e.set_defaults(func=_cmd_altimeter)


def _add_router(ro: argparse.ArgumentParser) -> None:
    _common(ro)
    ro.add_argument("--max-wall", type=float, default=None, help="stop after this many wall-clock seconds")
    ro.set_defaults(func=_cmd_router, zenoh_listen=True)


def _add_navigator(n: argparse.ArgumentParser) -> None:
    from services.defaults import MAVLINK_COMPONENT_ID as DEFAULT_COMPONENT_ID
    from services.defaults import MAVLINK_SYSTEM_ID as DEFAULT_SYSTEM_ID
    _common(n)
    n.add_argument("--can", required=True, help="INTERFACE:CHANNEL, e.g. socketcan:vcan0")
    n.add_argument("--mavlink", default=None, help="MAVLink output, e.g. udpout:127.0.0.1:14550")
    n.add_argument("--mavlink-signing-key", default=None, help="file with the 32-byte MAVLink 2 signing key (hex or raw)")
    n.add_argument("--mavlink-allow-remote", action="store_true", help="allow a non-loopback MAVLink address")
    _can_auth_option(n)
    n.add_argument("--system-id", type=int, default=DEFAULT_SYSTEM_ID)
    n.add_argument("--component-id", type=int, default=None,
                   help=f"default {DEFAULT_COMPONENT_ID} (onboard computer), 1 with --mavlink-vehicle")
    _mavlink_out_options(n)
    _rate(n, "solution rate in Hz")
    n.add_argument("--listen", dest="zenoh_listen", action="store_true",
                   help="listen on --zenoh (the emulators connect to it)")
    _without(n, "do not wait for this emulator (navigate without it)")
    n.add_argument("--out", default=None, help="directory to save the solutions and received inputs (navigator.npz)")
    _checkpoint_options(n)
    n.set_defaults(func=_cmd_navigator)


def _add_record(rc: argparse.ArgumentParser) -> None:
    _common(rc)
    rc.add_argument("file", help="MCAP file to write (a new file, or --overwrite)")
    _overwrite(rc)
    _log_time(rc)
    rc.add_argument("--can", action="append", default=None, help="INTERFACE:CHANNEL to record (repeatable)")
    _zenoh_listen(rc)
    rc.add_argument("--mavlink", default=None, help="MAVLink to listen on, e.g. udpin:127.0.0.1:14551")
    _rate(rc, "the navigator's solution rate in Hz, for replay")
    _without(rc, "an emulator the navigator runs without (for replay)")
    rc.add_argument("--until-done", action="store_true",
                    help=f"stop once every emulator reported done and the buses were quiet for {QUIET_S:g} s")
    rc.add_argument("--max-wall", type=float, default=None, help="stop after this many wall-clock seconds")
    rc.add_argument("--flush-period", type=float, default=DEFAULT_FLUSH_PERIOD_S,
                    help="seconds between chunk flushes: the most a SIGKILL can lose "
                         f"(default {DEFAULT_FLUSH_PERIOD_S:g})")
    _fault_options(rc)  # the emulators' fault configuration, for the recording's metadata
    rc.set_defaults(func=_cmd_record)


def _add_recover(rv: argparse.ArgumentParser) -> None:
    rv.add_argument("broken")
    rv.add_argument("fixed")
    rv.set_defaults(func=_cmd_recover)


def _add_replay(rp: argparse.ArgumentParser) -> None:
    from services.defaults import TOL_ATTITUDE_RAD as DEFAULT_TOL_ATTITUDE_RAD
    from services.defaults import TOL_POSITION_M as DEFAULT_TOL_POSITION_M
    from services.defaults import TOL_VELOCITY_MPS as DEFAULT_TOL_VELOCITY_MPS
    rp.add_argument("file", help="MCAP recording")
    rp.add_argument("--check", action="store_true",
                    help="run the current navigator core over the recorded inputs and compare with the recorded "
                         "solutions; exit 1 beyond tolerance")
    rp.add_argument("--bless", action="store_true",
                    help="with --check: rewrite the recording's solutions with the current core's output")
    rp.add_argument("--out", default=None, help="with --bless: write here instead of in place")
    rp.add_argument("--tol-position", type=float, default=DEFAULT_TOL_POSITION_M,
                    help=f"position tolerance in m (default {DEFAULT_TOL_POSITION_M:g})")
    rp.add_argument("--tol-velocity", type=float, default=DEFAULT_TOL_VELOCITY_MPS,
                    help=f"velocity tolerance in m/s (default {DEFAULT_TOL_VELOCITY_MPS:g})")
    rp.add_argument("--tol-attitude", type=float, default=DEFAULT_TOL_ATTITUDE_RAD,
                    help=f"attitude tolerance in rad (default {DEFAULT_TOL_ATTITUDE_RAD:g})")
    rp.add_argument("--nav-set", action="append", default=None, metavar="KEY=VALUE",
                    help="override a navigator setting for the check, e.g. gyro_bias_walk=1e-7 (repeatable)")
    rp.add_argument("--can-auth-key", default=None, metavar="FILE",
                    help="with --check/--bless: the run's authenticated IMU CAN profile key (protocols/IMU_CAN_ICD.md "
                         "section 6): the recorded frames are verified as the live navigator given it did")
    rp.add_argument("--speed", type=float, default=1.0, help="replay pace, 1.0 = the scenario's own (default 1)")
    rp.add_argument("--can", default=None, help="INTERFACE:CHANNEL to send the CAN frames on")
    rp.add_argument("--zenoh", default=None, help="Zenoh endpoint to put the samples on, e.g. tcp/127.0.0.1:7447")
    _zenoh_listen(rp)
    rp.add_argument("--zenoh-config", default=None, help="Zenoh JSON5 config file")
    rp.add_argument("--zenoh-allow-remote", action="store_true", help="allow a non-loopback Zenoh endpoint")
    rp.add_argument("--mavlink", default=None, help="MAVLink link to send the recorded packets on")
    rp.add_argument("--inputs-only", action="store_true", help="only the sensors' streams, not the navigator's output")
    rp.add_argument("--as-emulators", action="store_true",
                    help="stand in for the emulators before a live navigator (tokens, its start epoch, done)")
    rp.set_defaults(func=_cmd_replay)


def _add_export_can(ex: argparse.ArgumentParser) -> None:
    ex.add_argument("file", help="MCAP recording")
    ex.add_argument("out", help="output file; the suffix picks the format")
    ex.add_argument("--clock", choices=("source", "log"), default="source",
                    help="timestamps: scenario time (source, default) or the receipt wall clock (log; whichever "
                         "of the recording's MCAP times holds it, see --log-time)")
    ex.add_argument("--bus", default=None, help="only this bus (the NAME of /can/NAME)")
    ex.add_argument("--channel", default=None, metavar="IFACE",
                    help="candump .log: the interface name written on each line, e.g. vcan0 for canplayer "
                         "(default: the recorded bus name)")
    ex.add_argument("--timestamps", choices=("absolute", "relative"), default="absolute",
                    help="absolute: the --clock's own times (default); relative: from 0 at the first frame")
    ex.set_defaults(func=_cmd_export_can)


def _add_export_mavlink(ex: argparse.ArgumentParser) -> None:
    ex.add_argument("file", help="MCAP recording")
    ex.add_argument("out", help="tlog to write (8-byte big-endian microseconds + the raw packet, as MAVProxy writes)")
    ex.add_argument("--clock", choices=("log", "source"), default="log",
                    help="timestamps: the receipt wall clock (log, default, as a ground station's tlog has; "
                         "whichever of the recording's MCAP times holds it, see --log-time) or scenario time (source)")
    ex.add_argument("--topic", default=None, help="only this MAVLink channel (default: every qhil.MavlinkPacket one)")
    ex.set_defaults(func=_cmd_export_mavlink)


def _log_time(p: argparse.ArgumentParser) -> None:
    p.add_argument("--log-time", choices=("scenario", "receipt"), default="scenario",
                   help="what the recording's MCAP log time is (Foxglove plays by it): scenario time (default; "
                        "the receipt wall clock is then the publish time) or the receipt wall clock (scenario "
                        "time then the publish time); written to the recording's metadata")


def _overwrite(p: argparse.ArgumentParser) -> None:
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing recording (written beside it as FILE.partial, moved over it when finished)")


def _zenoh_listen(p: argparse.ArgumentParser) -> None:
    p.add_argument("--zenoh-listen", action="store_true", help="listen on --zenoh instead of connecting")


def _rate(p: argparse.ArgumentParser, text: str) -> None:
    p.add_argument("--rate", type=float, default=DEFAULT_RATE_HZ, help=f"{text} (default {DEFAULT_RATE_HZ:g})")


def _foxglove_options(p: argparse.ArgumentParser, optional: bool) -> None:
    """``--foxglove [HOST:PORT]`` (``qhil run``: off unless given; ``qhil view``: always on) and its allow flag."""
    if optional:
        p.add_argument("--foxglove", nargs="?", const=DEFAULT_FOXGLOVE, default=None, metavar="HOST:PORT",
                       help=f"serve the live view to Foxglove (WebSocket; default address {DEFAULT_FOXGLOVE})")
    else:
        p.add_argument("--foxglove", default=DEFAULT_FOXGLOVE, metavar="HOST:PORT",
                       help=f"where to serve the Foxglove WebSocket (default {DEFAULT_FOXGLOVE})")
    p.add_argument("--foxglove-allow-remote", action="store_true", help="allow a non-loopback --foxglove address")


def _foxglove(args) -> tuple[str, int] | None:
    """(host, port) of ``--foxglove``, checked (loopback unless --foxglove-allow-remote), or None when not asked for."""
    from services.connections import check_foxglove
    return None if args.foxglove is None else check_foxglove(args.foxglove, args.foxglove_allow_remote)


def _add_view(v: argparse.ArgumentParser) -> None:
    v.add_argument("--vehicle", default="qhil1", help="vehicle id in the Zenoh key space (default qhil1)")
    v.add_argument("--zenoh", default=None, help=f"Zenoh endpoint (default {DEFAULT_ZENOH}, or the --zenoh-config "
                                                 "file's endpoints)")
    v.add_argument("--zenoh-config", default=None, help="Zenoh JSON5 config file (TLS, credentials, access control)")
    v.add_argument("--zenoh-allow-remote", action="store_true", help="allow a non-loopback Zenoh endpoint")
    _zenoh_listen(v)
    _foxglove_options(v, optional=False)
    v.add_argument("--can", action="append", default=None, metavar="INTERFACE:CHANNEL",
                   help="a CAN bus carrying the IMU, read for the /imu/<channel> channel (repeatable)")
    v.add_argument("--imu-rate", type=float, default=200.0, help="the IMU's sample rate in Hz (default 200, the ICD's)")
    v.add_argument("--max-wall", type=float, default=None, help="stop after this many wall-clock seconds")
    v.set_defaults(func=_cmd_view, zenoh_default=DEFAULT_ZENOH)


def _without(p: argparse.ArgumentParser, text: str) -> None:
    p.add_argument("--without", action="append", choices=("cold-atom-emulator", "altimeter-emulator"), help=text)


COMMANDS = {
    "run": (_add_run, "the whole pipeline: emulators, navigator, MAVLink out; a summary and a plot"),
    "faults": (_add_faults, "the fault matrix: each fault kind through the embedded pipeline, a table"),
    "imu": (_add_imu, "IMU emulator: 200 Hz increments on CAN"),
    "cold-atom": (_add_cold_atom, "cold-atom sensor emulator: window measurements on Zenoh"),
    "altimeter": (_add_altimeter, "altimeter emulator: altitude on Zenoh"),
    "router": (_add_router, "a Zenoh router on 127.0.0.1 that the services connect to "
                            "(any of them may then die and come back without cutting the others off)"),
    "navigator": (_add_navigator, "navigator: CAN + Zenoh in, MAVLink + Zenoh out"),
    "record": (_add_record, "record every CAN frame, Zenoh sample (qhil/**) and MAVLink packet to MCAP"),
    "recover": (_add_recover, "salvage a recording whose recorder died (up to its last chunk)"),
    "replay": (_add_replay, "put a recording back on the buses, or --check it against the navigator core"),
    "export-can": (_add_export_can, "write a recording's CAN frames as candump .log, .asc, .blf, .csv or .trc"),
    "view": (_add_view, "live view in Foxglove: the Zenoh key space served as Foxglove WebSocket on 127.0.0.1"),
    "export-mavlink": (_add_export_mavlink, "write a recording's MAVLink packets as a tlog (mavlogdump, MAVExplorer)"),
}
"""Subcommand -> (the function that adds its options, its one-line help)."""


def add_commands(sub, only: str | None = None) -> None:
    """Register the service subcommands on an argparse ``add_subparsers`` object.

    ``only``: the command being run; the others get only their name and help (enough for
    ``qhil --help``), so that building the parser imports nothing heavy.  None: all in full.
    """
    for name, (add, text) in COMMANDS.items():
        p = sub.add_parser(name, help=text)
        if only is None or only == name:
            add(p)
