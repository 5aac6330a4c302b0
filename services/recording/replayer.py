"""The replayer: a recording back onto the buses, or through the navigator core as a regression check.

Check (:func:`check`): the inputs the navigator service accepted are rebuilt
from the recording by the service's own rules (:mod:`services.recording.recorded_inputs`): every recorded CAN frame is
decoded as the service decodes it and every decoded message goes through
:class:`services.navigator.input_gate.InputGate` (reordering, CRC, invalid, saturated,
duplicate, out-of-order and stuck samples rejected, gaps bridged, cold-atom
repeats and misreported sigma rejected), with the same counters by reason.  A
recording made on an authenticated IMU bus (``protocols/IMU_CAN_ICD.md`` section 6)
is verified with the run's key when it is given (``can_auth_key``), as by the
keyed live navigator; without it, its frames are accepted unverified and said so.
The accepted data go through
:class:`hil.navigator.Navigator` at full speed with the scenario's
``navigator_config(output_rate_hz=rate)`` (scenario and rate from the
recording's metadata, optionally changed), and the result is compared with the
recorded ``NavSolution`` stream at the same epochs: the largest position
difference (m, ECEF distance), velocity difference (m/s, norm of the NED
difference) and attitude difference (rad, rotation angle between the two
quaternions).  Because the service's output depends on the data alone (its
horizon), replay matches the live run to the last bit unless the code changed.

Bless (:func:`bless`): rewrite a recording's solution stream (and its
``/nav/location`` fixes) with the current core's output after an intended
change, printing what changed; MAVLink packets stay as recorded.

Bus replay (:func:`replay_to_buses`): every recorded message in receipt
order (the derived channels excepted: LocationFix, Log, decoded IMU, error
against truth), paced by its source time (the publish time, or the log time
of a recording whose metadata says ``log_time = scenario``) at ``speed`` (1.0 = the scenario's own pace):
CAN frames on a python-can bus, Zenoh samples on their keys with their
encodings, MAVLink packets on a pymavlink link.  ``as_emulators`` instead
stands in for the emulators in front of a live navigator: their liveliness
tokens, the navigator's start epoch, inputs only, then their done messages.
"""
from __future__ import annotations

import dataclasses
import json
import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hil import kernel as kn
from hil.earth import geodetic_to_ecef
from hil.navigator import Navigator, Solutions
from hil.scenario import dumps
from protocols import mcap_schemas as ms, zenoh_messages as zm
from protocols.errors import ProtocolError
from services.bus.defaults import MAVLINK_CLOCKS
from services.bus.defaults import TOL_ATTITUDE_RAD as DEFAULT_TOL_ATTITUDE_RAD
from services.bus.defaults import TOL_POSITION_M as DEFAULT_TOL_POSITION_M
from services.bus.defaults import TOL_VELOCITY_MPS as DEFAULT_TOL_VELOCITY_MPS
from services.recording.recorded_inputs import MALFORMED, NavInputs, RunInfo, decode_inputs, initial_state, run_info
from services.recording.mcap_records import copy_records
from services.recording.store import RAW_ZENOH_PREFIX, TOPIC_NAV_ERROR, TOPIC_NAV_LOCATION, Recording, read


# ---------------------------------------------------------------------------
# Navigation and comparison.

def navigate(inputs: NavInputs, info: RunInfo, **config_changes) -> Solutions:
    """Run the navigator core over the inputs at full speed (one batch)."""
    cfg = info.scenario.navigator_config(**{"output_rate_hz": info.rate_hz, **config_changes})
    nav = Navigator(cfg, initial_state(info))
    return nav.run(inputs.imu_t, inputs.imu, inputs.windows if cfg.calibration != "none" else None,
                   inputs.alt_t, inputs.alt_h)


def recorded_solutions(rec: Recording, info: RunInfo) -> list[zm.NavSolution]:
    """The recorded NavSolution stream of the run's vehicle, in time order."""
    key = zm.key_nav_solution(info.vehicle)
    sols = [ms.from_mcap_json("qhil.NavSolution", d) for _, _, d in rec.of_topic(key)]
    return sorted(sols, key=lambda s: s.t_ns)


def recorded_solution_columns(rec: Recording, info: RunInfo) -> ms.NavSolutionColumns:
    """:func:`recorded_solutions` as columns (what :func:`compare` reads), in the same (time) order."""
    cols = ms.nav_solution_columns([d for _, _, d in rec.of_topic(zm.key_nav_solution(info.vehicle))])
    return cols.take(np.argsort(cols.t_ns, kind="stable"))


def quat_angle(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Rotation angle (rad) between unit quaternions (w, x, y, z), rows of (n, 4); sign-insensitive."""
    w1, v1 = q1[:, :1], q1[:, 1:]
    w2, v2 = q2[:, :1], q2[:, 1:]
    # q1* q2 = (w1 w2 + v1.v2, w1 v2 - w2 v1 - v1 x v2)
    w = (w1 * w2 + np.sum(v1 * v2, axis=1, keepdims=True))[:, 0]
    v = w1 * v2 - w2 * v1 - np.cross(v1, v2)
    return 2.0 * np.arctan2(np.linalg.norm(v, axis=1), np.abs(w))


@dataclass
class CheckResult:
    """Largest differences between the recorded solutions and the replayed ones, and whether they pass."""
    n_recorded: int
    n_replayed: int
    n_compared: int
    max_position_m: float
    max_velocity_mps: float
    max_attitude_rad: float
    worst_t_s: float
    tolerances: tuple[float, float, float]
    inputs: dict
    notes: list[str]
    replayed: Solutions | None = None

    @property
    def passed(self) -> bool:
        tp, tv, ta = self.tolerances
        return (self.n_compared > 0 and self.n_recorded == self.n_replayed == self.n_compared
                and self.max_position_m <= tp and self.max_velocity_mps <= tv and self.max_attitude_rad <= ta)

    def text(self) -> str:
        tp, tv, ta = self.tolerances
        c = self.inputs
        lines = [f"replay check: {self.n_compared} solutions compared (recorded {self.n_recorded}, "
                 f"replayed {self.n_replayed})",
                 f"  inputs: IMU {c.get('imu.received', 0)} accepted, "
                 f"{c.get('imu.rejected', 0)} rejected, {c.get('imu.lost', 0)} lost; "
                 f"cold-atom {c.get('cold_atom_gyro.received', 0)} gyro + {c.get('cold_atom_accel.received', 0)} accel; "
                 f"altimeter {c.get('altimeter.received', 0)}",
                 f"  max position difference {self.max_position_m:.3e} m   (tolerance {tp:g})",
                 f"  max velocity difference {self.max_velocity_mps:.3e} m/s (tolerance {tv:g})",
                 f"  max attitude difference {self.max_attitude_rad:.3e} rad (tolerance {ta:g})"]
        if self.n_compared:
            lines.append(f"  worst epoch t = {self.worst_t_s:.3f} s")
        lines += [f"  note: {n}" for n in self.notes]
        lines.append("  PASS" if self.passed else "  FAIL")
        return "\n".join(lines)


def compare(recorded: list[zm.NavSolution] | ms.NavSolutionColumns, replayed: Solutions,
            tolerances=(DEFAULT_TOL_POSITION_M, DEFAULT_TOL_VELOCITY_MPS, DEFAULT_TOL_ATTITUDE_RAD),
            inputs: dict | None = None, notes: list[str] | None = None) -> CheckResult:
    """Compare at common epochs (ns); ``recorded``: decoded solutions or their columns."""
    notes = list(notes or [])
    if not isinstance(recorded, ms.NavSolutionColumns):
        recorded = ms.NavSolutionColumns.of(recorded)
    t_rec = recorded.t_ns
    common, i_rec, i_rep = np.intersect1d(t_rec, replayed.t_ns, return_indices=True)
    if len(common) != len(t_rec) or len(common) != len(replayed.t_ns):
        notes.append(f"epochs differ: {len(t_rec) - len(common)} recorded only, "
                     f"{len(replayed.t_ns) - len(common)} replayed only")
    if not len(common):
        return CheckResult(len(t_rec), len(replayed.t_ns), 0, math.inf, math.inf, math.inf, math.nan,
                           tuple(tolerances), inputs or {}, notes, replayed)
    rec = recorded.take(i_rec)
    rows = replayed.rows[i_rep]
    p1 = geodetic_to_ecef(rec.lat_rad, rec.lon_rad, rec.alt_m)
    p2 = geodetic_to_ecef(rows[:, kn.O_LAT], rows[:, kn.O_LON], rows[:, kn.O_H])
    dp = np.linalg.norm(p1 - p2, axis=1)
    dv = np.linalg.norm(rec.vel_ned - rows[:, kn.O_VEL:kn.O_VEL + 3], axis=1)
    da = quat_angle(rec.quat_nb, rows[:, kn.O_QUAT:kn.O_QUAT + 4])
    tp, tv, ta = tolerances
    tiny = np.finfo(float).tiny  # a zero tolerance (an exact check) still ranks the epochs
    with np.errstate(over="ignore"):
        worst = int(np.argmax(np.maximum.reduce([dp / max(tp, tiny), dv / max(tv, tiny), da / max(ta, tiny)])))
    return CheckResult(len(t_rec), len(replayed.t_ns), len(common), float(dp.max()), float(dv.max()),
                       float(da.max()), float(common[worst]) * 1e-9, tuple(tolerances), inputs or {}, notes, replayed)


AUTH_COUNTERS = ("imu.rejected.unauthenticated", "imu.rejected.mac", "imu.rejected.stale", "imu.auth.collisions",
                 "imu.auth.unverified")
"""The counters of the authenticated IMU profile (protocols/IMU_CAN_ICD.md section 6; services/navigator/input_gate.py)."""


def _auth_notes(inputs: NavInputs, keyed: bool, live: dict | None) -> list[str]:
    """What replay saw of the authenticated IMU profile, as the live navigator says it (``keyed``: replayed with
    ``--can-auth-key``), and whether the live navigator (its last status's counters ``live``) saw the same."""
    c, notes = inputs.counters, []
    n_unverified = c.get("imu.auth.unverified", 0)
    if n_unverified:
        notes.append(f"{n_unverified} IMU frames carry the authenticated profile but no --can-auth-key was given: "
                     "replayed UNVERIFIED (a forged frame cannot be told from a genuine one); give the run's key "
                     "to verify them")
    if keyed:
        rej = ", ".join(f"{k.rsplit('.', 1)[1]} {c[k]}" for k in AUTH_COUNTERS[:3] if c.get(k))
        coll = c.get("imu.auth.collisions", 0)
        notes.append(f"IMU frames verified with --can-auth-key: {c.get('imu.received', 0)} accepted; rejected "
                     f"{rej or 'none'}; {coll} collisions of different frames for one sequence"
                     + (" (forgery alarm)" if coll else ""))
        if not c.get("imu.received") and c.get("imu.rejected.unauthenticated"):
            notes.append("the recording's IMU frames carry no authenticator: it was made without --can-auth-key")
    if live is not None:
        got = {k: c.get(k, 0) for k in AUTH_COUNTERS if c.get(k) or live.get(k)}
        was = {k: live.get(k, 0) for k in got}
        if got != was:
            hint = ""
            if not keyed and any(was.get(k) for k in AUTH_COUNTERS[:2] + AUTH_COUNTERS[3:4]):
                hint = ": the live navigator had the key; replay with --can-auth-key and the run's key"
            elif keyed and was.get("imu.auth.unverified"):
                hint = ": the live navigator had no key"
            notes.append(f"IMU authentication counters differ from the live navigator's (replay {got}, "
                         f"live {was}){hint}")
    return notes


def _live_notes(rec: Recording, info: RunInfo, inputs: NavInputs, keyed: bool = False) -> list[str]:
    """Things the live navigator reported that replay cannot reproduce (stale windows depend on timing),
    records of the recording that could not be read, and what replay saw of the authenticated IMU profile
    (``keyed``: replayed with the key; :func:`_auth_notes`)."""
    notes = []
    for d in rec.damaged:  # what could not be read is not compared: say so, with where it was
        notes.append(f"damaged recording: {d.text(rec.first_log_ns)}; the check compares what remains")
    if inputs.counters.get(MALFORMED):
        notes.append(f"{inputs.counters[MALFORMED]} malformed input records in the recording were skipped")
    key = zm.key_nav_status(info.vehicle)
    last = None
    for _, _, d in rec.of_topic(key):
        last = ms.from_mcap_json("qhil.NavStatus", d)
    if last is not None:
        stale = {k: v for k, v in last.counters.items()
                 if k.endswith(".rejected.stale") and not k.startswith("imu.") and v}  # imu's: replays (keyed)
        if stale:
            notes.append(f"the live navigator rejected late cold-atom windows {stale}; replay uses every window")
        live_imu = last.counters.get("imu.received")
        if live_imu is not None and live_imu != inputs.counters.get("imu.received"):
            notes.append(f"the live navigator accepted {live_imu} IMU samples (last status), the recording "
                         f"holds {inputs.counters.get('imu.received')}")
    return notes + _auth_notes(inputs, keyed, None if last is None else last.counters)


CHECKED_SCHEMAS = frozenset({"qhil.CanFrame", "qhil.ColdAtomMeasurement", "qhil.AltimeterSample", "qhil.NavSolution",
                             "qhil.NavStatus"})
"""The channels a check reads of a recording (by schema): the navigator's inputs, its recorded solutions
and status.  The rest (decoded IMU samples, MAVLink, the map and error channels) is not read into memory."""


def read_for_check(path: str | Path) -> Recording:
    """The part of a recording that :func:`check` uses (:data:`CHECKED_SCHEMAS`), read."""
    return read(path, keep=lambda ch: ch.schema in CHECKED_SCHEMAS)


def fleet_of(rec: Recording) -> list[str]:
    """The vehicle ids a recording holds (one, or a fleet's: :func:`services.emulators.fleet.members_of`)."""
    from services.emulators.fleet import members_of
    from services.recording.store import qhil_metadata
    return [m.vehicle for m in members_of(qhil_metadata(rec))]


def check(path: str | Path, tolerances=(DEFAULT_TOL_POSITION_M, DEFAULT_TOL_VELOCITY_MPS, DEFAULT_TOL_ATTITUDE_RAD),
          rec: Recording | None = None, can_auth_key: bytes | None = None, vehicle: str | None = None,
          **config_changes) -> CheckResult:
    """Replay a recording's inputs through the current navigator core and compare with its recorded output.

    ``vehicle``: which vehicle of a fleet's recording (:mod:`services.emulators.fleet`; None: its first, the only one of
    a one-vehicle recording): its own frames and samples are the inputs, its solutions the output.

    ``can_auth_key``: the run's 16-byte authenticated-profile key (``--can-auth-key``), to verify the recorded
    IMU frames as the live navigator given it did (:func:`decode_inputs`).  ``config_changes`` override
    :class:`hil.navigator.NavigatorConfig` fields (e.g. ``gyro_bias_walk``).
    """
    rec = rec or read_for_check(path)
    info = run_info(rec, vehicle)
    inputs = decode_inputs(rec, info, can_auth_key=can_auth_key)
    replayed = navigate(inputs, info, **config_changes)
    return compare(recorded_solution_columns(rec, info), replayed, tolerances, inputs.counters,
                   _live_notes(rec, info, inputs, can_auth_key is not None))


def bless(path: str | Path, out: str | Path | None = None, result: CheckResult | None = None,
          can_auth_key: bytes | None = None, vehicle: str | None = None, **config_changes) -> CheckResult:
    """Rewrite a recording's solutions with the current core's output (after an intended change).

    The recorded NavSolution stream and its ``/nav/location`` fixes get the
    replayed position, velocity, attitude and bias estimates (accuracy and
    flags kept), and ``/nav/error`` the error of the new solutions against the recorded truth; with ``config_changes`` the scenario metadata gets them too,
    so the next check uses them.  A ``blessed`` metadata record says when, by
    which version and by how much the solutions moved.  ``out`` defaults to
    rewriting ``path`` in place.  ``can_auth_key``, ``vehicle``: as for :func:`check` (a fleet's recording:
    that vehicle's solutions and derived channels, the others' as they are).
    """
    rec = read(path)
    info = run_info(rec, vehicle)
    if result is None:
        result = check(path, rec=rec, can_auth_key=can_auth_key, vehicle=vehicle, **config_changes)
    rep = result.replayed
    if result.n_compared != result.n_recorded or result.n_replayed != result.n_recorded:
        raise ValueError(f"{path}: replay gives different solution epochs ({result.n_replayed} vs "
                         f"{result.n_recorded} recorded); regenerate the recording with its documented command")
    by_t = {int(t): rep.rows[i] for i, t in enumerate(rep.t_ns)}
    key = zm.key_nav_solution(info.vehicle)

    def new_solution(data: bytes) -> zm.NavSolution:
        s = ms.from_mcap_json("qhil.NavSolution", data)
        r = by_t[s.t_ns]
        return dataclasses.replace(s, lat_rad=float(r[kn.O_LAT]), lon_rad=float(r[kn.O_LON]), alt_m=float(r[kn.O_H]),
                                   vel_ned=tuple(map(float, r[kn.O_VEL:kn.O_VEL + 3])),
                                   quat_nb=tuple(map(float, r[kn.O_QUAT:kn.O_QUAT + 4])),
                                   gyro_bias_est=tuple(map(float, r[kn.O_BIAS:kn.O_BIAS + 3])),
                                   accel_bias_est=tuple(map(float, r[kn.O_BIAS + 3:kn.O_BIAS + 6])))
    last_solution: list[zm.NavSolution] = []
    from services.navigator.derived import NavErrorTracker
    tracker, errors = NavErrorTracker(), {}  # the error against truth, again from the new solutions
    truth_key = zm.key_truth(info.vehicle)
    from services.recording.recorder import vehicle_topic
    fleet = info.fleet or (info.vehicle,)
    topic_error, topic_location = (vehicle_topic(t, info.vehicle, fleet) for t in (TOPIC_NAV_ERROR, TOPIC_NAV_LOCATION))

    def transform(topic, schema, log_ns, pub_ns, data):
        if topic == key and schema == "qhil.NavSolution":
            s = new_solution(data)
            last_solution[:] = [s]
            errors.update(tracker.solution(s))
            return ms.to_mcap_json(s)
        if topic == truth_key and schema == "qhil.TruthSample":
            errors.update(tracker.truth(ms.from_mcap_json(schema, data)))
            return data
        if topic == topic_error and schema == "qhil.NavError":
            return errors.pop(json.loads(data)["t_ns"], data)
        if topic == topic_location:
            t = json.loads(data)["timestamp"]
            t_ns = t["sec"] * 1_000_000_000 + t["nsec"]
            if last_solution and last_solution[0].t_ns == t_ns:
                return ms.to_location_fix(last_solution[0], json.loads(data).get("frame_id", "nav"))
        return data

    meta_changes = {}
    if config_changes:
        scn = dataclasses.replace(info.scenario, navigator=dataclasses.replace(info.scenario.navigator, **config_changes))
        meta_changes["scenario"] = {"name": scn.name, "toml": dumps(scn)}
    from services.recording.recorder import qhil_version
    blessed = {"wall_ns": str(time.time_ns()), "version": qhil_version(), "changes": json.dumps(config_changes),
               "max_position_m": repr(result.max_position_m), "max_velocity_mps": repr(result.max_velocity_mps),
               "max_attitude_rad": repr(result.max_attitude_rad)}
    out = Path(out or path)
    copy_records(path, out, transform, extra_metadata={"blessed": blessed}, replace_metadata=meta_changes)
    return result


# ---------------------------------------------------------------------------
# Back onto the buses.

@dataclass
class ReplayStats:
    sent: dict = field(default_factory=dict)
    send_errors: int = 0
    wall_s: float = 0.0


_INPUT_SCHEMAS = {"qhil.CanFrame", "qhil.ColdAtomMeasurement", "qhil.AltimeterSample", "qhil.TruthSample"}


_DERIVED_SCHEMAS = {"foxglove.LocationFix", "foxglove.Log", "qhil.ImuSample", "qhil.NavError"}
"""Channels the recorder derives from the buses' messages (:mod:`services.recording.recorder`): not replayed."""


def replay_to_buses(rec: Recording, speed: float = 1.0, bus=None, session=None, mav=None,
                    inputs_only: bool = False, as_emulators: bool = False,
                    stop: threading.Event | None = None, vehicle: str | None = None) -> ReplayStats:
    """Put a recording back on the buses, paced by source time at ``speed`` (see the module docstring).

    Messages for a bus that is not given are skipped.  ``inputs_only``: only
    the sensors' streams (CAN, cold-atom, altimeter, truth), not the
    navigator's outputs or clock messages.  ``vehicle``: one vehicle of a fleet's recording
    (:mod:`services.emulators.fleet`) alone: the CAN frames of its IMU's identifiers, the Zenoh samples of its key
    space, its navigator's MAVLink (None: every message, every vehicle's).
    """
    from contextlib import ExitStack

    import can
    from services.bus.common import EmulatorStartup, Pacer, send_with_retry
    stop = stop or threading.Event()
    info = run_info(rec, vehicle)
    stats = ReplayStats()
    keep = None if vehicle is None else _vehicle_channels(rec, info)
    if not speed > 0:
        raise ValueError(f"--speed must be > 0, got {speed}")
    inputs_only = inputs_only or as_emulators
    tokens = ExitStack()
    t_wall = time.monotonic()
    if as_emulators:
        if session is None:
            raise ValueError("replay as emulators needs a Zenoh session")
        startup = tokens.enter_context(EmulatorStartup(session, info.vehicle, info.expect))
        pacer = startup.wait(stop)
        if pacer is None:
            tokens.close()
            return stats
        pacer = Pacer(pacer.epoch_wall_ns, speed)
    else:
        first = min((m[rec.source_at] for m in rec.messages), default=0)
        pacer = Pacer(time.time_ns() - int(first / speed), speed)
    encodings: dict[int, object] = {}
    due = 0
    src = rec.source_at  # the source (scenario) time of each message: its publish or its log time
    try:
        for m in rec.messages:
            cid, data = m[0], m[3]
            if stop.is_set():
                break
            ch = rec.channels[cid]
            if inputs_only and ch.schema not in _INPUT_SCHEMAS:
                continue
            if keep is not None and not keep(ch, data):
                continue
            due = max(due, m[src])
            if not pacer.wait_until(due, stop):
                break
            if ch.schema == "qhil.CanFrame":
                if bus is None:
                    continue
                f = ms.from_mcap_json(ch.schema, data)
                msg = can.Message(arbitration_id=f.arbitration_id, data=f.data, is_fd=f.is_fd,
                                  is_extended_id=f.is_extended, bitrate_switch=f.bitrate_switch,
                                  error_state_indicator=f.error_state_indicator, is_error_frame=f.is_error_frame,
                                  is_remote_frame=f.is_remote_frame)
                if not send_with_retry(bus, msg):
                    stats.send_errors += 1
                    continue
            elif ch.schema == "qhil.MavlinkPacket":
                if mav is None:
                    continue
                mav.write(ms.from_mcap_json(ch.schema, data).raw)
            elif ch.schema in _DERIVED_SCHEMAS:
                continue  # written by the recorder from other messages, never on a bus
            else:
                if session is None or "zenoh_key" not in ch.metadata:
                    continue
                import zenoh
                enc = encodings.get(cid)
                if enc is None:
                    enc = encodings[cid] = zenoh.Encoding(ch.metadata.get("zenoh_encoding", "zenoh/bytes"))
                if ch.schema == "qhil.ZenohSample":
                    doc = ms.from_mcap_json(ch.schema, data)
                    if doc["kind"] == "delete":
                        session.delete(doc["key_expr"])
                    else:
                        session.put(doc["key_expr"], doc["payload"], encoding=enc)
                else:
                    session.put(ch.metadata["zenoh_key"], zm.encode(ms.from_mcap_json(ch.schema, data)), encoding=enc)
            stats.sent[ch.topic] = stats.sent.get(ch.topic, 0) + 1
        if as_emulators:
            startup.done({"t_end_ns": due, "count": 0})
    finally:
        tokens.close()
    stats.wall_s = time.monotonic() - t_wall
    return stats


def _vehicle_channels(rec: Recording, info: RunInfo):
    """``keep(channel, data)``: whether a message of a fleet's recording is ``info.vehicle``'s (its IMU's CAN
    identifiers, its Zenoh key space, its MAVLink channel)."""
    from protocols import imu_can
    from services.recording.store import mavlink_topic
    ids = imu_can.ImuCanIds.from_base(info.base_id)
    own_ids = {*ids.classic, ids.fd, ids.auth}
    prefix = f"qhil/{info.vehicle}/"
    mav = mavlink_topic(info.vehicle, info.fleet or (info.vehicle,))

    def keep(ch, data) -> bool:
        if ch.schema == "qhil.CanFrame":
            try:
                return int(json.loads(data)["arbitration_id"]) in own_ids
            except (ValueError, KeyError, TypeError):
                return False  # a damaged document belongs to no vehicle
        if ch.schema == "qhil.MavlinkPacket":
            return ch.topic == mav
        return ch.metadata.get("zenoh_key", "").startswith(prefix)
    return keep


CAN_ERR_FLAG = 0x20000000
"""Linux SocketCAN's error-frame flag in a CAN id (``linux/can.h``), as candump writes error frames."""


CANFD_BRS, CANFD_ESI = 0x01, 0x02
"""CAN FD flags in a candump ``ID##F...`` line (``linux/can.h``)."""


def candump_line(t_ns: int, channel: str, f: ms.CanFrame) -> str:
    """One frame as ``candump -L`` writes it (can-utils ``lib.c``), which ``canplayer`` reads:
    ``(SSSSSSSSSS.UUUUUU) IFACE ID#DATA``, ``ID##FDATA`` for CAN FD (F: one hex digit of flags, 1 = bit
    rate switch, 2 = error state indicator), ``ID#R`` for a remote frame; ID is 3 hex digits, 8 for an
    extended id or an error frame (the id with :data:`CAN_ERR_FLAG`); data in upper-case hex.
    ``t_ns`` >= 0: seconds zero-padded to 10 digits and microseconds to 6, from integer ns (no rounding
    through a float)."""
    sec, rest = divmod(int(t_ns), 1_000_000_000)
    if f.is_error_frame:
        head = f"{(f.arbitration_id & 0x1FFFFFFF) | CAN_ERR_FLAG:08X}#"
    elif f.is_extended:
        head = f"{f.arbitration_id:08X}#"
    else:
        head = f"{f.arbitration_id:03X}#"
    if f.is_remote_frame and not f.is_error_frame:
        body = "R"
    elif f.is_fd and not f.is_error_frame:
        body = f"#{(CANFD_BRS if f.bitrate_switch else 0) | (CANFD_ESI if f.error_state_indicator else 0):X}" \
               + bytes(f.data).hex().upper()
    else:
        body = bytes(f.data).hex().upper()
    return f"({sec:010d}.{rest // 1000:06d}) {channel} {head}{body}\n"


def export_can(rec: Recording, out: str | Path, clock: str = "source", topic: str | None = None,
               channel: str | None = None, relative: bool = False) -> int:
    """Write a recording's CAN frames: ``.log`` as ``candump -L`` (:func:`candump_line`, for ``canplayer``
    and ``cantools decode``), other suffixes with python-can's ``can.Logger`` (``.asc``, ``.blf``,
    ``.csv``, ``.trc``).  ``clock`` "source": timestamps are scenario seconds; "log": the wall-clock
    receipt time (the MCAP log time of a ``--log-time receipt`` recording, the publish time of a
    ``--log-time scenario`` one: :attr:`services.recording.store.Recording.receipt_at`).  ``relative``: from 0 at the earliest exported
    frame.  ``channel``: the interface name on each ``.log`` line (e.g. ``vcan0``; default the recorded
    bus name).  Returns the number of frames written."""
    if clock not in ("source", "log"):
        raise ValueError(f"--clock must be source or log, not {clock!r}")
    candump = Path(out).suffix.lower() == ".log"
    if channel is not None and not candump:
        raise ValueError(f"--channel names the interface in a candump .log; {Path(out).name} is not one")
    if channel is not None and (not channel or any(c.isspace() for c in channel)):
        raise ValueError(f"--channel {channel!r}: an interface name, e.g. vcan0 (no spaces)")
    frames = []
    at = rec.source_at if clock == "source" else rec.receipt_at
    for ch, *times, data in rec.of_schema("qhil.CanFrame"):
        if topic is not None and ch.topic != topic:
            continue
        frames.append((times[at - 1], ms.from_mcap_json(ch.schema, data)))
    t0 = min((t for t, _ in frames), default=0) if relative else 0
    if candump:
        with open(out, "w", encoding="ascii", newline="\n") as f:
            for t, fr in frames:
                f.write(candump_line(max(t - t0, 0), channel or fr.channel or "can0", fr))
        return len(frames)
    import can
    logger = can.Logger(str(out))
    try:
        for t, f in frames:
            logger.on_message_received(can.Message(
                timestamp=(t - t0) * 1e-9, arbitration_id=f.arbitration_id, data=f.data, is_fd=f.is_fd,
                is_extended_id=f.is_extended, bitrate_switch=f.bitrate_switch,
                error_state_indicator=f.error_state_indicator, is_error_frame=f.is_error_frame,
                is_remote_frame=f.is_remote_frame, channel=f.channel or None))
    finally:
        logger.stop()
    return len(frames)


def run_epoch_ns(rec: Recording) -> int | None:
    """The run's epoch as recorded: the wall-clock ns (since the Unix epoch) of scenario time 0 in the
    navigator's clock start (``qhil/<vehicle>/clock/start``; the earliest of a fleet's), or None when the
    recording holds none (or none that parses)."""
    epochs = []
    for ch, *_, data in rec.of_schema("qhil.ZenohSample"):
        if not ch.topic.endswith("/clock/start"):
            continue
        try:
            doc = json.loads(ms.from_mcap_json(ch.schema, data)["payload"])
            epochs.append(int(doc["epoch_wall_ns"]))
        except (ProtocolError, ValueError, KeyError, TypeError):
            continue
    return min(epochs, default=None)


def export_mavlink(rec: Recording, out: str | Path, clock: str = "flight", topic: str | None = None) -> tuple[int, int]:
    """Write a recording's MAVLink packets (every ``qhil.MavlinkPacket`` channel, or ``topic``) as a tlog:
    per packet an 8-byte big-endian timestamp in microseconds, then the packet's bytes exactly as recorded,
    in recorded order (what MAVProxy's ``--logfile`` writes; mavlogdump and MAVExplorer read it).

    ``clock`` "flight" (the default): scenario time plus the run's epoch (:func:`run_epoch_ns`), so the tlog's
    timeline is the flight's at its own pace and its dates are the run's, whatever speed it was run at (a
    60 s flight run at lockstep speed spans 60 s, not the 2 s it took); a recording without the navigator's
    clock start takes the epoch from its first exported packet (its receipt time less its scenario time).
    "source": scenario time alone (from the Unix epoch: 1970 dates).  "log": the wall-clock receipt time (the
    MCAP log time of a ``--log-time receipt`` recording, the publish time of a ``--log-time scenario`` one).
    Returns (packets written, how many of them do not parse as MAVLink 2 common: written all the same, as on
    the link).  A record whose JSON does not fit its schema is skipped and counted in the second number too."""
    import struct
    from pymavlink.dialects.v20 import common as mavlink
    if clock not in MAVLINK_CLOCKS:
        raise ValueError(f"--clock must be one of {', '.join(MAVLINK_CLOCKS)}, not {clock!r}")
    n = bad = 0
    pack = struct.Struct(">Q").pack
    offset = run_epoch_ns(rec) if clock == "flight" else 0
    with open(out, "wb") as f:
        at = rec.receipt_at if clock == "log" else rec.source_at
        for ch, *times, data in rec.of_schema("qhil.MavlinkPacket"):
            if topic is not None and ch.topic != topic:
                continue
            if offset is None:  # no clock start recorded: the first packet's receipt less its scenario time
                offset = times[rec.receipt_at - 1] - times[rec.source_at - 1]
            try:
                raw = ms.from_mcap_json(ch.schema, data).raw
            except ProtocolError:
                bad += 1
                continue
            parser = mavlink.MAVLink(None)
            parser.robust_parsing = True
            try:
                ok = any(m.get_type() != "BAD_DATA" for m in (parser.parse_buffer(raw) or []))
            except Exception:
                ok = False
            bad += not ok
            f.write(pack(max(times[at - 1] + offset, 0) // 1000) + raw)
            n += 1
    return n, bad


__all__ = ["RunInfo", "run_info", "NavInputs", "decode_inputs", "navigate", "recorded_solutions",
           "recorded_solution_columns", "compare", "run_epoch_ns",
           "CheckResult", "check", "bless", "replay_to_buses", "export_can", "export_mavlink", "candump_line",
           "quat_angle", "RAW_ZENOH_PREFIX"]
