"""The replayer: a recording back onto the buses, or through the navigator core as a regression check.

Check (:func:`check`): the inputs the navigator service accepted are rebuilt
from the recording by the service's own rules: every recorded CAN frame is
decoded as the service decodes it and every decoded message goes through
:class:`services.input_gate.InputGate` (reordering, CRC, invalid, saturated,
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

import binascii
import dataclasses
import itertools
import json
import math
import re
import threading
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hil import kernel as kn
from hil.earth import geodetic_to_ecef
from hil.flight import initial_state as flight_initial_state
from hil.navigator import InitialState, Navigator, Solutions
from hil.scenario import Scenario, dumps, parse
from protocols import imu_can, imu_can_auth, mcap_schemas as ms, zenoh_messages as zm
from protocols.errors import ProtocolError
from services.defaults import TOL_ATTITUDE_RAD as DEFAULT_TOL_ATTITUDE_RAD
from services.defaults import TOL_POSITION_M as DEFAULT_TOL_POSITION_M
from services.defaults import TOL_VELOCITY_MPS as DEFAULT_TOL_VELOCITY_MPS
from services.gate_io import CanImuDecoder, Collector
from services.input_gate import InputGate
from services.recording import (RAW_ZENOH_PREFIX, TOPIC_NAV_ERROR, TOPIC_NAV_LOCATION, Recording, copy_records,
                                json_field, qhil_metadata, read)

MALFORMED = "recording.malformed"
"""Counter of input records that do not parse (an edited or damaged recording): skipped, not fatal."""


# ---------------------------------------------------------------------------
# What the recording says about the run.

@dataclass(frozen=True)
class RunInfo:
    """The run a recording came from: scenario, solution rate (Hz), flight duration (s or None),
    the emulators the navigator expected, the vehicle id."""
    scenario: Scenario
    rate_hz: float
    duration_s: float | None
    expect: tuple[str, ...]
    vehicle: str


def run_info(rec: Recording) -> RunInfo:
    meta = qhil_metadata(rec)
    if "scenario" not in rec.metadata or "toml" not in rec.metadata["scenario"]:
        raise ValueError(f"{rec.path}: no scenario metadata; cannot rebuild the navigator")
    scn = parse(tomllib.loads(rec.metadata["scenario"]["toml"]), f"{rec.path} [scenario metadata]")
    from services.common import EMULATORS
    return RunInfo(scn, float(meta.get("rate_hz", "10.0")), json_field(meta, "duration_s"),
                   tuple(json_field(meta, "expect", list(EMULATORS))), meta.get("vehicle", "qhil1"))


# ---------------------------------------------------------------------------
# The navigator's inputs, rebuilt.

@dataclass
class NavInputs:
    """What the navigator core gets: IMU end times (int64 ns) and increments (n, 6: rad x3, m/s x3),
    accepted and bridged, in the core's order; cold-atom window rows keyed (t0, t1) as
    :func:`hil.navigator.set_window_row` builds them; altimeter fixes (ns, m); the gate's counters by
    stream and reason; the accepted IMU samples alone (ns, (n, 6)); the bridged gaps (ns before,
    ns after, rows)."""
    imu_t: np.ndarray
    imu: np.ndarray
    windows: dict
    alt_t: np.ndarray
    alt_h: np.ndarray
    counters: dict = field(default_factory=dict)
    accepted_t: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    accepted: np.ndarray = field(default_factory=lambda: np.zeros((0, 6)))
    gaps: list = field(default_factory=list)


_CAN_FAST = re.compile(rb'^\{"timestamp":\{"sec":\d+,"nsec":\d+\},"arbitration_id":(\d+),"is_fd":(?:true|false),'
                       rb'"is_extended":(?:true|false),"dlc":\d+,"data":"([A-Za-z0-9+/=]*)","channel":"[^"\\\n]*"'
                       rb'(?:,"bitrate_switch":true)?\}$', re.MULTILINE)
"""A qhil.CanFrame document of a data frame exactly as the recorder writes it (no error/remote flag), one
per line: the two fields replay needs, found in all the documents at once (``findall`` over the documents
joined by newlines, which JSON text never holds); anything else goes through ``json.loads``."""
_LSB = np.array(imu_can.LSB_AXES)
_B64 = np.full(256, 255, np.uint8)
_B64[np.frombuffer(b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/", np.uint8)] = np.arange(64)
_FD_B64 = 4 * -(-imu_can.FD_LENGTH // 3)  # 88 characters, the last two "=" padding


def _fd_payloads(texts: list[bytes]) -> tuple[np.ndarray, np.ndarray]:
    """Base64 of many 64-byte FD payloads decoded at once: ((n, 64) uint8, ok (n,) bool).  A text that is
    not 86 base64 characters and "==" is not ok (its row is zeros): it goes through ``binascii`` alone.

    Each text's first 84 characters (63 bytes, no padding) are decoded together in one strict
    ``binascii`` call; the 64th byte comes from characters 85 and 86 by table."""
    n, full = len(texts), imu_can.FD_LENGTH // 3 * 4
    out = np.zeros((n, imu_can.FD_LENGTH), np.uint8)
    ok = np.fromiter(map(len, texts), np.int64, n) == _FD_B64
    if not ok.any():
        return out, ok
    chars = np.frombuffer(b"".join(itertools.compress(texts, ok.tolist())), np.uint8).reshape(-1, _FD_B64)
    tail = _B64[chars[:, full:full + 2]]
    good = (tail != 255).all(axis=1) & (chars[:, full + 2:] == ord("=")).all(axis=1)
    head = chars[:, :full]
    try:
        decoded = binascii.a2b_base64(head.tobytes(), strict_mode=True)
    except binascii.Error:  # a character outside the alphabet (or "=") somewhere: find the rows
        good &= (_B64[head] != 255).all(axis=1)
        head = head[good]
        decoded = binascii.a2b_base64(head.tobytes(), strict_mode=True)
    rows = out[np.flatnonzero(ok)]
    rows_head = np.frombuffer(decoded, np.uint8).reshape(-1, full // 4 * 3)
    if len(rows_head) == len(rows):
        rows[:, :-1] = rows_head
    else:
        rows[good, :-1] = rows_head
    rows[:, -1] = (tail[:, 0].astype(np.uint16) << 2 | tail[:, 1] >> 4).astype(np.uint8)
    rows[~good] = 0
    out[np.flatnonzero(ok)] = rows
    ok[np.flatnonzero(ok)] = good
    return out, ok


def _imu_samples(rec: Recording, decoder: CanImuDecoder):
    """Every IMU sample the recorded CAN frames carry, in bus order: t_ns, seq, status, increments
    (n, 6); frames that fail to decode are counted by reason through ``decoder`` and skipped.

    FD frames in the recorder's own form are decoded in one vectorised pass (base64 by table,
    :func:`protocols.imu_can.decode_fd_batch`: the fast path of
    :meth:`services.gate_io.CanImuDecoder.frame`, which every other frame goes through)."""
    fd_id, classic, reject = decoder.fd_id, decoder.classic_ids, decoder.gate.reject
    can_ids = {c.id for c in rec.channels.values() if c.schema == "qhil.CanFrame"}
    docs = [m[3] for m in rec.in_file_order(can_ids)]
    blob = b"\n".join(docs)
    found = _CAN_FAST.findall(blob) if docs else []
    if len(found) == len(docs) and blob.count(b"\n") == len(docs) - 1:  # all in the recorder's form (usual)
        arb = np.array([a for a, _ in found]).astype(np.int64) if found else np.zeros(0, np.int64)
        texts = [t for _, t in found]
    else:
        arb, texts = _parse_each(docs, decoder)
    is_fd = arb == fd_id
    fd_idx = np.flatnonzero(is_fd)
    payloads, ok = _fd_payloads([texts[i] for i in fd_idx.tolist()])
    fd_order, more_order, more = [fd_idx[ok]], [], []
    cl = []
    for i in np.sort(np.concatenate([fd_idx[~ok], np.flatnonzero(~is_fd)])).tolist():  # the rest, in bus order
        a = int(arb[i])
        if a < 0:  # an error frame or a document that did not parse: counted in _parse_each
            continue
        try:
            payload = binascii.a2b_base64(texts[i])
        except (binascii.Error, TypeError, ValueError):
            decoder.gate.counters.add(MALFORMED)
            continue
        if a == fd_id and len(payload) == imu_can.FD_LENGTH:  # not in the table's form, but a frame
            more_order.append(i)
            more.append(payload)
            continue
        # the classic authenticator frame too: without the key the decoder says it saw one (auth_unverified)
        smp = decoder.frame(a, payload) if (a == fd_id or a in classic or a == decoder.auth_id) else None
        if smp is not None:
            cl.append((i, smp.t_ns, smp.seq, smp.status, *smp.dtheta, *smp.dv))
    fd_order = np.concatenate(fd_order + [np.array(more_order, np.int64)])
    blob = payloads[ok].tobytes() + b"".join(more)
    fd_seq, fd_status, fd_t, fd_counts, crc_ok = imu_can.decode_fd_batch(blob)
    for _ in range(int((~crc_ok).sum())):
        reject("imu", "crc", "FD frame CRC-32 mismatch")
    # frames of the authenticated profile (AuthProfile byte != 0), decoded without the key: accepted
    # unverified and said so, as the live navigator without the key does (CanImuDecoder.frame)
    profile = np.frombuffer(blob, np.uint8)[imu_can_auth.FD_PROFILE_AT::imu_can.FD_LENGTH]
    signed = np.flatnonzero(crc_ok & (profile != 0))
    if len(signed):
        first = int(signed[0])
        decoder.gate.auth_unverified(f"FD frame seq={int(fd_seq[first])} has AuthProfile {int(profile[first])}",
                                     len(signed))
    c = np.array(cl, float).reshape(-1, 10)
    idx = np.concatenate([fd_order[crc_ok], c[:, 0].astype(np.int64)])
    t = np.concatenate([fd_t[crc_ok], np.array([x[1] for x in cl], np.int64)])
    seq = np.concatenate([fd_seq[crc_ok], c[:, 2].astype(np.int64)])
    status = np.concatenate([fd_status[crc_ok], c[:, 3].astype(np.int64)])
    inc = np.concatenate([fd_counts[crc_ok] * _LSB, c[:, 4:]])
    o = np.argsort(idx, kind="stable")
    return t[o], seq[o], status[o], inc[o]


def _parse_each(docs: list[bytes], decoder: CanImuDecoder) -> tuple[np.ndarray, list]:
    """(arbitration ids, base64 texts) document by document, when some are not in the recorder's form.
    An error frame is handed to ``decoder`` (counted as the service counts it) and a document that does
    not parse is counted (``recording.malformed``); both get id -1 and are skipped."""
    fast, loads = _CAN_FAST.fullmatch, json.loads
    arb, texts = [], []
    for data in docs:
        m = fast(data)
        if m is not None:
            a, text = int(m.group(1)), m.group(2)
        else:
            try:
                d = loads(data)
                a = int(d["arbitration_id"])
                if d.get("is_error_frame"):
                    decoder.frame(a, b"", True)
                    a, text = -1, b""
                else:
                    text = d["data"]
            except (ValueError, KeyError, TypeError, AttributeError):
                decoder.gate.counters.add(MALFORMED)
                a, text = -1, b""
        arb.append(a)
        texts.append(text)
    return np.array(arb, np.int64), texts


def _imu_samples_keyed(rec: Recording, decoder: CanImuDecoder) -> list:
    """Every IMU sample the recorded CAN frames carry, in bus order, each frame through
    :meth:`services.gate_io.CanImuDecoder.frame` with the key, as the live service's CAN reader hands
    them to the gate: :class:`services.gate_io.AuthenticatedSample` with its MAC verdict and the digest
    of its frame (a classic sample once its authenticator frame, or the next frame 0, has come).  As in
    the live service, a classic sample still waiting for its authenticator at the end is not released."""
    can_ids = {c.id for c in rec.channels.values() if c.schema == "qhil.CanFrame"}
    arb, texts = _parse_each([m[3] for m in rec.in_file_order(can_ids)], decoder)
    frame, out = decoder.frame, []
    for a, text in zip(arb.tolist(), texts):
        if a < 0:  # an error frame or a document that did not parse: counted in _parse_each
            continue
        try:
            payload = binascii.a2b_base64(text)
        except (binascii.Error, TypeError, ValueError):
            decoder.gate.counters.add(MALFORMED)
            continue
        s = frame(a, payload)
        if s is not None:
            out.append(s)
    return out


def decode_inputs(rec: Recording, info: RunInfo, base_id: int = imu_can.DEFAULT_BASE_ID, fast: bool = True,
                  can_auth_key: bytes | None = None) -> NavInputs:
    """The inputs the navigator service accepted, from the recorded CAN frames and Zenoh samples.

    Every decoded message goes through :class:`services.input_gate.InputGate`, the service's own
    rules, into a :class:`services.input_gate.Collector`: IMU samples in bus order, then the
    cold-atom windows and the altimeter fixes in recorded order.  The streams do not interact
    in the gate except through the sink's time, which a batch run holds at the start, so the
    order across streams cannot change what is accepted.  (What depends on the live timing,
    windows that arrived behind the solution, is reported by :func:`_live_notes`.)  ``fast``: the IMU
    samples through :meth:`services.input_gate.InputGate.imu_batch`, else one by one (the same result).

    ``can_auth_key`` (16 bytes, the run's ``--can-auth-key``; ``protocols/IMU_CAN_ICD.md`` section 6): the
    gate of a navigator given the key, every frame's MAC checked by the service's decoder
    (:func:`_imu_samples_keyed`, one frame at a time: ``fast`` does not apply), so the accepted samples and
    the counters by reason (``imu.rejected.mac``, ``.unauthenticated``, ``.stale``, ``imu.auth.collisions``)
    are the keyed live run's.  Without it, authenticated frames are decoded unverified and counted
    ``imu.auth.unverified`` (said once), as by a live navigator without the key.
    """
    cfg = info.scenario.navigator_config(output_rate_hz=info.rate_hz)
    use_cold_atom = cfg.calibration != "none" and "cold-atom-emulator" in info.expect
    initial = initial_state(info)
    sink = Collector(initial.t_ns)
    gate = InputGate(sink, round(1e9 / cfg.imu_rate_hz), use_cold_atom,
                     {"gyro": info.scenario.cold_atom.gyro_noise, "accel": info.scenario.cold_atom.accel_noise},
                     keep_log=True, authenticated=can_auth_key is not None)
    if can_auth_key is not None:
        for s in _imu_samples_keyed(rec, CanImuDecoder(gate, base_id, imu_can_auth.CanAuthKey(can_auth_key))):
            gate.sample(s)
    else:
        t, seq, status, inc = _imu_samples(rec, CanImuDecoder(gate, base_id))
        if fast:
            gate.imu_batch(seq, t, status, inc)
        else:
            for k, tk, sk, row in zip(seq.tolist(), t.tolist(), status.tolist(), inc.tolist()):
                gate.imu(k, tk, sk, tuple(row))
    gate.flush()
    for schema, take in (("qhil.ColdAtomMeasurement", gate.cold_atom), ("qhil.AltimeterSample", gate.altimeter)):
        for _, _, _, data in rec.of_schema(schema):
            try:
                msg = ms.from_mcap_json(schema, data)
            except (ValueError, KeyError, TypeError, ProtocolError):
                gate.counters.add(MALFORMED)
                continue
            take(msg)
    alts = sorted(sink.alt)  # the core integrates fixes in time order
    acc_t, acc = gate.accepted_imu()
    counters = gate.counters.stream_counters()
    n_bad = gate.counters.snapshot().get(MALFORMED, 0)
    if n_bad:
        counters[MALFORMED] = n_bad
    return NavInputs(sink.imu_t, sink.imu, sink.windows, np.array([a[0] for a in alts], np.int64),
                     np.array([a[1] for a in alts], float), counters, acc_t, acc,
                     list(gate.gap_log))


def initial_state(info: RunInfo) -> InitialState:
    """The navigator service's initial condition: the truth at t = 0 (:func:`hil.flight.initial_state`)."""
    return flight_initial_state(info.scenario.route, info.duration_s or info.scenario.duration_s)


def navigate(inputs: NavInputs, info: RunInfo, **config_changes) -> Solutions:
    """Run the navigator core over the inputs at full speed (one batch)."""
    cfg = info.scenario.navigator_config(**{"output_rate_hz": info.rate_hz, **config_changes})
    nav = Navigator(cfg, initial_state(info))
    return nav.run(inputs.imu_t, inputs.imu, inputs.windows if cfg.calibration != "none" else None,
                   inputs.alt_t, inputs.alt_h)


# ---------------------------------------------------------------------------
# Comparison.

def recorded_solutions(rec: Recording, info: RunInfo) -> list[zm.NavSolution]:
    """The recorded NavSolution stream of the run's vehicle, in time order."""
    key = zm.key_nav_solution(info.vehicle)
    sols = [ms.from_mcap_json("qhil.NavSolution", d) for _, _, d in rec.of_topic(key)]
    return sorted(sols, key=lambda s: s.t_ns)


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


def compare(recorded: list[zm.NavSolution], replayed: Solutions,
            tolerances=(DEFAULT_TOL_POSITION_M, DEFAULT_TOL_VELOCITY_MPS, DEFAULT_TOL_ATTITUDE_RAD),
            inputs: dict | None = None, notes: list[str] | None = None) -> CheckResult:
    """Compare at common epochs (ns)."""
    notes = list(notes or [])
    t_rec = np.array([s.t_ns for s in recorded], np.int64)
    common, i_rec, i_rep = np.intersect1d(t_rec, replayed.t_ns, return_indices=True)
    if len(common) != len(t_rec) or len(common) != len(replayed.t_ns):
        notes.append(f"epochs differ: {len(t_rec) - len(common)} recorded only, "
                     f"{len(replayed.t_ns) - len(common)} replayed only")
    if not len(common):
        return CheckResult(len(t_rec), len(replayed.t_ns), 0, math.inf, math.inf, math.inf, math.nan,
                           tuple(tolerances), inputs or {}, notes, replayed)
    rec = [recorded[i] for i in i_rec]
    rows = replayed.rows[i_rep]
    p1 = geodetic_to_ecef(np.array([s.lat_rad for s in rec]), np.array([s.lon_rad for s in rec]),
                          np.array([s.alt_m for s in rec]))
    p2 = geodetic_to_ecef(rows[:, kn.O_LAT], rows[:, kn.O_LON], rows[:, kn.O_H])
    dp = np.linalg.norm(p1 - p2, axis=1)
    dv = np.linalg.norm(np.array([s.vel_ned for s in rec]) - rows[:, kn.O_VEL:kn.O_VEL + 3], axis=1)
    da = quat_angle(np.array([s.quat_nb for s in rec]), rows[:, kn.O_QUAT:kn.O_QUAT + 4])
    tp, tv, ta = tolerances
    tiny = np.finfo(float).tiny  # a zero tolerance (an exact check) still ranks the epochs
    with np.errstate(over="ignore"):
        worst = int(np.argmax(np.maximum.reduce([dp / max(tp, tiny), dv / max(tv, tiny), da / max(ta, tiny)])))
    return CheckResult(len(t_rec), len(replayed.t_ns), len(common), float(dp.max()), float(dv.max()),
                       float(da.max()), float(common[worst]) * 1e-9, tuple(tolerances), inputs or {}, notes, replayed)


AUTH_COUNTERS = ("imu.rejected.unauthenticated", "imu.rejected.mac", "imu.rejected.stale", "imu.auth.collisions",
                 "imu.auth.unverified")
"""The counters of the authenticated IMU profile (protocols/IMU_CAN_ICD.md section 6; services/input_gate.py)."""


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


def check(path: str | Path, tolerances=(DEFAULT_TOL_POSITION_M, DEFAULT_TOL_VELOCITY_MPS, DEFAULT_TOL_ATTITUDE_RAD),
          rec: Recording | None = None, can_auth_key: bytes | None = None, **config_changes) -> CheckResult:
    """Replay a recording's inputs through the current navigator core and compare with its recorded output.

    ``can_auth_key``: the run's 16-byte authenticated-profile key (``--can-auth-key``), to verify the recorded
    IMU frames as the live navigator given it did (:func:`decode_inputs`).  ``config_changes`` override
    :class:`hil.navigator.NavigatorConfig` fields (e.g. ``gyro_bias_walk``).
    """
    rec = rec or read(path)
    info = run_info(rec)
    inputs = decode_inputs(rec, info, can_auth_key=can_auth_key)
    replayed = navigate(inputs, info, **config_changes)
    return compare(recorded_solutions(rec, info), replayed, tolerances, inputs.counters,
                   _live_notes(rec, info, inputs, can_auth_key is not None))


def bless(path: str | Path, out: str | Path | None = None, result: CheckResult | None = None,
          can_auth_key: bytes | None = None, **config_changes) -> CheckResult:
    """Rewrite a recording's solutions with the current core's output (after an intended change).

    The recorded NavSolution stream and its ``/nav/location`` fixes get the
    replayed position, velocity, attitude and bias estimates (accuracy and
    flags kept), and ``/nav/error`` the error of the new solutions against the recorded truth; with ``config_changes`` the scenario metadata gets them too,
    so the next check uses them.  A ``blessed`` metadata record says when, by
    which version and by how much the solutions moved.  ``out`` defaults to
    rewriting ``path`` in place.  ``can_auth_key``: as for :func:`check`.
    """
    rec = read(path)
    info = run_info(rec)
    if result is None:
        result = check(path, rec=rec, can_auth_key=can_auth_key, **config_changes)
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
    from services.derived import NavErrorTracker
    tracker, errors = NavErrorTracker(), {}  # the error against truth, again from the new solutions
    truth_key = zm.key_truth(info.vehicle)

    def transform(topic, schema, log_ns, pub_ns, data):
        if topic == key and schema == "qhil.NavSolution":
            s = new_solution(data)
            last_solution[:] = [s]
            errors.update(tracker.solution(s))
            return ms.to_mcap_json(s)
        if topic == truth_key and schema == "qhil.TruthSample":
            errors.update(tracker.truth(ms.from_mcap_json(schema, data)))
            return data
        if topic == TOPIC_NAV_ERROR and schema == "qhil.NavError":
            return errors.pop(json.loads(data)["t_ns"], data)
        if topic == TOPIC_NAV_LOCATION:
            t = json.loads(data)["timestamp"]
            t_ns = t["sec"] * 1_000_000_000 + t["nsec"]
            if last_solution and last_solution[0].t_ns == t_ns:
                return ms.to_location_fix(last_solution[0], json.loads(data).get("frame_id", "nav"))
        return data

    meta_changes = {}
    if config_changes:
        scn = dataclasses.replace(info.scenario, navigator=dataclasses.replace(info.scenario.navigator, **config_changes))
        meta_changes["scenario"] = {"name": scn.name, "toml": dumps(scn)}
    from services.recorder import qhil_version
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
"""Channels the recorder derives from the buses' messages (:mod:`services.recorder`): not replayed."""


def replay_to_buses(rec: Recording, speed: float = 1.0, bus=None, session=None, mav=None,
                    inputs_only: bool = False, as_emulators: bool = False,
                    stop: threading.Event | None = None) -> ReplayStats:
    """Put a recording back on the buses, paced by source time at ``speed`` (see the module docstring).

    Messages for a bus that is not given are skipped.  ``inputs_only``: only
    the sensors' streams (CAN, cold-atom, altimeter, truth), not the
    navigator's outputs or clock messages.
    """
    from contextlib import ExitStack

    import can
    from services.common import EmulatorStartup, Pacer, send_with_retry
    stop = stop or threading.Event()
    info = run_info(rec)
    stats = ReplayStats()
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
    ``--log-time scenario`` one: :attr:`services.recording.Recording.receipt_at`).  ``relative``: from 0 at the earliest exported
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


def export_mavlink(rec: Recording, out: str | Path, clock: str = "log", topic: str | None = None) -> tuple[int, int]:
    """Write a recording's MAVLink packets (every ``qhil.MavlinkPacket`` channel, or ``topic``) as a tlog:
    per packet an 8-byte big-endian timestamp in microseconds, then the packet's bytes exactly as recorded,
    in recorded order (what MAVProxy's ``--logfile`` writes; mavlogdump and MAVExplorer read it).
    ``clock`` "log": the wall-clock receipt time (which the tlog readers show as dates; the MCAP log time of a
    ``--log-time receipt`` recording, the publish time of a ``--log-time scenario`` one); "source": scenario time.  Returns (packets written, how many of them do not
    parse as MAVLink 2 common: written all the same, as on the link).  A record whose JSON does not fit
    its schema is skipped and counted in the second number too."""
    import struct
    from pymavlink.dialects.v20 import common as mavlink
    if clock not in ("source", "log"):
        raise ValueError(f"--clock must be source or log, not {clock!r}")
    n = bad = 0
    pack = struct.Struct(">Q").pack
    with open(out, "wb") as f:
        at = rec.source_at if clock == "source" else rec.receipt_at
        for ch, *times, data in rec.of_schema("qhil.MavlinkPacket"):
            if topic is not None and ch.topic != topic:
                continue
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
            f.write(pack(max(times[at - 1], 0) // 1000) + raw)
            n += 1
    return n, bad


__all__ = ["RunInfo", "run_info", "NavInputs", "decode_inputs", "navigate", "recorded_solutions", "compare",
           "CheckResult", "check", "bless", "replay_to_buses", "export_can", "export_mavlink", "candump_line",
           "quat_angle", "RAW_ZENOH_PREFIX"]
