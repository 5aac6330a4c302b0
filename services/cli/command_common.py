"""What the service subcommands of ``qhil`` share (:mod:`services.cli.commands`, :mod:`services.cli.recording_commands`):
the common options (``_common``: scenario, vehicle, speed, duration, seed, Zenoh; and the smaller groups
each ``_add_*`` of a command picks), every option's bounds and output paths checked before a command
starts (:func:`check_options`: one line, exit code 2), and what a handler needs first: the run options,
the scenario, the flight, the Zenoh session, the stop event.  The options themselves are listed in
:mod:`services.cli.commands`' docstring.  The names with a leading underscore are this package's own.
"""
from __future__ import annotations

import argparse
import os
import sys
import threading
from pathlib import Path

from services.bus.common import DEFAULT_RATE_HZ
from services.bus.connections import DEFAULT_ZENOH


PROCESS_SPEED = 200.0
"""``qhil run --can``'s default speed factor (services as processes, paced by the wall clock)."""


POLL_S = 0.1
"""Wall seconds between a waiting command's checks of its stop event (record, router)."""


def _speed(text: str) -> float:
    """``--speed``: a factor (1.0 = wall clock) or ``max`` (lockstep: as fast as the services run)."""
    from services.bus.common import LOCKSTEP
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


def _base_id(text: str) -> int:
    """``--base-id``: an 11-bit CAN identifier, a multiple of 0x10 (decimal or 0x hex), as
    :meth:`protocols.imu_can.ImuCanIds.from_base` takes (not imported here: it needs numpy)."""
    try:
        value = int(text, 0)
        if value % 0x10 or not 0 <= value <= 0x7F0:
            raise ValueError(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an IMU base CAN identifier, a multiple of 0x10 in "
                                         f"0x000..0x7F0 (e.g. 0x110), got {text!r}") from None
    return value


def _vehicles_option(p: argparse.ArgumentParser) -> None:
    """``--vehicles N``: a fleet (run: fly them; record: record them), :func:`services.emulators.fleet.plan`."""
    p.add_argument("--vehicles", type=int, default=1, metavar="N",
                   help="a fleet of N aircraft on the same buses (services/emulators/fleet.py: vehicle i has the next vehicle "
                        "id, seed, IMU base identifier (+0x10) and MAVLink system id after the first's; default 1)")


def _base_id_option(p: argparse.ArgumentParser) -> None:
    """``--base-id``: the IMU's base CAN identifier ``B`` (protocols/IMU_CAN_ICD.md; it owns ``B .. B + 15``)."""
    from services.bus.defaults import IMU_BASE_ID
    p.add_argument("--base-id", type=_base_id, default=IMU_BASE_ID, metavar="B",
                   help=f"the IMU's base CAN identifier, a multiple of 0x10 (default 0x{IMU_BASE_ID:03X}; "
                        "frames at B..B+15, protocols/IMU_CAN_ICD.md)")


def check_options(args) -> None:
    """Every numeric option's bounds, for whichever command was parsed (hil.validation; one line naming the
    option and the accepted range).  Called by :func:`services.cli.app.main` before the command starts; the
    checks that need the scenario (``--duration`` at least one IMU sample, ``--rate`` at most the IMU's)
    are in :func:`_scenario`."""
    from hil import validation as v
    from services.bus.common import LOCKSTEP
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
    for name in ("workers", "realisations", "vehicles"):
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
    from services.recording.store import check_output_dir, check_output_file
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
    from services.bus.common import RunOptions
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
    from services.bus.connections import open_zenoh
    return open_zenoh(zenoh_endpoint(args), listen, args.zenoh_config, args.zenoh_allow_remote)


def zenoh_endpoint(args) -> str | None:
    """--zenoh if given; else None when a --zenoh-config file supplies the endpoints; else the default."""
    if args.zenoh:
        return args.zenoh
    return None if args.zenoh_config else getattr(args, "zenoh_default", DEFAULT_ZENOH)


def _flight(make, scn, duration_s):
    """The flight's truth; SIGINT or SIGTERM while it is computed (a 78 h flight takes minutes) ends the
    command at once with exit code 0 and one line: nothing has started yet.

    The handler writes the line and leaves with ``os._exit(0)`` there and then, raising nothing: an exception
    raised by a signal can land inside a numba compilation (a clean checkout has no kernel cache), and
    unwinding or tearing down its half-built LLVM objects crashed the process in clean-clone test runs
    (SIGSEGV, exit -11), with the exit through ``SystemExit`` and with ``os._exit`` after it alike.  So the
    truth's compiled functions are compiled (or loaded) first with the signals held
    (:func:`services.bus.common.signals_held`, :func:`hil.warm.warm_truth`), and the handler acts after them.
    Nothing is open to close at this point."""
    import signal

    def interrupt(signum, frame):
        os.write(2, b"qhil: stopped while computing the flight; nothing was started\n")
        os._exit(0)

    try:
        old = [(sig, signal.signal(sig, interrupt)) for sig in (signal.SIGINT, signal.SIGTERM)]
    except ValueError:  # not the main thread: leave the handlers alone
        old = []
    try:
        from hil.warm import warm_truth
        from services.bus.common import signals_held
        with signals_held():  # the truth's compiled functions built whole (hil.warm), then the signal
            warm_truth()
        return make(scn, duration_s)
    finally:
        for sig, handler in old:
            signal.signal(sig, handler)


def _stop_event() -> threading.Event:
    from services.bus.common import install_signal_handlers
    stop = threading.Event()
    install_signal_handlers(stop)
    return stop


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


def _precheck_checkpoint(args, scn) -> None:
    if getattr(args, "checkpoint", None):
        from services.navigator.checkpoint import precheck
        precheck(args.checkpoint, scn.name, args.vehicle, args.seed)


def _checkpoint_options(p: argparse.ArgumentParser) -> None:
    from services.bus.defaults import CHECKPOINT_PERIOD_S as DEFAULT_PERIOD_S
    p.add_argument("--checkpoint", default=None, metavar="FILE",
                   help="navigator state file: resume from it if it exists (same scenario and options), and "
                        "rewrite it atomically every --checkpoint-period s; a corrupt or foreign file is an error")
    p.add_argument("--checkpoint-period", type=float, default=DEFAULT_PERIOD_S, metavar="SECONDS",
                   help=f"wall seconds between checkpoints (default {DEFAULT_PERIOD_S:g})")


def _fault_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--fault", action="append", default=None, metavar="KEY=VALUE",
                   help="inject a fault (services/emulators/faults.py), e.g. imu_loss_rate=0.01 (repeatable)")
    p.add_argument("--faults", default=None, metavar="FILE", help="a TOML file with a [faults] table")


def _faults(args, scn=None):
    """The run's :class:`services.emulators.faults.FaultConfig`: ``--faults FILE`` ([faults] table), then
    ``--fault KEY=VALUE`` items, then ``--imu-drop-every`` / ``--imu-corrupt-every`` (``qhil run``'s
    short forms of ``imu_drop_every`` / ``imu_corrupt_every``)."""
    from services.bus.connections import ConfigError
    from services.emulators.faults import FaultConfig
    drop, corrupt = getattr(args, "imu_drop_every", 0), getattr(args, "imu_corrupt_every", 0)
    try:
        base = FaultConfig.from_toml(args.faults) if args.faults else FaultConfig()
        items = list(args.fault or [])
        items += [f"imu_drop_every={drop}"] if drop else []
        items += [f"imu_corrupt_every={corrupt}"] if corrupt else []
        cfg = FaultConfig.from_items(items, base)
    except (OSError, ValueError) as exc:
        raise ConfigError(f"faults: {exc}") from None
    if scn is not None:
        _check_faults_for(cfg, scn)
    return cfg


def _check_faults_for(cfg, scn) -> None:
    """The fault bounds that depend on the scenario: at most one IMU burst per sample."""
    from services.bus.connections import ConfigError
    if cfg.imu_burst_rate > scn.imu.rate_hz:
        raise ConfigError(f"faults: fault imu_burst_rate = {cfg.imu_burst_rate:g}: must be in [0, "
                          f"{scn.imu.rate_hz:g}] bursts/s (at most one burst per IMU sample, the scenario's "
                          "imu.rate_hz)")


def _can_auth_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--can-auth-key", default=None, metavar="FILE",
                   help="the authenticated IMU CAN profile's 16-byte AES-128 key (32 hex digits or 16 raw bytes; "
                        "protocols/IMU_CAN_ICD.md section 6): the IMU signs every sample, the navigator believes "
                        "only those whose MAC verifies")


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


def _without(p: argparse.ArgumentParser, text: str) -> None:
    p.add_argument("--without", action="append", choices=("cold-atom-emulator", "altimeter-emulator"), help=text)
