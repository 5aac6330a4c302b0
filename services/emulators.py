"""The three sensor emulators: the classical IMU on CAN, the cold-atom sensor and the altimeter on Zenoh.

Each flies the scenario with :class:`hil.montecarlo.Flight` and draws its errors
from realisation 0 of the run's seed (:func:`hil.montecarlo.realisation_rngs`),
so a bus run is the same flight and the same sensors as realisation 0 of a
Monte Carlo study with that seed.  Each is a thin paced loop: encode with
``protocols/``, send.

- IMU: 200 Hz ``ImuSample``s, quantised with remainder carry
  (:class:`protocols.imu_can.ImuEncoder`), as one CAN FD frame or six classic
  frames per sample; the sequence counter counts every sample.
- Cold-atom: one ``ColdAtomMeasurement`` per sensor (gyro, accel) per window,
  published at the window's end t1 (null outside the dynamic range).
- Altimeter: ``AltimeterSample`` at the scenario's rate.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np

from hil.montecarlo import Flight, realisation_rngs
from protocols import imu_can, zenoh_messages as zm
from services.common import EmulatorRun, RunOptions


def _publisher(session, key: str, msg_type):
    import zenoh
    mime, schema = zm.encoding_of(msg_type)
    enc = zenoh.Encoding(mime).with_schema(schema)
    return session.declare_publisher(key, encoding=enc, congestion_control=zenoh.CongestionControl.BLOCK,
                                     reliability=zenoh.Reliability.RELIABLE)


@dataclass(frozen=True)
class ImuFaults:
    """Deterministic bus faults for testing a receiver (0 = off).

    drop_every N: sample k is not sent when (k + 1) % N == 0 (its sequence
    number is skipped, so a receiver counts it lost).  corrupt_every M: one
    bit of sample k's payload is flipped after encoding when (k + 1) % M == 0
    (bit 0 of byte 12 of the FD frame, in the delta-angle x field; of byte 1
    of classic frame 2), so its CRC fails and a receiver rejects it.
    """
    drop_every: int = 0
    corrupt_every: int = 0

    def __post_init__(self):
        if self.drop_every < 0 or self.corrupt_every < 0:
            raise ValueError("IMU fault periods must be >= 0")

    def drop(self, k: int) -> bool:
        return self.drop_every > 0 and (k + 1) % self.drop_every == 0

    def corrupt(self, k: int) -> bool:
        return self.corrupt_every > 0 and (k + 1) % self.corrupt_every == 0

    def as_dict(self) -> dict:
        return {"drop_every": self.drop_every, "corrupt_every": self.corrupt_every}


def _flip(data: bytes, byte: int) -> bytes:
    b = bytearray(data)
    b[byte] ^= 0x01
    return bytes(b)


class ImuEmulator:
    """Streams the classical IMU's increments on a CAN bus (``framing`` "fd" or "classic"),
    optionally with deterministic :class:`ImuFaults`."""

    name = "imu-emulator"

    def __init__(self, flight: Flight, options: RunOptions, bus, session, framing: str = "fd",
                 base_id: int = imu_can.DEFAULT_BASE_ID, faults: ImuFaults | None = None):
        if framing not in ("fd", "classic"):
            raise ValueError(f"--framing must be fd or classic, not {framing!r}")
        scn = flight.scenario
        self.flight, self.options, self.bus, self.session, self.framing = flight, options, bus, session, framing
        self.base_id = base_id
        self.ids = imu_can.ImuCanIds.from_base(base_id)
        imu = flight.measured_imu(scn.imu.grade, scn.imu.noise_convention, realisation_rngs(options.seed, 0))
        self.encoder = imu_can.ImuEncoder()
        self.dtheta_counts, self.dv_counts, self.sat = self.encoder.quantise_batch(imu[:, :3], imu[:, 3:])
        self.t_ns = flight.imu_t
        self.send_errors = 0
        self.faults = faults or ImuFaults()

    def _send(self, msg) -> None:
        import can
        for _ in range(100):
            try:
                self.bus.send(msg)
                return
            except can.CanOperationError:
                threading.Event().wait(0.0005)
        self.send_errors += 1

    def send_range(self, i: int, j: int) -> None:
        import can
        faults = self.faults
        for k in range(i, j):
            if faults.drop(k):
                continue
            bad = faults.corrupt(k)
            counts = imu_can.ImuCounts(k & 0xFFFF, int(self.t_ns[k]), tuple(int(x) for x in self.dtheta_counts[k]),
                                       tuple(int(x) for x in self.dv_counts[k]),
                                       int(imu_can.NOMINAL_STATUS | int(self.sat[k])))
            if self.framing == "fd":
                data = imu_can.encode_fd(counts)
                self._send(can.Message(arbitration_id=self.ids.fd, data=_flip(data, 12) if bad else data, is_fd=True,
                                       bitrate_switch=True, is_extended_id=False))
            else:
                for n, (can_id, data) in enumerate(imu_can.encode_classic_counts(counts, self.base_id)):
                    self._send(can.Message(arbitration_id=can_id, data=_flip(data, 1) if bad and n == 2 else data,
                                           is_extended_id=False))

    def run(self, stop: threading.Event) -> int:
        return EmulatorRun(self.name, self.session, self.options).run(self.t_ns, self.send_range, stop)


class ColdAtomEmulator:
    """Publishes the cold-atom gyro and accelerometer windows on Zenoh at each window's end."""

    name = "cold-atom-emulator"

    def __init__(self, flight: Flight, options: RunOptions, session):
        scn = flight.scenario
        cfg = scn.cold_atom
        rngs = realisation_rngs(options.seed, 0)
        misalignment = cfg.draw_misalignment(rngs["misalignment"])
        from hil.cold_atom import observe
        self.m = observe(cfg, flight.windows(cfg), misalignment, rngs["cold_atom_noise"])
        self.options, self.session = options, session
        keys = zm.VehicleKeys(options.vehicle)
        self.pub_gyro = _publisher(session, keys.cold_atom_gyro, zm.ColdAtomMeasurement)
        self.pub_accel = _publisher(session, keys.cold_atom_accel, zm.ColdAtomMeasurement)

    def send_range(self, i: int, j: int) -> None:
        m = self.m
        for k in range(i, j):
            for sensor, pub, vals, valid, sig in (("gyro", self.pub_gyro, m.gyro, m.gyro_valid, m.gyro_sigma),
                                                  ("accel", self.pub_accel, m.accel, m.accel_valid, m.accel_sigma)):
                ok = bool(valid[k])
                nan3 = (float("nan"),) * 3
                msg = zm.ColdAtomMeasurement(sensor, 0, k & 0xFFFFFFFF, int(m.t0[k]), int(m.t1[k]),
                                             tuple(float(x) for x in vals[k]) if ok else nan3,
                                             (float(sig),) * 3 if ok else nan3, ok)
                pub.put(zm.encode(msg))

    def run(self, stop: threading.Event) -> int:
        return EmulatorRun(self.name, self.session, self.options).run(self.m.t1, self.send_range, stop)

    def close(self):
        self.pub_gyro.undeclare()
        self.pub_accel.undeclare()


class AltimeterEmulator:
    """Publishes altimeter heights on Zenoh at the scenario's altimeter rate."""

    name = "altimeter-emulator"

    def __init__(self, flight: Flight, options: RunOptions, session):
        self.t_ns = flight.alt_t
        self.h = flight.altitude(realisation_rngs(options.seed, 0)["altimeter"])
        self.sigma = flight.scenario.altimeter.noise_m
        self.options, self.session = options, session
        self.pub = _publisher(session, zm.VehicleKeys(options.vehicle).altimeter, zm.AltimeterSample)

    def send_range(self, i: int, j: int) -> None:
        for k in range(i, j):
            self.pub.put(zm.encode(zm.AltimeterSample(k & 0xFFFFFFFF, int(self.t_ns[k]), float(self.h[k]),
                                                      float(self.sigma), True)))

    def run(self, stop: threading.Event) -> int:
        return EmulatorRun(self.name, self.session, self.options).run(self.t_ns, self.send_range, stop)

    def close(self):
        self.pub.undeclare()
