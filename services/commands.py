"""The service subcommands of ``qhil``: run, imu, cold-atom, altimeter, navigator.

Every command takes the same options where they apply:

    --scenario FILE       scenario TOML (or a shipped name; default brighton-edinburgh)
    --vehicle ID          key-space chunk for this vehicle (default qhil1)
    --speed FACTOR        1.0 = wall clock (default 1.0; ``qhil run`` embedded: 200)
    --duration SECONDS    scenario time to fly (default: the scenario's)
    --seed N              realisation-0 seed of the sensors' errors (default 1)
    --zenoh ENDPOINT      tcp/127.0.0.1:PORT (loopback only unless --zenoh-allow-remote)
    --zenoh-config FILE   Zenoh JSON5 config (TLS, credentials, access control)
    --can INTERFACE:CHANNEL   python-can bus, e.g. socketcan:vcan0
    --mavlink CONNECTION  pymavlink string, e.g. udpout:127.0.0.1:14550

A bad option fails at start-up with one line (exit code 2).  SIGINT and SIGTERM
stop a service cleanly: sessions closed, files finished, exit code 0.
"""
from __future__ import annotations

import argparse
import sys
import threading
from pathlib import Path

DEFAULT_ZENOH = "tcp/127.0.0.1:7447"
DEFAULT_MAVLINK = "udpout:127.0.0.1:14550"


def _common(p: argparse.ArgumentParser, zenoh_default: str | None = DEFAULT_ZENOH, speed: float = 1.0) -> None:
    p.add_argument("--scenario", default=None, help="scenario TOML file or shipped name (default brighton-edinburgh)")
    p.add_argument("--vehicle", default="qhil1", help="vehicle id in the Zenoh key space (default qhil1)")
    p.add_argument("--speed", type=float, default=speed, help=f"speed factor, 1.0 = wall clock (default {speed:g})")
    p.add_argument("--duration", type=float, default=None, help="scenario seconds to fly (default: the scenario's)")
    p.add_argument("--seed", type=int, default=1, help="seed of the sensors' errors (default 1)")
    p.add_argument("--zenoh", default=zenoh_default, help=f"Zenoh endpoint (default {zenoh_default})")
    p.add_argument("--zenoh-config", default=None, help="Zenoh JSON5 config file (TLS, credentials, access control)")
    p.add_argument("--zenoh-allow-remote", action="store_true", help="allow a non-loopback Zenoh endpoint")


def _options(args):
    from services.common import RunOptions
    return RunOptions(vehicle=args.vehicle, speed=args.speed, duration_s=args.duration, seed=args.seed)


def _scenario(args):
    from hil import scenario
    return scenario.load(args.scenario)


def _session(args, listen: bool):
    from services.connections import open_zenoh
    return open_zenoh(args.zenoh, listen, args.zenoh_config, args.zenoh_allow_remote)


def _stop_event() -> threading.Event:
    from services.common import install_signal_handlers
    stop = threading.Event()
    install_signal_handlers(stop)
    return stop


def _cmd_imu(args) -> int:
    from hil.montecarlo import Flight
    from services.connections import open_can
    from services.emulators import ImuEmulator
    options, scn = _options(args), _scenario(args)
    stop = _stop_event()
    flight = Flight(scn, options.duration_s)
    with _session(args, args.zenoh_listen) as session, open_can(args.can, fd=args.framing == "fd") as bus:
        emu = ImuEmulator(flight, options, bus, session, args.framing)
        sent = emu.run(stop)
    print(f"imu-emulator: sent {sent} samples ({args.framing}), send errors {emu.send_errors}", file=sys.stderr)
    return 0


def _cmd_zenoh_emulator(args, cls) -> int:
    from hil.montecarlo import Flight
    options, scn = _options(args), _scenario(args)
    stop = _stop_event()
    flight = Flight(scn, options.duration_s)
    with _session(args, args.zenoh_listen) as session:
        emu = cls(flight, options, session)
        try:
            sent = emu.run(stop)
        finally:
            emu.close()
    print(f"{emu.name}: sent {sent} messages", file=sys.stderr)
    return 0


def _cmd_cold_atom(args) -> int:
    from services.emulators import ColdAtomEmulator
    return _cmd_zenoh_emulator(args, ColdAtomEmulator)


def _cmd_altimeter(args) -> int:
    from services.emulators import AltimeterEmulator
    return _cmd_zenoh_emulator(args, AltimeterEmulator)


def _signing_key(path: str | None) -> bytes | None:
    from protocols.mavlink_mapping import parse_signing_key
    from services.connections import ConfigError
    if path is None:
        return None
    try:
        return parse_signing_key(Path(path).read_bytes())
    except OSError as exc:
        raise ConfigError(f"--mavlink-signing-key {path}: cannot read: {exc.strerror}") from None
    except ValueError as exc:
        raise ConfigError(f"--mavlink-signing-key {path}: {exc}") from None


def _cmd_navigator(args) -> int:
    from services.common import EMULATORS
    from services.connections import check_mavlink, open_can, open_mavlink
    from services.navigator import NavigatorService
    from services.pipeline import save_navigator_run
    options, scn = _options(args), _scenario(args)
    expect = tuple(e for e in EMULATORS if e not in (args.without or []))
    key = _signing_key(args.mavlink_signing_key)
    if args.mavlink:
        check_mavlink(args.mavlink, args.mavlink_allow_remote)
    stop = _stop_event()
    with _session(args, args.zenoh_listen) as session, open_can(args.can) as bus:
        mav = open_mavlink(args.mavlink, args.system_id, args.component_id, args.mavlink_allow_remote) \
            if args.mavlink else None
        try:
            nav = NavigatorService(scn, options, bus, session, mav, expect, args.rate, signing_key=key)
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


def _cmd_run(args) -> int:
    from hil.montecarlo import Flight
    from services import pipeline
    from services.connections import check_mavlink, parse_can
    options, scn = _options(args), _scenario(args)
    if args.mavlink:
        check_mavlink(args.mavlink)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stop = _stop_event()
    flight = Flight(scn, options.duration_s)
    if args.can is None:
        print(f"qhil run: embedded pipeline (virtual CAN, in-process Zenoh), {flight.duration_s:.0f} s of "
              f"{scn.name} at {options.speed:g}x", file=sys.stderr)
        from services.emulators import ImuFaults
        faults = ImuFaults(args.imu_drop_every, args.imu_corrupt_every)
        result = pipeline.run_embedded(scn, options, args.mavlink, args.framing, args.rate, args.record, stop, flight,
                                       faults)
    else:
        parse_can(args.can)
        zenoh = args.zenoh or DEFAULT_ZENOH
        print(f"qhil run: services as processes on {args.can}, Zenoh {zenoh}", file=sys.stderr)
        rc = pipeline.run_processes(args.scenario, options, args.can, zenoh, args.mavlink, args.framing,
                                    args.rate, out, args.record, stop)
        if rc != 0:
            print(f"qhil run: a service exited with code {rc}", file=sys.stderr)
            return rc
        result = pipeline.load_navigator_run(out / "navigator.npz", scn, args.rate)
    print(pipeline.summary(flight, result, out))
    if args.record:
        print(f"  recorded every bus to {args.record}")
    return 0


def add_commands(sub) -> None:
    """Register the service subcommands on an argparse ``add_subparsers`` object."""
    from protocols.mavlink_mapping import DEFAULT_COMPONENT_ID, DEFAULT_SYSTEM_ID
    r = sub.add_parser("run", help="the whole pipeline: emulators, navigator, MAVLink out; a summary and a plot")
    _common(r, zenoh_default=None, speed=200.0)
    r.add_argument("--can", default=None, help="INTERFACE:CHANNEL; absent = embedded default (virtual bus, one process)")
    r.add_argument("--mavlink", default=DEFAULT_MAVLINK, help=f"MAVLink output (default {DEFAULT_MAVLINK})")
    r.add_argument("--framing", choices=("fd", "classic"), default="fd", help="IMU CAN framing (default fd)")
    r.add_argument("--rate", type=float, default=10.0, help="solution rate in Hz (default 10)")
    r.add_argument("--record", default=None, help="record every bus to this MCAP file")
    r.add_argument("--imu-drop-every", type=int, default=0, metavar="N",
                   help="embedded: do not send every Nth IMU sample (a lost frame; default 0 = off)")
    r.add_argument("--imu-corrupt-every", type=int, default=0, metavar="M",
                   help="embedded: flip one payload bit of every Mth IMU sample (a CRC failure; default 0 = off)")
    r.add_argument("--out", default="out/run", help="directory for the plot and solutions (default out/run)")
    r.set_defaults(func=_cmd_run)

    i = sub.add_parser("imu", help="IMU emulator: 200 Hz increments on CAN")
    _common(i)
    i.add_argument("--can", required=True, help="INTERFACE:CHANNEL, e.g. socketcan:vcan0")
    i.add_argument("--framing", choices=("fd", "classic"), default="fd")
    i.add_argument("--zenoh-listen", action="store_true", help="listen on --zenoh instead of connecting")
    i.set_defaults(func=_cmd_imu)
    for name, func, text in (("cold-atom", _cmd_cold_atom, "cold-atom sensor emulator: window measurements on Zenoh"),
                             ("altimeter", _cmd_altimeter, "altimeter emulator: altitude on Zenoh")):
        e = sub.add_parser(name, help=text)
        _common(e)
        e.add_argument("--zenoh-listen", action="store_true", help="listen on --zenoh instead of connecting")
        e.set_defaults(func=func)

    n = sub.add_parser("navigator", help="navigator: CAN + Zenoh in, MAVLink + Zenoh out")
    _common(n)
    n.add_argument("--can", required=True, help="INTERFACE:CHANNEL, e.g. socketcan:vcan0")
    n.add_argument("--mavlink", default=None, help="MAVLink output, e.g. udpout:127.0.0.1:14550")
    n.add_argument("--mavlink-signing-key", default=None, help="file with the 32-byte MAVLink 2 signing key (hex or raw)")
    n.add_argument("--mavlink-allow-remote", action="store_true", help="allow a non-loopback MAVLink address")
    n.add_argument("--system-id", type=int, default=DEFAULT_SYSTEM_ID)
    n.add_argument("--component-id", type=int, default=DEFAULT_COMPONENT_ID)
    n.add_argument("--rate", type=float, default=10.0, help="solution rate in Hz (default 10)")
    n.add_argument("--listen", dest="zenoh_listen", action="store_true",
                   help="listen on --zenoh (the emulators connect to it)")
    n.add_argument("--without", action="append", choices=("cold-atom-emulator", "altimeter-emulator"),
                   help="do not wait for this emulator (navigate without it)")
    n.add_argument("--out", default=None, help="directory to save the solutions and received inputs (navigator.npz)")
    n.set_defaults(func=_cmd_navigator)

