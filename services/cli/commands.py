"""The service subcommands of ``qhil`` (the entry point is :mod:`services.cli.app`): run, faults, imu,
cold-atom, altimeter, router, navigator, record, recover, replay, export-can, export-mavlink, export-ros2, view.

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
                          --checkpoint-period s (services/navigator/checkpoint.py)
    --mavlink-signing-key FILE   sign MAVLink 2 output with this 32-byte key (navigator, run)
    --can-auth-key FILE   imu, navigator, run: the authenticated IMU CAN profile's 16-byte key (the
                          IMU signs every sample, the navigator believes only verified ones); replay
                          --check/--bless: verify the recorded frames with it, as the live navigator did
    --mavlink-vehicle     navigator, run: appear to a ground station as a vehicle (HEARTBEAT
                          MAV_TYPE_FIXED_WING / MAV_AUTOPILOT_GENERIC from component 1)
    --gps-input           navigator, run: also send GPS_INPUT (an autopilot's external position
                          source, ArduPilot GPS_TYPE 14); --gps-time-origin UTC sets its GPS time
    --fault KEY=VALUE, --faults FILE   inject faults (services/emulators/faults.py): run, imu, cold-atom
    --base-id B           imu, navigator, run, record: the IMU's base CAN identifier (default 0x100)
    --vehicles N          run, record: a fleet of N aircraft on the same buses (services/emulators/fleet.py)

A bad option fails at start-up with one line (exit code 2).  SIGINT and SIGTERM
stop a service cleanly: sessions closed, files finished, exit code 0.

Each command's parser is built by its own ``_add_*`` function, and only for the
command being run (:func:`add_commands`' ``only``), so that start-up imports only
what that command needs; the handlers ``_cmd_*`` import the rest.  The recording
commands (record, recover, replay, export-can, export-mavlink, export-ros2) are in
:mod:`services.cli.recording_commands`; the options and checks every command shares in
:mod:`services.cli.command_common`.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from services.cli.command_common import (POLL_S, PROCESS_SPEED, _base_id_option, _can_auth_option, _check_faults_for,
                                     _checkpoint_options, _common, _fault_options, _faults, _flight, _log_time,
                                     _options, _overwrite, _precheck_checkpoint, _rate, _scenario, _session,
                                     _stop_event, _utc_ns, _vehicles_option, _without, _zenoh_listen,
                                     zenoh_endpoint)
from services.bus.connections import DEFAULT_FOXGLOVE, DEFAULT_MAVLINK, DEFAULT_ZENOH
from services.cli.recording_commands import (_add_export_can, _add_export_mavlink, _add_export_ros2, _add_record,
                                         _add_recover, _add_replay)


def _cmd_imu(args) -> int:
    from services.bus.connections import CanLink, check_can_cycle, load_can_auth_key, parse_can
    options = _options(args)
    faults = _faults(args)
    parse_can(args.can)
    if faults.imu_bus_down_s > 0:  # a local problem is said first, before the scenario, truth and imports
        check_can_cycle(args.can, "imu_bus_down")
    scn = _scenario(args)
    _check_faults_for(faults, scn)
    can_key = load_can_auth_key(args.can_auth_key)
    from hil.flight import Flight
    from services.emulators.sensors import ImuEmulator
    flight = _flight(Flight, scn, options.duration_s)
    stop = _stop_event()
    with CanLink(args.can, fd=args.framing == "fd") as link:
        with _session(args, args.zenoh_listen) as session:
            emu = ImuEmulator(flight, options, link.bus, session, args.framing, faults=faults, link=link,
                              can_auth_key=can_key, base_id=args.base_id)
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
    from services.emulators.sensors import ColdAtomEmulator
    faults = _faults(args)
    return _cmd_zenoh_emulator(args, lambda flight, options, session: ColdAtomEmulator(flight, options, session, faults))


def _cmd_altimeter(args) -> int:
    from services.emulators.sensors import AltimeterEmulator
    return _cmd_zenoh_emulator(args, AltimeterEmulator)


def _cmd_router(args) -> int:
    import time
    from services.bus.connections import open_zenoh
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
    from services.bus.common import EMULATORS
    from services.bus.connections import check_mavlink, load_signing_key, open_can, open_mavlink, parse_can
    from services.navigator.service import NavigatorService
    from services.cli.pipeline import save_navigator_run
    options, scn = _options(args), _scenario(args)
    expect = tuple(e for e in EMULATORS if e not in (args.without or []))
    key = load_signing_key(args.mavlink_signing_key)
    from services.bus.connections import load_can_auth_key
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
            nav = NavigatorService(scn, options, bus, session, mav, expect, args.rate, base_id=args.base_id,
                                   signing_key=key, checkpoint=args.checkpoint,
                                   checkpoint_period_s=args.checkpoint_period,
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


def _mavlink_out(args) -> dict:
    """The navigator's MAVLink output options as :class:`services.navigator.service.NavigatorService` keywords."""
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
    from services.cli import pipeline
    from services.bus.common import LOCKSTEP
    from services.bus.connections import ConfigError, check_can_interface, check_mavlink, load_signing_key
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
    from services.bus.connections import load_can_auth_key
    can_key = load_can_auth_key(args.can_auth_key)
    faults = _faults(args, scn)  # checked here, once, before anything starts
    _precheck_checkpoint(args, scn)
    members = _fleet(args, options, foxglove)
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
              f"{scn.name}, {pace}" + (f", {len(members)} vehicles" if len(members) > 1 else ""), file=sys.stderr)
        if len(members) > 1:
            results = pipeline.run_fleet(scn, options, members, args.mavlink, args.framing, args.rate, args.record,
                                         stop, flight, faults, signing_key=key, overwrite=args.overwrite,
                                         mavlink_out=_mavlink_out(args), can_auth_key=can_key, log_time=args.log_time)
            print(pipeline.fleet_summary(flight, members, results, out, not args.no_plot))
            if args.record:
                print(f"  recorded every bus to {args.record} (replay one vehicle: qhil replay {args.record} "
                      f"--vehicle {members[-1].vehicle})")
            return 0
        result = pipeline.run_embedded(scn, options, args.mavlink, args.framing, args.rate, args.record, stop, flight,
                                       faults, checkpoint=args.checkpoint, signing_key=key, overwrite=args.overwrite,
                                       mavlink_out=_mavlink_out(args), foxglove=foxglove,
                                       foxglove_allow_remote=args.foxglove_allow_remote, can_auth_key=can_key,
                                       log_time=args.log_time, fleet=members)
    else:
        zenoh = args.zenoh or (None if args.zenoh_config else DEFAULT_ZENOH)
        print(f"qhil run: services as processes on {args.can}, Zenoh {zenoh or args.zenoh_config}", file=sys.stderr)
        fault_args = [x for item in args.fault or [] for x in ("--fault", item)]
        fault_args += ["--faults", args.faults] if args.faults else []
        fault_args += [f"--fault=imu_drop_every={args.imu_drop_every}"] if args.imu_drop_every else []
        fault_args += [f"--fault=imu_corrupt_every={args.imu_corrupt_every}"] if args.imu_corrupt_every else []
        from hil.warm import warm
        from services.bus.common import signals_held
        with signals_held():  # compiled here, whole, before any service can be signalled: they load the cache
            warm()
        if stop.is_set():
            print("qhil run: stopped before the services started", file=sys.stderr)
            return 0
        close_view = None
        if foxglove is not None:  # in this process, a client of the run's router like the services
            from services.view.foxglove_view import start_beside
            close_view = start_beside(zenoh, args.zenoh_config, args.zenoh_allow_remote, options.vehicle, *foxglove,
                                      allow_remote=args.foxglove_allow_remote, can=args.can)
        try:
            rc = pipeline.run_processes(args.scenario, options, args.can, zenoh, args.mavlink, args.framing,
                                        args.rate, out, args.record, stop, checkpoint=args.checkpoint,
                                        signing_key_file=args.mavlink_signing_key, zenoh_config=args.zenoh_config,
                                        fault_args=fault_args, overwrite=args.overwrite,
                                        navigator_args=_mavlink_out_args(args), can_auth_key_file=args.can_auth_key,
                                        log_time=args.log_time, fleet=members)
        finally:
            if close_view is not None:
                close_view()
        if rc != 0:
            print(f"qhil run: a service exited with code {rc}", file=sys.stderr)
            return rc
        saved = [out / "navigator.npz"] if len(members) == 1 else [out / m.vehicle / "navigator.npz" for m in members]
        if stop.is_set() and not all(f.exists() for f in saved):  # stopped while a navigator was starting
            print("qhil run: stopped before every navigator had started; no solutions to summarise", file=sys.stderr)
            return 0
        if len(members) > 1:
            results = [pipeline.load_navigator_run(f, scn, args.rate) for f in saved]
            print(pipeline.fleet_summary(flight, members, results, out, not args.no_plot))
            if args.record:
                print(f"  recorded every bus to {args.record}")
            return 0
        result = pipeline.load_navigator_run(saved[0], scn, args.rate)
    print(pipeline.summary(flight, result, out, not args.no_plot))
    if args.record:
        print(f"  recorded every bus to {args.record}")
    return 0


def _fleet(args, options, foxglove) -> list:
    """The vehicles of ``qhil run`` (:func:`services.emulators.fleet.plan`): one, or ``--vehicles N`` of them; the options
    a fleet cannot take are refused here, in one line."""
    from services.emulators import fleet
    from services.bus.connections import ConfigError
    from services.bus.defaults import MAVLINK_SYSTEM_ID
    members = fleet.plan(args.vehicles, options.vehicle, options.seed, args.base_id,
                         MAVLINK_SYSTEM_ID if args.system_id is None else args.system_id)
    if len(members) > 1:
        for option, given in (("--checkpoint", args.checkpoint), ("--foxglove", foxglove)):
            if given:
                raise ConfigError(f"{option} is for one vehicle; a fleet (--vehicles {len(members)}) runs without it")
    return members


def _cmd_view(args) -> int:
    import time
    from services.view.foxglove_view import FoxgloveView
    from services.bus.connections import check_can_interface, open_can
    from services.view.foxglove_view import can_bus_name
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
              "layout services/view/foxglove-layout.json); Ctrl-C to stop", file=sys.stderr, flush=True)
        t0 = time.monotonic()
        while not stop.wait(POLL_S):
            if args.max_wall and time.monotonic() - t0 >= args.max_wall:
                break
    counts = view.counts
    print(f"qhil view: {sum(counts.values())} messages on {len(counts)} topics"
          + (f", {view.dropped} dropped" if view.dropped else ""), file=sys.stderr)
    return 0


def _cmd_faults(args) -> int:
    from services.cli import fault_matrix
    from services.bus.connections import ConfigError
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
    _vehicles_option(r)
    _base_id_option(r)
    r.add_argument("--system-id", type=int, default=None,
                   help="the (first) navigator's MAVLink system id (default 1)")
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
    r.add_argument("--no-plot", action="store_true",
                   help="write the solutions and print the summary, but no plot (matplotlib is not imported)")
    _checkpoint_options(r)
    _fault_options(r)
    _foxglove_options(r, optional=True)
    r.set_defaults(func=_cmd_run)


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
    _base_id_option(i)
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
    from services.bus.defaults import MAVLINK_COMPONENT_ID as DEFAULT_COMPONENT_ID
    from services.bus.defaults import MAVLINK_SYSTEM_ID as DEFAULT_SYSTEM_ID
    _common(n)
    n.add_argument("--can", required=True, help="INTERFACE:CHANNEL, e.g. socketcan:vcan0")
    n.add_argument("--mavlink", default=None, help="MAVLink output, e.g. udpout:127.0.0.1:14550")
    n.add_argument("--mavlink-signing-key", default=None, help="file with the 32-byte MAVLink 2 signing key (hex or raw)")
    n.add_argument("--mavlink-allow-remote", action="store_true", help="allow a non-loopback MAVLink address")
    _base_id_option(n)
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
    from services.bus.connections import check_foxglove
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
    "export-ros2": (_add_export_ros2, "write a recording as a ROS bag: rosbag2 (MCAP, CDR) or --format ros1"),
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
