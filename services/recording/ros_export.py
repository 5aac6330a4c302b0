"""A recording as a ROS bag: rosbag2 (MCAP storage, CDR serialisation) or ROS 1, written with ``rosbags``.

``qhil export-ros2 REC.mcap OUT`` writes the directory ``OUT`` as ``ros2 bag record -s mcap`` does (one
``.mcap`` file, each message definition embedded in its schema, ``metadata.yaml``); ``--format ros1`` writes
the file ``OUT`` as a ROS 1 bag of the same topics.  ``rosbags`` (pure Python, no ROS install) does the
serialisation and the container, so the bag is what ROS's own tools read, not a format of qhil's.

Topics (``--vehicle``: one vehicle of a fleet's recording; default its first, the only one of most):

==========================  =============================  ==================================================
topic                       type                           from
==========================  =============================  ==================================================
``/imu/data``               ``sensor_msgs/msg/Imu``        each IMU sample the navigator accepted, decoded by
                                                           its own rules (:func:`services.recording.recorded_inputs.decode_inputs`)
``/fix``                    ``sensor_msgs/msg/NavSatFix``  each recorded ``NavSolution``
``/odometry``               ``nav_msgs/msg/Odometry``      each recorded ``NavSolution``
``/truth/fix``              ``sensor_msgs/msg/NavSatFix``  each recorded ``TruthSample`` (emulated runs)
``/truth/odometry``         ``nav_msgs/msg/Odometry``      each recorded ``TruthSample``
``/cold_atom/windows``      ``qhil_msgs/msg/ColdAtomWindow``  each recorded cold-atom window, both sensors
                                                           (:data:`COLD_ATOM_WINDOW_MSG`, the bag's own type)
==========================  =============================  ==================================================

Frames.  ``base_link`` is REP-103's body frame: x forward, y left, z up.  qhil's body axes are x forward, y
right, z down (``protocols/IMU_CAN_ICD.md``), so every body vector is exported as (x, -y, -z)
(:data:`FRD_TO_FLU`); a vehicle at rest reads specific force +9.8 m/s^2 on z.  ``odom`` is REP-105's local
frame: east, north, up (ENU) axes at the first exported solution's (or truth sample's) position, its origin
there; positions are the exact ECEF difference resolved in those axes, orientations the rotation from
``base_link`` to ``odom``, twists in ``base_link`` (REP-105: the child frame).

Numbers.
- ``Imu``: angular velocity dtheta / dt (rad/s) and linear acceleration dv / dt (specific force, m/s^2) of
  each sample's interval dt = 1 / the IMU rate, stamped at the interval's middle (where the mean rate is the
  rate to second order); covariances diagonal, the white-noise variance of one interval's mean from the
  scenario's IMU grade ((sigma_dtheta / dt)^2, (sigma_dv / dt)^2: :func:`hil.imu_model.increment_sigma`;
  biases are not white noise and are left out, as ROS drivers do); no orientation
  (``orientation_covariance[0] = -1``, the message's own convention).
- ``NavSatFix``: latitude and longitude in degrees, altitude in m above the WGS-84 ellipsoid (the message's
  definition); the navigator's own accuracies as an ENU covariance: east and north ``horiz_accuracy_m^2 / 2``
  each (the horizontal accuracy is sqrt(sigma_N^2 + sigma_E^2)), up ``vert_accuracy_m^2``, type
  APPROXIMATED (the split of the horizontal is assumed equal); status FIX while the solution carries
  ``SOLUTION_VALID``, else NO_FIX; service 0 (an inertial solution, no satellite system).  The truth: the same
  with covariance 0, type KNOWN.
- ``Odometry``: position covariance as ``/fix``'s; the solution carries no attitude or velocity accuracy, so
  those variances are :data:`UNKNOWN_VARIANCE` (a large variance means unknown to ``robot_localization``;
  never 0, which would claim perfection); the angular twist is the accepted IMU sample ending at the
  solution's epoch less the gyro bias estimate and less Earth and transport rate (the rate relative to the
  local level), its variance the sample's white noise, and 0 with :data:`UNKNOWN_VARIANCE` where there is
  no such sample; the truth's has no rate (0, unknown).
- ``ColdAtomWindow``: integral and sigma in ``base_link`` axes; a null window (outside the sensor's range)
  has ``valid`` false and NaN integral and sigma, as on the bus.

Clock.  Header stamps and bag times are the recording's scenario clock (``source``, the default: ns from
scenario time 0, what a ROS simulation's ``/clock`` starts from) or the flight's (``flight``: plus the run's
epoch, :func:`services.recording.replayer.run_epoch_ns`, the dates of ``export-mavlink``'s default).  A recorded
message that does not parse is skipped and counted, never fatal.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hil import earth
from protocols import mcap_schemas as ms, zenoh_messages as zm
from protocols.errors import ProtocolError
from protocols.nav_flags import NavFlags
from services.bus.defaults import ROS_CLOCKS, ROS_FORMATS as FORMATS


TOPIC_IMU, TOPIC_FIX, TOPIC_ODOMETRY = "/imu/data", "/fix", "/odometry"
TOPIC_TRUTH_FIX, TOPIC_TRUTH_ODOMETRY, TOPIC_COLD_ATOM = "/truth/fix", "/truth/odometry", "/cold_atom/windows"
FRAME_BASE, FRAME_ODOM = "base_link", "odom"

FRD_TO_FLU = np.array([1.0, -1.0, -1.0])
"""qhil's body axes (x forward, y right, z down) to REP-103's (x forward, y left, z up), per component."""
ENU_FROM_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
"""Resolves an NED vector in ENU axes."""

UNKNOWN_VARIANCE = 1e6
"""The variance exported where the recording holds no accuracy for a quantity (m^2, rad^2, (m/s)^2, (rad/s)^2):
large, so that a filter takes it as unknown."""

COLD_ATOM_WINDOW_TYPE = "qhil_msgs/msg/ColdAtomWindow"
COLD_ATOM_WINDOW_MSG = """\
# One cold-atom interferometer measurement window (qhil: protocols/zenoh_messages.py, ColdAtomMeasurement).
# header.stamp: the window's end; header.frame_id: base_link (REP-103: x forward, y left, z up).
std_msgs/Header header
string sensor                         # "gyro" or "accel"
uint32 sensor_id                      # which sensor of that kind
uint32 seq                            # measurement counter, wrapping: a gap is a lost window
builtin_interfaces/Time window_start  # start of the sensitive window
builtin_interfaces/Time window_end    # end of the sensitive window
geometry_msgs/Vector3 integral        # over the window: angular rate (rad, gyro) or specific force (m/s, accel)
geometry_msgs/Vector3 sigma           # 1-sigma noise of the window-mean rate: rad/s (gyro) or m/s^2 (accel)
bool valid                            # false: a null measurement (input out of range); integral, sigma NaN
"""
"""The bag's own message for the cold-atom windows, embedded in the bag as every other definition is."""

_NAVSAT_STATUS_FIX, _NAVSAT_STATUS_NO_FIX = 0, -1
_COVARIANCE_TYPE_APPROXIMATED, _COVARIANCE_TYPE_KNOWN = 1, 3


@dataclass
class RosExport:
    """What an export wrote: messages by topic, and the recorded messages skipped as malformed by schema."""
    counts: dict[str, int] = field(default_factory=dict)
    skipped: dict[str, int] = field(default_factory=dict)

    @property
    def written(self) -> int:
        return sum(self.counts.values())

    def line(self, out) -> str:
        topics = ", ".join(f"{t} {n}" for t, n in self.counts.items() if n)
        skipped = sum(self.skipped.values())
        return (f"{self.written} messages to {out} ({topics})"
                + (f"; {skipped} malformed recorded messages skipped ({self.skipped})" if skipped else ""))


def _typestore(fmt: str):
    """The ``rosbags`` type store of ``fmt`` (ROS 2 Humble's or ROS 1 Noetic's message set) with
    :data:`COLD_ATOM_WINDOW_MSG` registered."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore
    ts = get_typestore(Stores.ROS2_HUMBLE if fmt == "ros2" else Stores.ROS1_NOETIC)
    ts.register(get_types_from_msg(COLD_ATOM_WINDOW_MSG, COLD_ATOM_WINDOW_TYPE))
    return ts


def quat_from_dcm(c: np.ndarray) -> tuple[float, float, float, float]:
    """The unit quaternion (w, x, y, z) of rotation matrix ``c`` (3x3), by the largest of its four
    squared components (Shepperd 1978), w >= 0."""
    t = np.trace(c)
    k = int(np.argmax([t, c[0, 0], c[1, 1], c[2, 2]]))
    if k == 0:
        s = 2.0 * math.sqrt(1.0 + t)
        q = (0.25 * s, (c[2, 1] - c[1, 2]) / s, (c[0, 2] - c[2, 0]) / s, (c[1, 0] - c[0, 1]) / s)
    elif k == 1:
        s = 2.0 * math.sqrt(1.0 + c[0, 0] - c[1, 1] - c[2, 2])
        q = ((c[2, 1] - c[1, 2]) / s, 0.25 * s, (c[0, 1] + c[1, 0]) / s, (c[0, 2] + c[2, 0]) / s)
    elif k == 2:
        s = 2.0 * math.sqrt(1.0 - c[0, 0] + c[1, 1] - c[2, 2])
        q = ((c[0, 2] - c[2, 0]) / s, (c[0, 1] + c[1, 0]) / s, 0.25 * s, (c[1, 2] + c[2, 1]) / s)
    else:
        s = 2.0 * math.sqrt(1.0 - c[0, 0] - c[1, 1] + c[2, 2])
        q = ((c[1, 0] - c[0, 1]) / s, (c[0, 2] + c[2, 0]) / s, (c[1, 2] + c[2, 1]) / s, 0.25 * s)
    return q if q[0] >= 0 else tuple(-x for x in q)


def dcm_from_quat(q) -> np.ndarray:
    """The rotation matrix of unit quaternion ``q`` (w, x, y, z)."""
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


class LocalFrame:
    """REP-105's ``odom``: ENU axes at ``(lat0, lon0, h0)`` (rad, rad, m), its origin there."""

    def __init__(self, lat0: float, lon0: float, h0: float):
        self.origin = earth.geodetic_to_ecef(lat0, lon0, h0)
        self.enu_from_ecef = ENU_FROM_NED @ earth.ecef_to_ned_matrix(lat0, lon0)

    def position(self, lat: float, lon: float, h: float) -> np.ndarray:
        """ENU position (m) of a geodetic point, from the exact ECEF difference."""
        return self.enu_from_ecef @ (earth.geodetic_to_ecef(lat, lon, h) - self.origin)

    def orientation(self, lat: float, lon: float, quat_nb) -> tuple[float, float, float, float]:
        """(w, x, y, z) of the rotation from ``base_link`` (FLU) to ``odom`` (ENU) of a vehicle at (lat, lon)
        rad whose attitude ``quat_nb`` rotates qhil body (FRD) vectors to the local NED."""
        c = self.enu_from_ecef @ earth.ecef_to_ned_matrix(lat, lon).T @ dcm_from_quat(quat_nb) @ np.diag(FRD_TO_FLU)
        return quat_from_dcm(c)


def local_level_rate_ned(lat: float, h: float, vel_ned) -> np.ndarray:
    """Earth rate plus transport rate (rad/s, NED axes) at latitude ``lat`` rad, height ``h`` m and velocity
    ``vel_ned`` m/s: the rotation of the local NED frame against inertial space (Groves 2013, eqs. 2.123, 5.44)."""
    rn, re = earth.radii(lat)
    vn, ve = float(vel_ned[0]), float(vel_ned[1])
    return np.array([earth.OMEGA_IE * math.cos(lat) + ve / (re + h), -vn / (rn + h),
                     -earth.OMEGA_IE * math.sin(lat) - ve * math.tan(lat) / (re + h)])


class _Messages:
    """Builders of the ROS messages of one type store (ROS 2 or ROS 1 message classes)."""

    def __init__(self, ts, fmt: str, offset_ns: int):
        self.ts, self.ros1, self.offset = ts, fmt == "ros1", int(offset_ns)
        self.T = ts.types

    def header(self, t_ns: int, frame: str):
        T = self.T
        stamp = self.time(t_ns)
        if self.ros1:
            return T["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id=frame)
        return T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)

    def time(self, t_ns: int):
        sec, nsec = divmod(int(t_ns), 1_000_000_000)
        return self.T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)

    def vec(self, v):
        return self.T["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))

    def quat(self, q):
        return self.T["geometry_msgs/msg/Quaternion"](x=float(q[1]), y=float(q[2]), z=float(q[3]), w=float(q[0]))

    def imu(self, t_ns: int, rate_flu, accel_flu, rate_var: float, accel_var: float):
        T = self.T
        none = np.zeros(9)
        none[0] = -1.0  # sensor_msgs/Imu: no orientation estimate
        return T["sensor_msgs/msg/Imu"](
            header=self.header(t_ns, FRAME_BASE), orientation=self.quat((1.0, 0.0, 0.0, 0.0)),
            orientation_covariance=none, angular_velocity=self.vec(rate_flu),
            angular_velocity_covariance=np.diag([rate_var] * 3).ravel(), linear_acceleration=self.vec(accel_flu),
            linear_acceleration_covariance=np.diag([accel_var] * 3).ravel())

    def navsat(self, t_ns: int, lat: float, lon: float, h: float, cov_enu, cov_type: int, status: int):
        T = self.T
        return T["sensor_msgs/msg/NavSatFix"](
            header=self.header(t_ns, FRAME_BASE),
            status=T["sensor_msgs/msg/NavSatStatus"](status=status, service=0),
            latitude=math.degrees(lat), longitude=math.degrees(lon), altitude=float(h),
            position_covariance=np.diag(cov_enu).astype(float).ravel(), position_covariance_type=cov_type)

    def odometry(self, t_ns: int, pos_enu, quat, vel_flu, rate_flu, pose_var, twist_var):
        T = self.T
        pose = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](
            x=float(pos_enu[0]), y=float(pos_enu[1]), z=float(pos_enu[2])), orientation=self.quat(quat))
        twist = T["geometry_msgs/msg/Twist"](linear=self.vec(vel_flu), angular=self.vec(rate_flu))
        return T["nav_msgs/msg/Odometry"](
            header=self.header(t_ns, FRAME_ODOM), child_frame_id=FRAME_BASE,
            pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.diag(pose_var).astype(float).ravel()),
            twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist,
                                                             covariance=np.diag(twist_var).astype(float).ravel()))

    def cold_atom(self, t_ns: int, m: zm.ColdAtomMeasurement):
        return self.T[COLD_ATOM_WINDOW_TYPE](
            header=self.header(t_ns, FRAME_BASE), sensor=m.sensor, sensor_id=int(m.sensor_id), seq=int(m.seq),
            window_start=self.time(m.t0_ns + self.offset), window_end=self.time(m.t1_ns + self.offset),
            integral=self.vec(np.asarray(m.integral) * FRD_TO_FLU), sigma=self.vec(np.asarray(m.sigma)), valid=bool(m.valid))

    def serialize(self, msg, msgtype: str) -> bytes:
        return self.ts.serialize_ros1(msg, msgtype) if self.ros1 else self.ts.serialize_cdr(msg, msgtype)


class _BagWriter:
    """A rosbag2 (MCAP) or ROS 1 writer, its connections made on first use of a topic."""

    def __init__(self, out: Path, fmt: str, msgs: _Messages):
        if fmt == "ros2":
            from rosbags.rosbag2 import StoragePlugin, Writer
            self.writer = Writer(out, version=9, storage_plugin=StoragePlugin.MCAP)
        else:
            from rosbags.rosbag1 import Writer
            self.writer = Writer(out)
        self.msgs, self.conns = msgs, {}
        self.counts: dict[str, int] = {}

    def __enter__(self):
        self.writer.open()
        return self

    def __exit__(self, *exc):
        self.writer.close()

    def write(self, topic: str, msgtype: str, t_ns: int, msg) -> None:
        conn = self.conns.get(topic)
        if conn is None:
            conn = self.conns[topic] = self.writer.add_connection(topic, msgtype, typestore=self.msgs.ts)
        self.writer.write(conn, int(t_ns), self.msgs.serialize(msg, msgtype))
        self.counts[topic] = self.counts.get(topic, 0) + 1


def _decoded(rec, topic: str, schema: str, skipped: dict) -> list:
    """The recorded messages of ``topic`` decoded (:func:`protocols.mcap_schemas.from_mcap_json`), in recorded
    order; those that do not parse counted in ``skipped[schema]``."""
    out = []
    for _, _, data in rec.of_topic(topic):
        try:
            out.append(ms.from_mcap_json(schema, data))
        except ProtocolError:
            skipped[schema] = skipped.get(schema, 0) + 1
    return out


def export_ros(rec, out: str | Path, fmt: str = "ros2", clock: str = "source", vehicle: str | None = None) -> RosExport:
    """Write ``rec``'s vehicle ``vehicle`` (None: its first) as a ROS bag at ``out`` (module docstring).

    Raises:
        ValueError: an unknown format or clock, a recording without scenario metadata (the IMU's rate and
            grade come from it), or ``clock`` "flight" for a recording without the navigator's clock start."""
    from hil.imu_model import grade, increment_sigma
    from services.recording.recorded_inputs import decode_inputs, run_info
    from services.recording.replayer import run_epoch_ns
    if fmt not in FORMATS:
        raise ValueError(f"--format must be one of {', '.join(FORMATS)}, not {fmt!r}")
    if clock not in ROS_CLOCKS:
        raise ValueError(f"--clock must be one of {', '.join(ROS_CLOCKS)}, not {clock!r}")
    info = run_info(rec, vehicle)
    offset = 0
    if clock == "flight":
        offset = run_epoch_ns(rec)
        if offset is None:
            raise ValueError(f"{rec.path}: no navigator clock start recorded, so no flight epoch; use --clock source")
    result = RosExport()
    keys = zm.VehicleKeys(info.vehicle)
    sols = sorted(_decoded(rec, keys.nav_solution, "qhil.NavSolution", result.skipped), key=lambda m: m.t_ns)
    truth = sorted(_decoded(rec, keys.truth, "qhil.TruthSample", result.skipped), key=lambda m: m.t_ns)
    windows = sorted(_decoded(rec, keys.cold_atom_gyro, "qhil.ColdAtomMeasurement", result.skipped)
                     + _decoded(rec, keys.cold_atom_accel, "qhil.ColdAtomMeasurement", result.skipped),
                     key=lambda m: m.t1_ns)
    inputs = decode_inputs(rec, info)
    cfg = info.scenario.navigator_config(output_rate_hz=info.rate_hz)
    dt = 1.0 / cfg.imu_rate_hz
    s_th, s_dv = increment_sigma(grade(cfg.imu_grade), cfg.noise_convention, dt)
    msgs = _Messages(_typestore(fmt), fmt, offset)
    first = sols[0] if sols else (truth[0] if truth else None)
    frame = LocalFrame(first.lat_rad, first.lon_rad, first.alt_m) if first is not None else None
    imu_t, imu = inputs.accepted_t, inputs.accepted
    half_ns = int(round(dt * 5e8))
    with _BagWriter(Path(out), fmt, msgs) as bag:
        for t, row in zip(imu_t.tolist(), imu):
            stamp = t - half_ns + offset
            bag.write(TOPIC_IMU, "sensor_msgs/msg/Imu", stamp,
                      msgs.imu(stamp, row[:3] / dt * FRD_TO_FLU, row[3:] / dt * FRD_TO_FLU,
                               (s_th / dt) ** 2, (s_dv / dt) ** 2))
        for s in sols:
            _solution(bag, msgs, frame, s, offset, imu_t, imu, dt, (s_th / dt) ** 2)
        for s in truth:
            _truth(bag, msgs, frame, s, offset)
        for m in windows:
            bag.write(TOPIC_COLD_ATOM, COLD_ATOM_WINDOW_TYPE, m.t1_ns + offset, msgs.cold_atom(m.t1_ns + offset, m))
        result.counts = dict(bag.counts)
    return result


def _solution(bag: _BagWriter, msgs: _Messages, frame: LocalFrame, s: zm.NavSolution, offset: int,
              imu_t: np.ndarray, imu: np.ndarray, dt: float, imu_rate_var: float) -> None:
    """``/fix`` and ``/odometry`` of one solution (module docstring); ``imu_rate_var`` (rad/s)^2: the white-noise
    variance of one sample's mean rate."""
    t = s.t_ns + offset
    h2, v2 = s.horiz_accuracy_m ** 2 / 2.0, s.vert_accuracy_m ** 2
    status = _NAVSAT_STATUS_FIX if s.flags & NavFlags.SOLUTION_VALID else _NAVSAT_STATUS_NO_FIX
    bag.write(TOPIC_FIX, "sensor_msgs/msg/NavSatFix", t,
              msgs.navsat(t, s.lat_rad, s.lon_rad, s.alt_m, (h2, h2, v2), _COVARIANCE_TYPE_APPROXIMATED, status))
    c_nb = dcm_from_quat(s.quat_nb)
    vel_flu = (c_nb.T @ np.asarray(s.vel_ned)) * FRD_TO_FLU
    k = int(np.searchsorted(imu_t, s.t_ns))
    if k < len(imu_t) and imu_t[k] == s.t_ns:  # the sample that ends at the epoch: its rate less bias and level rate
        rate = imu[k, :3] / dt - np.asarray(s.gyro_bias_est) - c_nb.T @ local_level_rate_ned(s.lat_rad, s.alt_m, s.vel_ned)
        rate_flu, rate_var = rate * FRD_TO_FLU, imu_rate_var
    else:
        rate_flu, rate_var = np.zeros(3), UNKNOWN_VARIANCE
    u = UNKNOWN_VARIANCE
    bag.write(TOPIC_ODOMETRY, "nav_msgs/msg/Odometry", t,
              msgs.odometry(t, frame.position(s.lat_rad, s.lon_rad, s.alt_m),
                            frame.orientation(s.lat_rad, s.lon_rad, s.quat_nb), vel_flu, rate_flu,
                            (h2, h2, v2, u, u, u), (u, u, u, rate_var, rate_var, rate_var)))


def _truth(bag: _BagWriter, msgs: _Messages, frame: LocalFrame, s: zm.TruthSample, offset: int) -> None:
    """``/truth/fix`` and ``/truth/odometry`` of one truth sample: exact (covariance 0) but for its rate."""
    t = s.t_ns + offset
    bag.write(TOPIC_TRUTH_FIX, "sensor_msgs/msg/NavSatFix", t,
              msgs.navsat(t, s.lat_rad, s.lon_rad, s.alt_m, (0.0, 0.0, 0.0), _COVARIANCE_TYPE_KNOWN,
                          _NAVSAT_STATUS_FIX))
    vel_flu = (dcm_from_quat(s.quat_nb).T @ np.asarray(s.vel_ned)) * FRD_TO_FLU
    u = UNKNOWN_VARIANCE
    bag.write(TOPIC_TRUTH_ODOMETRY, "nav_msgs/msg/Odometry", t,
              msgs.odometry(t, frame.position(s.lat_rad, s.lon_rad, s.alt_m),
                            frame.orientation(s.lat_rad, s.lon_rad, s.quat_nb), vel_flu, np.zeros(3),
                            (0.0,) * 6, (0.0, 0.0, 0.0, u, u, u)))
