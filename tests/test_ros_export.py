"""``qhil export-ros2``: a recording as a rosbag2 (MCAP storage, CDR) and as a ROS 1 bag, read back by
independent readers.

Readers: ``rosbags``' own reader for the rosbag2 directory; ``mcap-ros2-support`` (Foxglove's CDR decoder)
on the ``.mcap`` file inside it, without rosbags; Debian's ``python3-rosbag`` (ROS 1's own Python package,
run under the system interpreter ``/usr/bin/python3``) for the ROS 1 bag.  Expected values come from the
recording read with the ``mcap`` package's reader (JSON documents, not qhil's decoder), from the scenario
(200 Hz IMU, recordings/README.md), and from physics written out here: WGS-84 normal gravity (Somigliana
with the free-air gradient), Earth rate and transport rate in the local NED frame (Groves 2013, eqs.
2.123 and 5.44), REP-103's body frame (x forward, y left, z up) against qhil's (x forward, y right, z down).
"""
from __future__ import annotations

import base64
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from pymavlink.dialects.v20 import common as mavlink

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "recordings"
SYSTEM_PYTHON = "/usr/bin/python3"

OMEGA_IE = 7.292115e-5  # rad/s, WGS-84 Earth rotation rate
A, E2 = 6378137.0, 6.69437999014e-3  # WGS-84 semi-major axis (m), first eccentricity squared


def qhil(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "services.cli.app", *map(str, args)], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout)


def mcap_docs(path: Path, topic: str) -> list[dict]:
    """The JSON documents of ``topic``, in file order, by the mcap package's reader."""
    with open(path, "rb") as f:
        return [json.loads(m.data) for _, ch, m in make_reader(f).iter_messages() if ch.topic == topic]


def radii(lat: float) -> tuple[float, float]:
    """Meridian and transverse radii of curvature (m) of WGS-84 at ``lat`` rad."""
    w = 1.0 - E2 * math.sin(lat) ** 2
    return A * (1.0 - E2) / w ** 1.5, A / math.sqrt(w)


def normal_gravity(lat: float, h: float) -> float:
    """WGS-84 normal gravity (m/s^2): Somigliana's formula at the ellipsoid, less the free-air gradient
    3.086e-6 s^-2 times the height (NIMA TR8350.2, eqs. 4-1 and 4-3 to first order)."""
    s2 = math.sin(lat) ** 2
    return 9.7803253359 * (1 + 0.00193185265241 * s2) / math.sqrt(1 - E2 * s2) - 3.086e-6 * h


def dcm(q) -> np.ndarray:
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def heading(sol: dict) -> float:
    """The solution's heading (rad, from north towards east)."""
    c = dcm(sol["quat_nb"])
    return math.atan2(c[1, 0], c[0, 0])


def body_rate_frd(sol: dict, heading_rate: float) -> np.ndarray:
    """The angular rate against inertial space (rad/s) in qhil's body axes at a recorded solution of level
    flight: Earth rate plus transport rate (the local NED frame's own rotation) plus the vehicle's rotation
    in that frame, ``heading_rate`` (rad/s) about down (a geodesic's heading changes along it: Clairaut)."""
    lat, h = sol["lat_rad"], sol["alt_m"]
    vn, ve, _ = sol["vel_ned"]
    rn, re = radii(lat)
    w_n = np.array([OMEGA_IE * math.cos(lat) + ve / (re + h), -vn / (rn + h),
                    -OMEGA_IE * math.sin(lat) - ve * math.tan(lat) / (re + h) + heading_rate])
    return dcm(sol["quat_nb"]).T @ w_n


def ecef(lat, lon, h):
    n = A / math.sqrt(1 - E2 * math.sin(lat) ** 2)
    return np.array([(n + h) * math.cos(lat) * math.cos(lon), (n + h) * math.cos(lat) * math.sin(lon),
                     (n * (1 - E2) + h) * math.sin(lat)])


def enu(lat, lon, h, lat0, lon0, h0) -> np.ndarray:
    """East, north, up (m) of a point from an origin: the ECEF difference in the origin's ENU axes."""
    d = ecef(lat, lon, h) - ecef(lat0, lon0, h0)
    sl, cl, so, co = math.sin(lat0), math.cos(lat0), math.sin(lon0), math.cos(lon0)
    return np.array([[-so, co, 0.0], [-sl * co, -sl * so, cl], [cl * co, cl * so, sl]]) @ d


@pytest.fixture(scope="module")
def nominal_bags(tmp_path_factory):
    """nominal.mcap (120 s straight and level, 200 Hz IMU, no truth recorded) as a rosbag2 and a ROS 1 bag."""
    d = tmp_path_factory.mktemp("ros")
    for out, fmt in ((d / "nominal", "ros2"), (d / "nominal.bag", "ros1")):
        r = qhil("export-ros2", GOLDEN / "nominal.mcap", out, "--format", fmt)
        assert r.returncode == 0, r.stderr
        assert "/imu/data 24000" in r.stdout, r.stdout
    return d / "nominal", d / "nominal.bag"


def read_rosbag2(bag: Path) -> dict[str, list]:
    """Every message of a rosbag2 by topic, through ``rosbags``' reader (definitions from the bag itself)."""
    from rosbags.highlevel import AnyReader
    out: dict[str, list] = {}
    with AnyReader([bag]) as reader:
        for conn, t, raw in reader.messages():
            out.setdefault(conn.topic, []).append((t, reader.deserialize(raw, conn.msgtype)))
    return out


@pytest.fixture(scope="module")
def nominal_messages(nominal_bags):
    return read_rosbag2(nominal_bags[0])


def test_the_rosbag2_holds_every_recorded_sample_and_solution(nominal_bags, nominal_messages):
    bag2, _ = nominal_bags
    meta = (bag2 / "metadata.yaml").read_text()
    assert "storage_identifier: mcap" in meta and "serialization_format: cdr" in meta, meta
    sols = mcap_docs(GOLDEN / "nominal.mcap", "qhil/qhil1/nav/solution")
    windows = (mcap_docs(GOLDEN / "nominal.mcap", "qhil/qhil1/cold_atom/gyro")
               + mcap_docs(GOLDEN / "nominal.mcap", "qhil/qhil1/cold_atom/accel"))
    counts = {t: len(v) for t, v in nominal_messages.items()}
    assert counts == {"/imu/data": 120 * 200, "/fix": len(sols), "/odometry": len(sols),
                      "/cold_atom/windows": len(windows)}, counts
    assert len(sols) == 120 * 10
    # the cold-atom windows: integrals in REP-103 axes, (x, -y, -z) of qhil's
    got = sorted((m.header.stamp.sec * 10**9 + m.header.stamp.nanosec, m.sensor, m.seq,
                  (m.integral.x, m.integral.y, m.integral.z)) for _, m in nominal_messages["/cold_atom/windows"])
    want = sorted((w["t1_ns"], w["sensor"], w["seq"], (w["integral"][0], -w["integral"][1], -w["integral"][2]))
                  for w in windows)
    assert got == want


def test_the_imu_reads_earth_and_transport_rate_and_gravity_up_in_the_ros_body_frame(nominal_messages):
    """Straight and level at 100 m/s: the gyros' mean is Earth rate plus transport rate (plus the heading's
    change along the geodesic, which cancels the transport rate's vertical part) resolved in the body axes (a
    few 1e-5 rad/s); the accelerometers' mean is gravity, +g on REP-103's z (up)."""
    sols = mcap_docs(GOLDEN / "nominal.mcap", "qhil/qhil1/nav/solution")
    imu = nominal_messages["/imu/data"]
    w = np.array([(m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z) for _, m in imu])
    f = np.array([(m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z) for _, m in imu])
    rate = (heading(sols[-1]) - heading(sols[0])) / ((sols[-1]["t_ns"] - sols[0]["t_ns"]) * 1e-9)
    expected = np.mean([body_rate_frd(s, rate) for s in sols], axis=0) * np.array([1.0, -1.0, -1.0])
    # tolerance: the aviation grade's gyro bias 0.05e-6 rad/s and its noise 2e-6 rad/s/sqrt(Hz) over 120 s
    # (1.8e-7 rad/s), three sigma each, rounded up; Earth rate is 7.3e-5 rad/s
    tol = 1e-6
    np.testing.assert_allclose(w.mean(axis=0), expected, rtol=0, atol=tol)
    for axis in range(3):  # each axis's sign, where the expected rate stands clear of the tolerance
        if abs(expected[axis]) > 3 * tol:
            assert np.sign(w.mean(axis=0)[axis]) == np.sign(expected[axis]), (axis, w.mean(axis=0), expected)
    assert expected[0] > 3 * tol and expected[2] > 3 * tol  # north-bound at 51 deg N: x forward and z up both see it
    g = normal_gravity(sols[0]["lat_rad"], sols[0]["alt_m"])
    # z: gravity, up; x and y: the Coriolis force a geodesic flight balances (2 Omega v sin(lat) = 0.011 m/s^2
    # at 100 m/s) and the accelerometer bias (30 ug): 0.02 m/s^2 bounds both, and the vertical's Coriolis terms
    fm = f.mean(axis=0)
    assert abs(fm[2] - g) < 0.02 and abs(fm[0]) < 0.02 and abs(fm[1]) < 0.02, (fm, g)
    m = imu[0][1]
    assert m.orientation_covariance[0] == -1.0  # the message's convention: no orientation estimate
    # the white noise of one 5 ms mean rate: 2e-6 rad/s/sqrt(Hz) * sqrt(200 Hz)
    assert m.angular_velocity_covariance[0] == pytest.approx((2e-6 * math.sqrt(200.0)) ** 2, rel=1e-9)
    assert m.header.frame_id == "base_link"
    # stamped at the middle of its 5 ms interval: the first sample's interval is [0, 5 ms]
    assert (m.header.stamp.sec, m.header.stamp.nanosec) == (0, 2_500_000)


def test_navsatfix_equals_global_position_int_and_odometry_is_enu_from_the_start(nominal_messages):
    fixes = {m.header.stamp.sec * 1000 + m.header.stamp.nanosec // 10**6: m for _, m in nominal_messages["/fix"]}
    positions = {}
    for doc in mcap_docs(GOLDEN / "nominal.mcap", "/mavlink"):
        for p in mavlink.MAVLink(None).parse_buffer(base64.b64decode(doc["raw"])) or []:
            if p.get_type() == "GLOBAL_POSITION_INT":
                positions[p.time_boot_ms] = p
    assert set(fixes) == set(positions)
    for ms_, p in positions.items():
        f = fixes[ms_]
        # GLOBAL_POSITION_INT: degE7, rounded; alt mm above mean sea level with qhil's default geoid separation 0
        assert abs(f.latitude * 1e7 - p.lat) <= 0.5 + 1e-6 and abs(f.longitude * 1e7 - p.lon) <= 0.5 + 1e-6
        assert abs(f.altitude * 1000 - p.alt) <= 0.5 + 1e-6
        assert f.status.status == 0  # STATUS_FIX: the solution was valid throughout
    sols = mcap_docs(GOLDEN / "nominal.mcap", "qhil/qhil1/nav/solution")
    # the navigator's own accuracies, as recorded: east and north h^2 / 2 each (h = sqrt(sN^2 + sE^2)), up v^2
    for (_, f), s in zip(nominal_messages["/fix"], sols):
        h2, v2 = s["horiz_accuracy_m"] ** 2 / 2, s["vert_accuracy_m"] ** 2
        assert list(f.position_covariance) == [h2, 0, 0, 0, h2, 0, 0, 0, v2] and f.position_covariance_type == 1
    odo = nominal_messages["/odometry"]
    s0 = sols[0]
    for (_, m), s in zip(odo, sols):
        want = enu(s["lat_rad"], s["lon_rad"], s["alt_m"], s0["lat_rad"], s0["lon_rad"], s0["alt_m"])
        p = m.pose.pose.position
        np.testing.assert_allclose([p.x, p.y, p.z], want, rtol=0, atol=1e-6)
        assert m.header.frame_id == "odom" and m.child_frame_id == "base_link"
    # orientation: base_link's x (forward) in odom is the heading's direction in ENU; its z (up) is up
    _, m = odo[-1]
    q = m.pose.pose.orientation
    c = dcm((q.w, q.x, q.y, q.z))
    fwd_ned = dcm(sols[-1]["quat_nb"]) @ [1.0, 0.0, 0.0]
    np.testing.assert_allclose(c @ [1.0, 0.0, 0.0], [fwd_ned[1], fwd_ned[0], -fwd_ned[2]], atol=2e-3)  # convergence
    np.testing.assert_allclose(c @ [0.0, 0.0, 1.0], [0.0, 0.0, 1.0], atol=2e-3)
    # twist in base_link: forward at the airspeed, nothing sideways or vertical
    v = m.twist.twist.linear
    assert abs(v.x - np.linalg.norm(sols[-1]["vel_ned"])) < 0.01 and abs(v.y) < 0.01 and abs(v.z) < 0.01


def test_the_mcap_file_decodes_with_an_independent_cdr_reader(nominal_bags, nominal_messages):
    from mcap_ros2.decoder import DecoderFactory
    bag2, _ = nominal_bags
    counts, first = {}, {}
    with open(bag2 / "nominal.mcap", "rb") as f:
        for schema, ch, _, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            assert schema.encoding == "ros2msg"  # the definition embedded as rosbag2 writes it
            counts[ch.topic] = counts.get(ch.topic, 0) + 1
            first.setdefault(ch.topic, msg)
    assert counts == {t: len(v) for t, v in nominal_messages.items()}
    a, b = first["/imu/data"], nominal_messages["/imu/data"][0][1]
    assert (a.angular_velocity.x, a.linear_acceleration.z) == (b.angular_velocity.x, b.linear_acceleration.z)
    assert first["/cold_atom/windows"].sensor in ("gyro", "accel")


ROS1_READER = """
import json, sys, rosbag
counts, w, f, fix = {}, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], None
with rosbag.Bag(sys.argv[1]) as bag:
    types = {t: i.msg_type for t, i in bag.get_type_and_topic_info().topics.items()}
    for topic, m, t in bag.read_messages():
        counts[topic] = counts.get(topic, 0) + 1
        if topic == "/imu/data":
            for k, a in enumerate("xyz"):
                w[k] += getattr(m.angular_velocity, a)
                f[k] += getattr(m.linear_acceleration, a)
        elif topic == "/fix" and fix is None:
            fix = [m.latitude, m.longitude, m.altitude, m.status.status, m.header.stamp.to_nsec(), t.to_nsec()]
n = counts["/imu/data"]
print(json.dumps({"counts": counts, "types": types, "w": [x / n for x in w], "f": [x / n for x in f], "fix": fix}))
"""


def _system_rosbag() -> str | None:
    if not os.path.exists(SYSTEM_PYTHON):
        return f"no {SYSTEM_PYTHON}"
    r = subprocess.run([SYSTEM_PYTHON, "-c", "import rosbag"], capture_output=True, text=True, timeout=60,
                       env={"PATH": "/usr/bin:/bin"})
    return None if r.returncode == 0 else "Debian's python3-rosbag is not installed (apt-get install python3-rosbag)"


def test_the_ros1_bag_reads_in_ros1s_own_rosbag(nominal_bags, nominal_messages):
    why = _system_rosbag()
    if why:
        pytest.skip(why)
    _, bag1 = nominal_bags
    r = subprocess.run([SYSTEM_PYTHON, "-c", ROS1_READER, str(bag1)], capture_output=True, text=True, timeout=300,
                       env={"PATH": "/usr/bin:/bin"})
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout)
    assert got["counts"] == {t: len(v) for t, v in nominal_messages.items()}
    assert got["types"] == {"/imu/data": "sensor_msgs/Imu", "/fix": "sensor_msgs/NavSatFix",
                            "/odometry": "nav_msgs/Odometry", "/cold_atom/windows": "qhil_msgs/ColdAtomWindow"}
    imu = nominal_messages["/imu/data"]
    w2 = np.mean([(m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z) for _, m in imu], axis=0)
    f2 = np.mean([(m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z) for _, m in imu], axis=0)
    np.testing.assert_allclose(got["w"], w2, rtol=1e-9, atol=0)
    np.testing.assert_allclose(got["f"], f2, rtol=1e-12, atol=0)
    t0, fix = nominal_messages["/fix"][0]
    assert got["fix"] == [fix.latitude, fix.longitude, fix.altitude, fix.status.status, t0, t0]


def test_truth_rides_beside_the_solution_and_the_flight_clock_adds_the_epoch(tmp_path):
    """estimator.mcap (an emulated run that recorded its truth): /truth/* beside the solution; --clock flight."""
    out = tmp_path / "est"
    r = qhil("export-ros2", GOLDEN / "estimator.mcap", out, "--clock", "flight")
    assert r.returncode == 0, r.stderr
    msgs = read_rosbag2(out)
    truth = mcap_docs(GOLDEN / "estimator.mcap", "qhil/qhil1/truth")
    assert len(msgs["/truth/fix"]) == len(msgs["/truth/odometry"]) == len(truth) > 0
    start = mcap_docs(GOLDEN / "estimator.mcap", "/zenoh/raw/qhil/qhil1/clock/start")
    epoch = min(json.loads(base64.b64decode(d["payload"]))["epoch_wall_ns"] for d in start)
    for (t, m), tr in zip(msgs["/truth/fix"], truth):
        assert t == m.header.stamp.sec * 10**9 + m.header.stamp.nanosec == tr["t_ns"] + epoch
        assert (m.latitude, m.longitude, m.altitude) == (math.degrees(tr["lat_rad"]), math.degrees(tr["lon_rad"]),
                                                        tr["alt_m"])
        assert m.position_covariance_type == 3 and not any(m.position_covariance)  # the truth is exact
    # the solution and the truth in the same odom frame agree to the navigator's error (metres after 90 s)
    sol_at = {t: m for t, m in msgs["/odometry"]}
    near = [(sol_at[t].pose.pose.position, m.pose.pose.position) for t, m in msgs["/truth/odometry"] if t in sol_at]
    assert len(near) == len(truth)
    assert max(math.dist((a.x, a.y, a.z), (b.x, b.y, b.z)) for a, b in near) < 50.0


def copy_without(src: Path, dst: Path, drop) -> None:
    """``src`` copied to ``dst`` by the mcap package's reader and writer, without the messages of the topics for
    which ``drop(topic)`` is true (schemas, channels and metadata kept)."""
    from mcap.writer import Writer
    with open(src, "rb") as f, open(dst, "wb") as g:
        reader, w = make_reader(f), Writer(g)
        w.start()
        summary = reader.get_summary()
        schemas = {sid: w.register_schema(s.name, s.encoding, s.data) for sid, s in summary.schemas.items()}
        chans = {cid: w.register_channel(c.topic, c.message_encoding, schemas.get(c.schema_id, 0), c.metadata)
                 for cid, c in summary.channels.items()}
        for _, ch, m in reader.iter_messages():
            if not drop(ch.topic):
                w.add_message(chans[ch.id], m.log_time, m.data, m.publish_time, m.sequence)
        for md in reader.iter_metadata():
            w.add_metadata(md.name, md.metadata)
        w.finish()


def test_bad_requests_get_one_line_and_leave_nothing(tmp_path):
    existing = tmp_path / "there"
    existing.mkdir()
    r = qhil("export-ros2", GOLDEN / "nominal.mcap", existing)
    assert r.returncode == 2 and "exists" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert list(existing.iterdir()) == []
    # without the navigator's clock start there is no flight epoch: --clock flight is refused, source works
    no_start = tmp_path / "no-start.mcap"
    copy_without(GOLDEN / "nominal.mcap", no_start, lambda t: t.endswith("/clock/start"))
    r = qhil("export-ros2", no_start, tmp_path / "x", "--clock", "flight")
    assert r.returncode == 2 and "--clock source" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not (tmp_path / "x").exists()
    # nothing to export (only MAVLink kept): one line, exit 1, no directory and no partial one
    mav_only = tmp_path / "mavlink-only.mcap"
    copy_without(GOLDEN / "nominal.mcap", mav_only, lambda t: t != "/mavlink")
    r = qhil("export-ros2", mav_only, tmp_path / "y")
    assert r.returncode == 1 and "nothing written" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mavlink-only.mcap", "no-start.mcap", "there"]
