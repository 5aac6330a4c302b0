"""The recording subcommands of ``qhil``: record, recover, replay, export-can, export-mavlink, export-ros2; each
command's parser (``_add_*``, registered by :data:`services.cli.commands.COMMANDS`) and handler (``_cmd_*``).  What a
recording holds is :mod:`services.recording.store`; what replay checks is :mod:`services.recording.replayer`.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from services.cli.command_common import (POLL_S, _base_id_option, _common, _fault_options, _faults, _log_time, _options,
                                     _overwrite, _rate, _scenario, _session, _stop_event, _vehicles_option, _without,
                                     _zenoh_listen, zenoh_endpoint)


QUIET_S = 1.0
"""``qhil record --until-done``: wall seconds without a new message, once every emulator is done and no
navigator holds its liveliness token, before it stops; counted from the last message and from the last
done message or token removal heard (a peer's last messages can come after those)."""


DEFAULT_FLUSH_PERIOD_S = 0.5
"""``qhil record``: wall seconds between chunk flushes (the most a SIGKILL can lose)."""


def _cmd_record(args) -> int:
    import time
    from services.bus.common import EMULATORS, NAVIGATOR, PeerWatch
    from services.bus.connections import check_mavlink, open_can
    from services.recording.recorder import Recorder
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
    from services.emulators import fleet
    members = fleet.plan(args.vehicles, options.vehicle, options.seed, args.base_id)
    if len(members) > 1 or args.base_id != fleet.FleetMember(options.vehicle, options.seed).base_id:
        meta["fleet"] = fleet.fleet_metadata(members)  # replay must know where each IMU is
    with _session(args, args.zenoh_listen) as session:
        rec = Recorder(args.file, session, buses, options, scn, args.mavlink, metadata=meta,
                       flush_period_s=args.flush_period, overwrite=args.overwrite, log_time=args.log_time,
                       fleet={m.vehicle: m.base_id for m in members})
        watches = [PeerWatch(session, m.vehicle) for m in members] if args.until_done else []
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
                # a navigator still working through its input (a loaded machine: seconds behind its
                # emulators) may be quiet for longer than QUIET_S while it computes: wait until it leaves.
                # A peer's last messages can arrive after its done message or token removal (PeerWatch):
                # the quiet time counts from the latest of those too
                if (watches and all(w.finished(expect) and w.none_alive([NAVIGATOR]) for w in watches)
                        and now - max([last_change] + [w.ended_at(n) or 0.0 for w in watches
                                                       for n in (*expect, NAVIGATOR)]) > QUIET_S):
                    break
        finally:
            for w in watches:
                w.close()
            counts = rec.stop()
    total = sum(counts.values())
    print(f"qhil record: {total} messages on {len(counts)} channels in {args.file}", file=sys.stderr)
    for topic, n in sorted(counts.items()):
        print(f"  {n:9d}  {topic}", file=sys.stderr)
    return 0


def _cmd_recover(args) -> int:
    from services.recording.recorder import recover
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
    from services.bus.connections import ConfigError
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
    from services.bus.connections import ConfigError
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
    from services.recording import store as recording, replayer
    from services.bus.connections import check_mavlink, load_can_auth_key, open_can, open_mavlink
    can_key = load_can_auth_key(args.can_auth_key)  # a bad key file: one line, before the recording is read
    changes = _nav_changes(args.nav_set)
    if args.check or args.bless:
        tol = (args.tol_position, args.tol_velocity, args.tol_attitude)
        rec = replayer.read_for_check(args.file)
        vehicles = [args.vehicle] if args.vehicle else replayer.fleet_of(rec)
        source, passed = args.file, True
        for vehicle in vehicles:  # a fleet's recording without --vehicle: every vehicle in turn
            if source != args.file:  # blessed into --out: the next vehicle's check reads that
                rec = replayer.read_for_check(source)
            result = replayer.check(source, tol, rec=rec, can_auth_key=can_key, vehicle=vehicle, **changes)
            print((f"{vehicle}: " if len(vehicles) > 1 else "") + result.text())
            passed = passed and result.passed
            if args.bless:
                replayer.bless(source, args.out, result, can_auth_key=can_key, vehicle=vehicle, **changes)
                source = args.out or args.file
                print(f"blessed: {source} now holds the current navigator's solutions"
                      + (f" of {vehicle}" if len(vehicles) > 1 else "")
                      + f" (they moved by up to {result.max_position_m:.3e} m, {result.max_velocity_mps:.3e} m/s, "
                        f"{result.max_attitude_rad:.3e} rad)")
        if args.bless:
            return 0
        return 0 if passed else 1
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
                                                 args.as_emulators, stop, args.vehicle)
        else:
            stats = replayer.replay_to_buses(rec, args.speed, bus, None, mav, args.inputs_only, False, stop,
                                             args.vehicle)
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


def _export(args, command: str, tmp_name: str, write, directory: bool = False) -> int:
    """An export of recording ``args.file`` to ``args.out``: never onto its input, written as ``tmp_name``
    beside it and renamed when complete; ``write(rec, tmp)`` writes it and returns the line to print and the
    number of items written.  None written (a recording without that kind of data, or a filter that matches
    nothing) is a one-line error, exit code 1, and no output file.  ``directory``: the output is a new
    directory (a rosbag2), which must not exist yet."""
    import os
    import shutil
    from services.recording import store as recording
    rec = recording.read(args.file)
    out = Path(args.out)
    if out.exists() and os.path.samefile(out, args.file):
        raise ValueError(f"{command} {args.file} {out}: the output is the input; give another file")
    if directory:
        if out.exists():
            raise ValueError(f"{command}: output {out}: exists; give a new directory (a rosbag2 is written whole)")
        recording.check_output_dir(out.parent if str(out.parent) else Path("."), f"{command}: output")
    else:
        recording.check_output_file(out, f"{command}: output")
    tmp = out.with_name(tmp_name)
    if directory:  # the directory is made under its own name (a rosbag2 names its files after it) in a hidden one
        shutil.rmtree(tmp, ignore_errors=True)  # a killed export's leftover of this same name
        tmp.mkdir()
    target = tmp / out.name if directory else tmp
    try:
        line, n = write(rec, target)
        if n == 0:  # nothing of the asked kind: an error, and no empty file left to be mistaken for a result
            print(f"qhil {command}: {args.file}: {line}; nothing written", file=sys.stderr)
            return 1
        target.replace(out)
    finally:
        if tmp.is_dir():
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            tmp.unlink(missing_ok=True)
    print(f"qhil {command}: {line}")
    return _damage_status(command, rec)


def _cmd_export_can(args) -> int:
    from services.recording import replayer
    topic = f"/can/{args.bus}" if args.bus else None
    out = Path(args.out)

    def write(rec, tmp):
        n = replayer.export_can(rec, str(tmp), args.clock, topic, channel=args.channel,
                                relative=args.timestamps == "relative")
        if n == 0:
            return "no CAN frames recorded" + (f" on {topic}" if topic else ""), 0
        return f"{n} frames to {args.out}", n
    # the suffix picks the format, so the temporary name keeps it
    return _export(args, "export-can", f".{out.stem}.partial{out.suffix}", write)


def _cmd_export_mavlink(args) -> int:
    from services.recording import replayer

    def write(rec, tmp):
        n, bad = replayer.export_mavlink(rec, tmp, args.clock, args.topic)
        if n == 0:
            return ("no MAVLink packets recorded" + (f" on {args.topic}" if args.topic
                                                     else " (a run with --mavlink '' sends none)"), 0)
        return f"{n} packets to {args.out}" + (f"; {bad} recorded packets do not parse as MAVLink 2" if bad else ""), n
    return _export(args, "export-mavlink", f".{Path(args.out).name}.partial", write)


def _cmd_export_ros2(args) -> int:
    from services.recording import ros_export

    def write(rec, tmp):
        result = ros_export.export_ros(rec, tmp, args.format, args.clock, args.vehicle)
        if result.written == 0:
            return "no IMU samples, solutions, truth or cold-atom windows recorded", 0
        return result.line(args.out), result.written
    out = Path(args.out)
    return _export(args, "export-ros2", f".{out.name}.partial", write, directory=args.format == "ros2")


def _damage_status(command: str, rec) -> int:
    """Exit code 1, and one line on stderr, when a recording had damaged chunks (each already named by a
    qhil.recording warning): the output holds everything readable, but not everything recorded."""
    chunks = [d for d in rec.damaged if d.kind == "chunk"]
    if not chunks:
        return 0
    print(f"qhil {command}: {rec.path}: {len(chunks)} damaged chunk(s) skipped, {rec.skipped} messages lost; "
          "the rest was used", file=sys.stderr)
    return 1


def _add_record(rc: argparse.ArgumentParser) -> None:
    _common(rc)
    rc.add_argument("file", help="MCAP file to write (a new file, or --overwrite)")
    _overwrite(rc)
    _log_time(rc)
    rc.add_argument("--can", action="append", default=None, help="INTERFACE:CHANNEL to record (repeatable)")
    _base_id_option(rc)
    _vehicles_option(rc)
    _zenoh_listen(rc)
    rc.add_argument("--mavlink", default=None, help="MAVLink to listen on, e.g. udpin:127.0.0.1:14551")
    _rate(rc, "the navigator's solution rate in Hz, for replay")
    _without(rc, "an emulator the navigator runs without (for replay)")
    rc.add_argument("--until-done", action="store_true",
                    help=f"stop once every emulator reported done, every navigator has left (its liveliness "
                         f"token gone) and the buses were quiet for {QUIET_S:g} s")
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
    from services.bus.defaults import TOL_ATTITUDE_RAD as DEFAULT_TOL_ATTITUDE_RAD
    from services.bus.defaults import TOL_POSITION_M as DEFAULT_TOL_POSITION_M
    from services.bus.defaults import TOL_VELOCITY_MPS as DEFAULT_TOL_VELOCITY_MPS
    rp.add_argument("file", help="MCAP recording")
    rp.add_argument("--vehicle", default=None,
                    help="a fleet's recording: this vehicle alone (--check/--bless default: every one in turn; onto "
                         "the buses: every message of every vehicle)")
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


def _add_export_file_args(ex: argparse.ArgumentParser, out_help: str, clock_default: str, clock_help: str,
                          clocks=("source", "log")) -> None:
    """The arguments every export command takes: the recording, the file to write, and ``--clock``
    (``source``: scenario time; ``log``: the receipt wall clock; ``clocks`` the choices)."""
    ex.add_argument("file", help="MCAP recording")
    ex.add_argument("out", help=out_help)
    ex.add_argument("--clock", choices=clocks, default=clock_default, help=clock_help)


def _add_export_can(ex: argparse.ArgumentParser) -> None:
    _add_export_file_args(ex, "output file; the suffix picks the format", "source",
                          "timestamps: scenario time (source, default) or the receipt wall clock (log; whichever "
                          "of the recording's MCAP times holds it, see --log-time)")
    ex.add_argument("--bus", default=None, help="only this bus (the NAME of /can/NAME)")
    ex.add_argument("--channel", default=None, metavar="IFACE",
                    help="candump .log: the interface name written on each line, e.g. vcan0 for canplayer "
                         "(default: the recorded bus name)")
    ex.add_argument("--timestamps", choices=("absolute", "relative"), default="absolute",
                    help="absolute: the --clock's own times (default); relative: from 0 at the first frame")
    ex.set_defaults(func=_cmd_export_can)


def _add_export_mavlink(ex: argparse.ArgumentParser) -> None:
    from services.bus.defaults import MAVLINK_CLOCKS
    _add_export_file_args(ex, "tlog to write (8-byte big-endian microseconds + the raw packet, as MAVProxy writes)",
                          MAVLINK_CLOCKS[0], "timestamps: the flight's clock (flight, default: scenario time plus "
                          "the run's start epoch, so the timeline is the flight's at whatever speed it ran), scenario "
                          "time alone (source), or the receipt wall clock (log; whichever of the recording's MCAP "
                          "times holds it, see --log-time)", clocks=MAVLINK_CLOCKS)
    ex.add_argument("--topic", default=None, help="only this MAVLink channel (default: every qhil.MavlinkPacket one)")
    ex.set_defaults(func=_cmd_export_mavlink)


def _add_export_ros2(ex: argparse.ArgumentParser) -> None:
    from services.bus.defaults import ROS_CLOCKS, ROS_FORMATS as FORMATS
    _add_export_file_args(ex, "rosbag2 directory to create (--format ros2), or ROS 1 .bag file (--format ros1)",
                          ROS_CLOCKS[0], "header stamps and bag times: scenario time (source, default: from 0, as a "
                          "ROS simulation's /clock) or the flight's clock (flight: plus the run's start epoch)",
                          clocks=ROS_CLOCKS)
    ex.add_argument("--format", choices=FORMATS, default=FORMATS[0],
                    help="ros2: rosbag2 with MCAP storage and CDR messages (default); ros1: a ROS 1 bag")
    ex.add_argument("--vehicle", default=None,
                    help="a fleet's recording: the vehicle to export (default: its first, the only one of most)")
    ex.set_defaults(func=_cmd_export_ros2)
