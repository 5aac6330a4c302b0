"""The three sensor emulators: the classical IMU on CAN, the cold-atom sensor and the altimeter on Zenoh.

Each flies the scenario with :class:`hil.flight.Flight` and draws its errors
from realisation 0 of the run's seed (:func:`hil.flight.realisation_rngs`),
so a bus run is the same flight and the same sensors as realisation 0 of a
Monte Carlo study with that seed.  Each is a thin paced loop: encode with
``protocols/``, send.

- IMU: 200 Hz ``ImuSample``s, quantised with remainder carry
  (:class:`protocols.imu_can_encoder.ImuEncoder`), as one CAN FD frame or six classic
  frames per sample; the sequence counter counts every sample.
- Cold-atom: one ``ColdAtomMeasurement`` per sensor (gyro, accel) per window,
  published at the window's end t1 (null outside the dynamic range).
- Altimeter: ``AltimeterSample`` at the scenario's rate; beside it the flight's truth
  (``TruthSample`` on ``qhil/<vehicle>/truth``, :data:`TRUTH_RATE_HZ`) for the live view and
  the recordings (``/truth/location``, the error against truth).  The navigator never
  subscribes to the truth key: it cannot reach the input gate.
"""
from __future__ import annotations

import logging
import threading

import numpy as np

from hil.flight import Flight, realisation_rngs
from protocols import imu_can, imu_can_auth, zenoh_messages as zm
from protocols.imu_can_encoder import ImuEncoder
from services.bus.common import EmulatorRun, RunOptions, send_with_retry, zenoh_encoding
from services.emulators.faults import FaultConfig, cold_atom_plan, flip_bits, imu_plan, imu_sensor_faults


log = logging.getLogger("qhil.emulators")

TRUTH_RATE_HZ = 2.0
"""Truth samples per second of scenario time (at every Nth altimeter epoch: N = altimeter rate / this,
at least 1); 0 publishes none."""
LINK_DOWN, LINK_UP = -1, -2
"""Timeline entries of :class:`ImuEmulator` that are not transmissions: the CAN link goes down, comes up."""


def _publisher(session, key: str, msg_type):
    import zenoh
    return session.declare_publisher(key, encoding=zenoh_encoding(msg_type),
                                     congestion_control=zenoh.CongestionControl.BLOCK,
                                     reliability=zenoh.Reliability.RELIABLE)


class ImuEmulator:
    """Streams the classical IMU's increments on a CAN bus (``framing`` "fd" or "classic"),
    optionally with deterministic faults (:class:`services.emulators.faults.FaultConfig`), drawn from the
    run's seed.  ``plan`` holds what was injected and
    ``plan.reference`` the samples a healthy sensor would have sent.  ``link``: the
    :class:`services.bus.connections.CanLink` that ``bus`` belongs to, which the bus-down fault
    takes down and brings up (without one that fault is only a gap in the transmissions)."""

    name = "imu-emulator"
    backlog = None
    """Lockstep runs (``--speed max``, embedded): a callable giving the navigator's input backlog."""

    def __init__(self, flight: Flight, options: RunOptions, bus, session, framing: str = "fd",
                 base_id: int = imu_can.DEFAULT_BASE_ID, faults: FaultConfig | None = None,
                 link=None, can_auth_key: bytes | None = None):
        if framing not in ("fd", "classic"):
            raise ValueError(f"--framing must be fd or classic, not {framing!r}")
        scn = flight.scenario
        self.flight, self.options, self.bus, self.session, self.framing = flight, options, bus, session, framing
        self.base_id = base_id
        self.ids = imu_can.ImuCanIds.from_base(base_id)
        # the authenticated profile (protocols/IMU_CAN_ICD.md section 6): every sample signed with this 16-byte key
        self.auth = None if can_auth_key is None else imu_can_auth.CanAuthKey(can_auth_key)
        imu = flight.measured_imu(scn.imu.grade, scn.imu.noise_convention, realisation_rngs(options.seed, 0))
        self.faults = faults or FaultConfig()
        self.t_ns = flight.imu_t
        dtheta, dv, _, _ = imu_sensor_faults(self.faults, self.t_ns, imu[:, :3], imu[:, 3:])
        self.encoder = ImuEncoder()
        dtheta_counts, dv_counts, sat = self.encoder.quantise_batch(dtheta, dv)
        status = int(imu_can.NOMINAL_STATUS) | sat.astype(np.int64)
        self.plan = imu_plan(self.faults, options.seed, self.t_ns, np.hstack([dtheta_counts, dv_counts]), status,
                             framing, imu_rate_hz=scn.imu.rate_hz)
        self.dtheta_counts, self.dv_counts = self.plan.counts[:, :3], self.plan.counts[:, 3:]
        self.status = self.plan.status
        self.send_errors = 0
        # The timeline: transmissions x >= 0 of the plan, and the bus-down fault's LINK_DOWN / LINK_UP
        # events (with a services.bus.connections.CanLink; without one the fault is only the send gap).
        tx_t = self.t_ns[self.plan.sample]
        self.link = link
        f = self.faults
        if link is not None and f.imu_bus_down_s > 0:
            link.check_can_cycle("imu_bus_down")
            ev_t = np.array([f.imu_bus_down_at_s * 1e9, (f.imu_bus_down_at_s + f.imu_bus_down_s) * 1e9]).astype(np.int64)
            # each event goes before the first transmission at or after its time (transmissions keep
            # their plan order, reordered ones included)
            at = np.searchsorted(np.maximum.accumulate(tx_t), ev_t, side="left")
            self._times = np.insert(tx_t, at, ev_t)
            self._items = np.insert(np.arange(len(tx_t)), at, [LINK_DOWN, LINK_UP])
        else:
            self._times, self._items = tx_t, np.arange(len(tx_t))
        self.link_errors: list[str] = []

    def _send(self, msg) -> None:
        if not send_with_retry(self.bus, msg):
            self.send_errors += 1

    def _link_event(self, item: int) -> None:
        """Take the CAN link down or bring it up (a failure is reported, never fatal: the run goes on)."""
        try:
            if item == LINK_DOWN:
                self.link.down()
            else:
                self.link.up()
                self.bus = self.link.bus
        except Exception as exc:
            self.link_errors.append(str(exc))
            log.warning("%s: CAN link %s failed: %s", self.name, "down" if item == LINK_DOWN else "up", exc)

    def send_range(self, i: int, j: int) -> None:
        """Timeline entries i..j-1: transmissions of the plan (one sample each: one FD frame or six
        classic frames) and the bus-down fault's link events."""
        import can
        plan = self.plan
        for x in self._items[i:j].tolist():
            if x < 0:
                self._link_event(x)
                continue
            k = int(plan.sample[x])
            flips = plan.flips[x]
            counts = imu_can.ImuCounts(k & 0xFFFF, int(self.t_ns[k]), tuple(int(v) for v in self.dtheta_counts[k]),
                                       tuple(int(v) for v in self.dv_counts[k]), int(self.status[k]))
            if self.framing == "fd":
                data = imu_can.encode_fd(counts)
                if self.auth is not None:
                    data = imu_can_auth.sign_fd(self.auth, self.ids.fd, data)
                self._send(can.Message(arbitration_id=self.ids.fd, data=flip_bits(data, flips) if flips else data,
                                       is_fd=True, bitrate_switch=True, is_extended_id=False))
            else:
                frames = imu_can.encode_classic_counts(counts, self.base_id)
                if self.auth is not None:
                    frames.append(imu_can_auth.classic_auth_frame(self.auth, self.base_id, frames))
                for n, (can_id, data) in enumerate(frames):
                    self._send(can.Message(arbitration_id=can_id,
                                           data=flip_bits(data, flips) if flips and n == 2 else data,
                                           is_extended_id=False))

    def run(self, stop: threading.Event) -> int:
        """Send the plan paced by each sample's time tag; returns the transmissions made."""
        runner = EmulatorRun(self.name, self.session, self.options, self.backlog)
        n = runner.run(self._times, self.send_range, stop)
        self.sent = int(np.count_nonzero(self._items[runner.skipped:runner.skipped + n] >= 0))
        return self.sent


class ColdAtomEmulator:
    """Publishes the cold-atom gyro and accelerometer windows on Zenoh at each window's end
    (or as :class:`services.emulators.faults.FaultConfig`'s cold-atom faults say: late, stale repeats,
    dropouts, a misreported sigma)."""

    name = "cold-atom-emulator"
    unit = "windows (a gyro and an accel message each)"
    backlog = None
    """Lockstep runs (``--speed max``, embedded): a callable giving the navigator's input backlog."""

    def __init__(self, flight: Flight, options: RunOptions, session, faults: FaultConfig | None = None):
        scn = flight.scenario
        cfg = scn.cold_atom
        rngs = realisation_rngs(options.seed, 0)
        misalignment = cfg.draw_misalignment(rngs["misalignment"])
        from hil.cold_atom import observe
        self.m = observe(cfg, flight.windows(cfg), misalignment, rngs["cold_atom_noise"])
        self.faults = faults or FaultConfig()
        self.plan = cold_atom_plan(self.faults, options.seed, self.m.t1)
        self.options, self.session = options, session
        keys = zm.VehicleKeys(options.vehicle)
        self.pub_gyro = _publisher(session, keys.cold_atom_gyro, zm.ColdAtomMeasurement)
        self.pub_accel = _publisher(session, keys.cold_atom_accel, zm.ColdAtomMeasurement)

    def send_range(self, i: int, j: int) -> None:
        m, f, plan = self.m, self.faults, self.plan
        for x in range(i, j):
            k = int(plan.window[x])
            for sensor, pub, vals, valid, sig, bad_sig in (
                    ("gyro", self.pub_gyro, m.gyro, m.gyro_valid, m.gyro_sigma, f.ca_sigma_gyro),
                    ("accel", self.pub_accel, m.accel, m.accel_valid, m.accel_sigma, f.ca_sigma_accel)):
                ok = bool(valid[k])
                if plan.sigma_faulted[k] and bad_sig >= 0:
                    sig = bad_sig
                nan3 = (float("nan"),) * 3
                msg = zm.ColdAtomMeasurement(sensor, 0, k & 0xFFFFFFFF, int(m.t0[k]), int(m.t1[k]),
                                             tuple(float(x) for x in vals[k]) if ok else nan3,
                                             (float(sig),) * 3 if ok else nan3, ok)
                pub.put(zm.encode(msg))

    def run(self, stop: threading.Event) -> int:
        return EmulatorRun(self.name, self.session, self.options, self.backlog).run(self.plan.send_t_ns, self.send_range, stop)

    def close(self):
        self.pub_gyro.undeclare()
        self.pub_accel.undeclare()


class AltimeterEmulator:
    """Publishes altimeter heights on Zenoh at the scenario's altimeter rate, and the flight's truth at
    ``truth_rate_hz`` (:data:`TRUTH_RATE_HZ`; 0: none) on ``qhil/<vehicle>/truth``."""

    name = "altimeter-emulator"
    unit = "samples"
    backlog = None
    """Lockstep runs (``--speed max``, embedded): a callable giving the navigator's input backlog."""

    def __init__(self, flight: Flight, options: RunOptions, session, truth_rate_hz: float = TRUTH_RATE_HZ):
        self.t_ns = flight.alt_t
        self.h = flight.altitude(realisation_rngs(options.seed, 0)["altimeter"])
        self.sigma = flight.scenario.altimeter.accuracy_m  # the accuracy it states with each fix (sigma_m)
        self.options, self.session = options, session
        keys = zm.VehicleKeys(options.vehicle)
        self.pub = _publisher(session, keys.altimeter, zm.AltimeterSample)
        self.truth_every = max(1, round(flight.scenario.altimeter.rate_hz / truth_rate_hz)) if truth_rate_hz > 0 else 0
        self.pub_truth = _publisher(session, keys.truth, zm.TruthSample) if self.truth_every else None
        self.truth = flight.truth_samples(self.t_ns[self.truth_every - 1::self.truth_every]) if self.truth_every \
            else None

    def send_range(self, i: int, j: int) -> None:
        every = self.truth_every
        for k in range(i, j):
            self.pub.put(zm.encode(zm.AltimeterSample(k & 0xFFFFFFFF, int(self.t_ns[k]), float(self.h[k]),
                                                      float(self.sigma), True)))
            if every and (k + 1) % every == 0:
                n, tr = (k + 1) // every - 1, self.truth
                self.pub_truth.put(zm.encode(zm.TruthSample(
                    int(self.t_ns[k]), float(tr["lat"][n]), float(tr["lon"][n]), float(tr["h"][n]),
                    tuple(map(float, tr["vel_ned"][n])), tuple(map(float, tr["quat_nb"][n])))))

    def run(self, stop: threading.Event) -> int:
        return EmulatorRun(self.name, self.session, self.options, self.backlog).run(self.t_ns, self.send_range, stop)

    def close(self):
        self.pub.undeclare()
        if self.pub_truth is not None:
            self.pub_truth.undeclare()
