"""What the navigator service accepted, rebuilt from a recording: the inputs of a replay check.

Every recorded CAN frame is decoded as the service decodes it (:class:`services.navigator.gate_io.CanImuDecoder`;
FD frames in the recorder's own form in one vectorised pass, its fast path) and every decoded message
goes through :class:`services.navigator.input_gate.InputGate`, the service's own rules (reordering, CRC, invalid,
saturated, duplicate, out-of-order and stuck samples rejected, gaps bridged, cold-atom repeats and
misreported sigma rejected), with the same counters by reason.  A recording made on an authenticated
IMU bus (``protocols/IMU_CAN_ICD.md`` section 6) is verified with the run's key when it is given, as by
the keyed live navigator; without it, its frames are accepted unverified and said so.  What the
recording's metadata says about the run (scenario, rate, expected emulators) is :func:`run_info`.
:mod:`services.recording.replayer` navigates these inputs and compares the result with the recorded solutions.
"""
from __future__ import annotations

import binascii
import json
import tomllib
from dataclasses import dataclass, field

import numpy as np

from hil.flight import initial_state as flight_initial_state
from hil.navigator import InitialState
from hil.scenario import Scenario, parse
from protocols import imu_can, imu_can_auth, mcap_schemas as ms
from protocols.errors import ProtocolError
from services.recording import can_scan
from services.navigator.gate_io import OTHER_CAN_PREFIX, OTHER_ZENOH_PREFIX, CanImuDecoder, Collector, count_other_frames
from services.navigator.input_gate import InputGate
from services.recording.store import Recording, json_field, qhil_metadata

MALFORMED = "recording.malformed"
"""Counter of input records that do not parse (an edited or damaged recording): skipped, not fatal."""


# ---------------------------------------------------------------------------
# What the recording says about the run.

@dataclass(frozen=True)
class RunInfo:
    """The run a recording came from: scenario, solution rate (Hz), flight duration (s or None),
    the emulators the navigator expected, the vehicle id, its IMU's CAN base identifier, and the vehicle
    ids of every vehicle the recording holds (a fleet's: :mod:`services.emulators.fleet`)."""
    scenario: Scenario
    rate_hz: float
    duration_s: float | None
    expect: tuple[str, ...]
    vehicle: str
    base_id: int = imu_can.DEFAULT_BASE_ID
    fleet: tuple[str, ...] = ()


def run_info(rec: Recording, vehicle: str | None = None) -> RunInfo:
    """The run of ``vehicle`` (a fleet's recording; None: its first vehicle, the only one of most).

    Raises:
        ValueError: no scenario metadata, or no such vehicle (the message lists the recording's)."""
    from services.emulators.fleet import member_of, members_of
    meta = qhil_metadata(rec)
    if "scenario" not in rec.metadata or "toml" not in rec.metadata["scenario"]:
        raise ValueError(f"{rec.path}: no scenario metadata; cannot rebuild the navigator")
    scn = parse(tomllib.loads(rec.metadata["scenario"]["toml"]), f"{rec.path} [scenario metadata]")
    from services.bus.common import EMULATORS
    member = member_of(meta, vehicle)
    return RunInfo(scn, float(meta.get("rate_hz", "10.0")), json_field(meta, "duration_s"),
                   tuple(json_field(meta, "expect", list(EMULATORS))), member.vehicle, member.base_id,
                   tuple(m.vehicle for m in members_of(meta)))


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


_LSB = np.array(imu_can.LSB_AXES)

_FD_B64 = 4 * -(-imu_can.FD_LENGTH // 3)  # 88 characters, the last two "=" padding


class _CanDocuments:
    """The recorded CAN frames in bus order: :attr:`arb` (arbitration ids, int64) and where each frame's
    base64 text is (:meth:`text`).  Documents in the recorder's own form are read in one compiled pass
    (:func:`services.recording.can_scan.fields`; their texts are slices of the recording's blob); any other goes
    through ``json.loads``.  An error frame is handed to ``decoder`` (counted as the service counts it)
    and a document that does not parse is counted (``recording.malformed``); both get id -1."""

    def __init__(self, rec: Recording, decoder: CanImuDecoder):
        can_ids = {c.id for c in rec.channels.values() if c.schema == "qhil.CanFrame"}
        _, starts, ends = rec.data_of(can_ids)
        self.blob = rec.blob
        self.arb, self.at, length = can_scan.fields(np.frombuffer(rec.blob, np.uint8), starts, ends)
        self.end = self.at + length
        self.parsed: dict[int, str] = {}
        for i in np.flatnonzero(self.arb < 0).tolist():
            self.arb[i] = self._parse(i, rec.blob[int(starts[i]):int(ends[i])], decoder)

    def _parse(self, i: int, doc: bytes, decoder: CanImuDecoder) -> int:
        try:
            d = json.loads(doc)
            a = int(d["arbitration_id"])
            if not -2**63 <= a < 2**63:
                raise ValueError(f"arbitration id {a} out of range")
            if d.get("is_error_frame"):
                decoder.frame(a, b"", True)
                return -1
            self.parsed[i] = d["data"]
            return a
        except (ValueError, KeyError, TypeError, AttributeError):
            decoder.gate.counters.add(MALFORMED)
            return -1

    def text(self, i: int):
        """Frame ``i``'s base64 text (bytes, or the str ``json.loads`` gave)."""
        if i in self.parsed:
            return self.parsed[i]
        return self.blob[int(self.at[i]):int(self.end[i])]

    def payload(self, i: int, decoder: CanImuDecoder) -> bytes | None:
        """Frame ``i``'s payload bytes; None for an error frame or a document that did not parse (counted
        when read), and for a text that is not base64 (counted ``recording.malformed`` now)."""
        if self.arb[i] < 0:
            return None
        try:
            return binascii.a2b_base64(self.text(i))
        except (binascii.Error, TypeError, ValueError):
            decoder.gate.counters.add(MALFORMED)
            return None


def _own_frames(arb: np.ndarray, decoder: CanImuDecoder) -> np.ndarray:
    """Which recorded frames are this IMU's (bool, in bus order); the rest, another vehicle's IMU or other
    traffic on a shared bus, are counted apart from rejections (``other.can.*``) as the live navigator counts
    them.  Frames of id -1 (an error frame, a document that did not parse) were counted when read."""
    own = np.isin(arb, np.fromiter(decoder.own_ids, np.int64))
    count_other_frames(decoder.gate.counters, arb[(arb >= 0) & ~own])
    return own


def _imu_samples(rec: Recording, decoder: CanImuDecoder):
    """Every IMU sample the recorded CAN frames carry, in bus order: t_ns, seq, status, increments
    (n, 6); frames that fail to decode are counted by reason through ``decoder`` and skipped.

    FD frames in the recorder's own form are decoded in compiled passes (base64 and CRC-32,
    :mod:`services.recording.can_scan`, then :func:`protocols.imu_can.decode_fd_batch`): the fast path of
    :meth:`services.navigator.gate_io.CanImuDecoder.frame`, which every other frame goes through."""
    fd_id, classic, reject = decoder.fd_id, decoder.classic_ids, decoder.gate.reject
    docs = _CanDocuments(rec, decoder)
    arb = docs.arb
    own = _own_frames(arb, decoder)
    fd = (arb == fd_id) & (docs.end - docs.at == _FD_B64)  # a document json.loads read has no span (0, 0)
    fd_idx = np.flatnonzero(fd)
    payloads, ok = can_scan.fd_payloads(np.frombuffer(rec.blob, np.uint8), docs.at[fd_idx], imu_can.FD_LENGTH)
    rest = own.copy()  # another IMU's frames were counted apart (_own_frames)
    rest[fd_idx[ok]] = False
    more_order, more, cl = [], [], []
    for i in np.flatnonzero(rest).tolist():  # the rest, in bus order
        a, payload = int(arb[i]), docs.payload(i, decoder)
        if payload is None:
            continue
        if a == fd_id and len(payload) == imu_can.FD_LENGTH:  # not in the table's form, but a frame
            more_order.append(i)
            more.append(payload)
            continue
        # the classic authenticator frame too: without the key the decoder says it saw one (auth_unverified)
        smp = decoder.frame(a, payload) if (a == fd_id or a in classic or a == decoder.auth_id) else None
        if smp is not None:
            cl.append((i, smp.t_ns, smp.seq, smp.status, *smp.dtheta, *smp.dv))
    fd_order = np.concatenate([fd_idx[ok], np.array(more_order, np.int64)])
    blob = payloads[ok].tobytes() + b"".join(more)
    fd_seq, fd_status, fd_t, fd_counts, crc_ok = imu_can.decode_fd_batch(blob, can_scan.crc32_rows)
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


def _imu_samples_keyed(rec: Recording, decoder: CanImuDecoder) -> list:
    """Every IMU sample the recorded CAN frames carry, in bus order, each frame through
    :meth:`services.navigator.gate_io.CanImuDecoder.frame` with the key, as the live service's CAN reader hands
    them to the gate: :class:`services.navigator.gate_io.AuthenticatedSample` with its MAC verdict and the digest
    of its frame (a classic sample once its authenticator frame, or the next frame 0, has come).  As in
    the live service, a classic sample still waiting for its authenticator at the end is not released."""
    docs = _CanDocuments(rec, decoder)
    frame, out = decoder.frame, []
    own = _own_frames(docs.arb, decoder)
    for i in np.flatnonzero(own).tolist():
        a, payload = int(docs.arb[i]), docs.payload(i, decoder)
        if payload is None:
            continue
        s = frame(a, payload)
        if s is not None:
            out.append(s)
    return out


def decode_inputs(rec: Recording, info: RunInfo, base_id: int | None = None, fast: bool = True,
                  can_auth_key: bytes | None = None) -> NavInputs:
    """The inputs the navigator service accepted, from the recorded CAN frames and Zenoh samples.

    Every decoded message goes through :class:`services.navigator.input_gate.InputGate`, the service's own
    rules, into a :class:`services.navigator.input_gate.Collector`: IMU samples in bus order, then the
    cold-atom windows and the altimeter fixes in recorded order.  The streams do not interact
    in the gate except through the sink's time, which a batch run holds at the start, so the
    order across streams cannot change what is accepted.  (What depends on the live timing,
    windows that arrived behind the solution, is reported by :func:`_live_notes`.)  ``fast``: the IMU
    samples through :meth:`services.navigator.input_gate.InputGate.imu_batch`, else one by one (the same result).

    ``base_id``: the IMU's CAN base identifier (default the run's, ``info.base_id``).  In a fleet's
    recording only ``info.vehicle``'s frames and samples are its inputs; the other vehicles' are counted
    apart from rejections, ``other.can.<base>`` and ``other.zenoh.<vehicle>``, as by the live navigator.

    ``can_auth_key`` (16 bytes, the run's ``--can-auth-key``; ``protocols/IMU_CAN_ICD.md`` section 6): the
    gate of a navigator given the key, every frame's MAC checked by the service's decoder
    (:func:`_imu_samples_keyed`, one frame at a time: ``fast`` does not apply), so the accepted samples and
    the counters by reason (``imu.rejected.mac``, ``.unauthenticated``, ``.stale``, ``imu.auth.collisions``)
    are the keyed live run's.  Without it, authenticated frames are decoded unverified and counted
    ``imu.auth.unverified`` (said once), as by a live navigator without the key.
    """
    base_id = info.base_id if base_id is None else base_id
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
    own = f"qhil/{info.vehicle}/"
    for schema, take in (("qhil.ColdAtomMeasurement", gate.cold_atom), ("qhil.AltimeterSample", gate.altimeter)):
        for ch, _, _, data in rec.of_schema(schema):
            if not ch.topic.startswith(own):
                other = ch.topic.split("/", 2)[1] if ch.topic.startswith("qhil/") else ch.topic
                gate.counters.add(OTHER_ZENOH_PREFIX + other)
                continue
            try:
                msg = ms.from_mcap_json(schema, data)
            except (ValueError, KeyError, TypeError, ProtocolError):
                gate.counters.add(MALFORMED)
                continue
            take(msg)
    alts = sorted(sink.alt)  # the core integrates fixes in time order
    acc_t, acc = gate.accepted_imu()
    counters = gate.counters.stream_counters()
    for k, n in gate.counters.snapshot().items():
        if n and (k == MALFORMED or k.startswith((OTHER_CAN_PREFIX, OTHER_ZENOH_PREFIX))):
            counters[k] = n
    return NavInputs(sink.imu_t, sink.imu, sink.windows, np.array([a[0] for a in alts], np.int64),
                     np.array([a[1] for a in alts], float), counters, acc_t, acc,
                     list(gate.gap_log))


def initial_state(info: RunInfo) -> InitialState:
    """The navigator service's initial condition: the truth at t = 0 (:func:`hil.flight.initial_state`)."""
    return flight_initial_state(info.scenario.route, info.duration_s or info.scenario.duration_s)
