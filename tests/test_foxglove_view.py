"""The live view in Foxglove (issue 13, item 1): a real WebSocket client speaking Foxglove's protocol.

- ``qhil run --foxglove 127.0.0.1:PORT --record`` (embedded): the client connects, reads the server's
  advertise, subscribes to ``/nav/location`` and decodes binary message data (opcode 1, u32
  subscription id, u64 log time ns, payload): positions on the Brighton-Edinburgh route, each within
  10 m of the flight's truth at its own time.  ``/imu/virtual``: the mean rate is Earth rate within
  the transport rate of the flight, body z down, the mean specific force Somigliana's normal gravity
  at 3000 m within the Coriolis and path-curvature terms (tolerances from physics, in the test); each
  50 ms message the mean of the recording's per-sample channel.  ``/nav/bias``: each sigma the square
  root of the variance the navigator published on ``qhil/qhil1/nav/bias`` (kept raw in the recording).
- ``qhil run --can --foxglove`` (services as processes; the view a client of their router): the
  emulators' streams reach Foxglove.
- ``qhil view`` as its own process beside a ``qhil router`` and a ``qhil replay`` of a golden
  recording onto Zenoh (separate commands, Zenoh over tcp/127.0.0.1): the same positions reach
  Foxglove, with the cold-atom windows and the altimeter.
- The ``foxglove.LocationFix`` and ``foxglove.Log`` JSON schemas of the recordings and of the view
  match foxglove-sdk's own definitions field by field (names, types, enum values, nested messages).
- Every Zenoh publication of the services declares its encoding with the schema name.
- ``qhil view --can`` advertises the IMU channel of the bus it is given; the decimator's means and the
  bias message's checks, alone.

The server (foxglove-sdk 0.30) negotiates the WebSocket subprotocol ``foxglove.sdk.v1``, the
successor name of ``foxglove.websocket.v1`` with the same messages; the client offers both, as
Foxglove does.  Network: 127.0.0.1 only.
"""
from __future__ import annotations

import asyncio
import json
import math
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest
import websockets
from google.protobuf import descriptor_pb2

from hil import earth, scenario
from protocols import mcap_schemas as ms, zenoh_messages as zm
import services.navigator.derived  # noqa: F401  (registers the qhil.NavBias schema beside the recordings' others)
from procs import kill_collect, kill_group, popen
from test_loopback_only import beyond_loopback, inet_sockets

ROOT = Path(__file__).resolve().parents[1]
QHIL = [sys.executable, "-m", "services.cli.app"]
SUBPROTOCOLS = ["foxglove.websocket.v1", "foxglove.sdk.v1"]
OP_MESSAGE_DATA = 1
ROUTE = scenario.load("brighton-edinburgh").route


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def on_route(lat_deg: float, lon_deg: float, margin_deg: float = 0.05) -> bool:
    """Inside the box of the route's two ends (a straight flight between them), with a margin."""
    lat = sorted((ROUTE.start_lat_deg, ROUTE.end_lat_deg))
    lon = sorted((ROUTE.start_lon_deg, ROUTE.end_lon_deg))
    return (lat[0] - margin_deg <= lat_deg <= lat[1] + margin_deg
            and lon[0] - margin_deg <= lon_deg <= lon[1] + margin_deg)


def test_route_box_is_the_scenario_route():
    assert on_route(50.84, -0.15) and on_route(55.94, -3.27)
    assert not on_route(51.5, 0.5) and not on_route(49.0, -1.0)  # east of Brighton, the Channel


class FoxgloveClient:
    """A Foxglove WebSocket client: serverInfo, advertise, subscribe, binary message data."""

    def __init__(self, port: int):
        self.port = port
        self.ws = None
        self.server_info: dict | None = None
        self.channels: dict[str, dict] = {}  # topic -> advertised channel
        self.topic_of_sub: dict[int, str] = {}
        self.messages: dict[str, list[tuple[int, dict]]] = {}  # topic -> [(log time ns, JSON payload)]

    async def connect(self, deadline: float, alive=lambda: True) -> None:
        while True:
            try:
                self.ws = await websockets.connect(f"ws://127.0.0.1:{self.port}", subprotocols=SUBPROTOCOLS,
                                                   max_size=None, open_timeout=5)
                return
            except (OSError, websockets.exceptions.InvalidHandshake, asyncio.TimeoutError):
                if time.monotonic() > deadline or not alive():
                    raise AssertionError(f"no Foxglove WebSocket server on 127.0.0.1:{self.port}")
                await asyncio.sleep(0.2)

    def _take(self, frame) -> None:
        if isinstance(frame, str):
            doc = json.loads(frame)
            if doc["op"] == "serverInfo":
                self.server_info = doc
            elif doc["op"] == "advertise":
                for ch in doc["channels"]:
                    self.channels[ch["topic"]] = ch
            return
        op, sub_id, log_time = struct.unpack_from("<BIQ", frame, 0)
        if op == OP_MESSAGE_DATA:
            topic = self.topic_of_sub[sub_id]
            self.messages.setdefault(topic, []).append((log_time, json.loads(frame[13:])))

    async def pump(self, until, timeout_s: float) -> None:
        """Read frames until ``until()`` holds, the connection closes, or ``timeout_s`` passes."""
        deadline = time.monotonic() + timeout_s
        while not until() and time.monotonic() < deadline:
            try:
                frame = await asyncio.wait_for(self.ws.recv(), 0.5)
            except asyncio.TimeoutError:
                continue
            except websockets.exceptions.ConnectionClosed:
                return
            self._take(frame)

    async def subscribe(self, topics) -> None:
        subs = []
        for i, topic in enumerate(topics, start=1):
            self.topic_of_sub[i] = topic
            subs.append({"id": i, "channelId": self.channels[topic]["id"]})
        await self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))


def _check_advertised(client: FoxgloveClient, vehicle: str = "qhil1") -> None:
    keys = zm.VehicleKeys(vehicle)
    want = {"/nav/location": "foxglove.LocationFix", "/log": "foxglove.Log", "/nav/bias": "qhil.NavBias",
            keys.nav_solution: "qhil.NavSolution", keys.nav_status: "qhil.NavStatus",
            keys.cold_atom_gyro: "qhil.ColdAtomMeasurement", keys.cold_atom_accel: "qhil.ColdAtomMeasurement",
            keys.altimeter: "qhil.AltimeterSample"}
    for topic, name in want.items():
        ch = client.channels[topic]
        assert ch["schemaName"] == name and ch["encoding"] == "json" and ch["schemaEncoding"] == "jsonschema"
        assert ch["schema"].encode() == ms.SCHEMAS[name][1]  # the recordings' schema, byte for byte


LAYOUT = ROOT / "services" / "view" / "foxglove-layout.json"


def layout_topics() -> set[str]:
    """Every topic the shipped layout's panels read (map, plots, log, raw messages)."""
    doc = json.loads(LAYOUT.read_text())
    topics = set()
    for panel, cfg in doc["configById"].items():
        for path in cfg.get("paths", []):
            topics.add(path["value"].split(".", 1)[0])
        for key in ("followTopic", "topicToRender", "topicPath"):
            if cfg.get(key):
                topics.add(cfg[key].split(".", 1)[0])
        topics.update(cfg.get("topicColors", {}))
    return topics


def test_layout_panels_are_laid_out_and_read_known_topics():
    doc = json.loads(LAYOUT.read_text())

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])
    assert sorted(leaves(doc["layout"])) == sorted(doc["configById"])
    assert {"/nav/location", "/log", "qhil/qhil1/nav/solution", "qhil/qhil1/cold_atom/gyro"} <= layout_topics()


def _check_fixes(fixes, flight, min_n: int) -> None:
    """Each LocationFix: on the route, log time = its timestamp, within 10 m of the truth."""
    assert len(fixes) >= min_n, f"only {len(fixes)} LocationFix messages"
    t = []
    for log_time, fix in fixes:
        assert on_route(fix["latitude"], fix["longitude"]), fix
        ts = fix["timestamp"]["sec"] * 1_000_000_000 + fix["timestamp"]["nsec"]
        assert log_time == ts
        assert fix["frame_id"] == "nav" and fix["position_covariance_type"] == 1
        assert abs(fix["altitude"] - ROUTE.altitude_m) < 50.0
        t.append(ts)
    truth = flight.trajectory.state([x * 1e-9 for x in t])
    lat = [math.radians(f["latitude"]) for _, f in fixes]
    lon = [math.radians(f["longitude"]) for _, f in fixes]
    err = earth.horizontal_error(lat, lon, [ROUTE.altitude_m] * len(t), truth["lat"], truth["lon"])
    assert max(err) < 10.0, f"a position {max(err):.1f} m off the truth"  # seen: 0.01 m at 20 s, 0.6 m at 120 s


@pytest.fixture(scope="module")
def flight():
    from hil.flight import Flight
    return Flight(scenario.load("brighton-edinburgh"), 120.0)


def _stop(proc: subprocess.Popen, timeout_s: float = 30) -> tuple[str, str]:
    """SIGINT (a clean stop) to ``proc`` and its (stdout, stderr) once it has exited; past ``timeout_s`` its
    process group is killed (the test then fails on its exit code, with what it wrote).  Either way whatever
    it started and left behind (the services of ``qhil run --can``) is killed with its group."""
    if proc.poll() is None:
        proc.send_signal(2)  # SIGINT: a clean stop
    try:
        out = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return kill_collect(proc)
    kill_group(proc)
    return out


IMU_TOPIC = "/imu/virtual"  # the embedded run's bus, named as its recording names it
BIAS_TOPIC = "/nav/bias"


@pytest.fixture(scope="module")
def embedded_run(tmp_path_factory):
    """One ``qhil run --foxglove --record`` (embedded, 60 s of flight at 8x): what a WebSocket client got
    from the live view (subscribed before the data flows), the process's exit and stderr, and its recording."""
    tmp = tmp_path_factory.mktemp("fgrun")
    port, rec = free_port(), tmp / "run.mcap"
    proc = popen(QHIL + ["run", "--foxglove", f"127.0.0.1:{port}", "--duration", "60", "--speed", "8",
                         "--mavlink", "", "--out", str(tmp / "run"), "--record", str(rec)],
                 cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    client = FoxgloveClient(port)
    seen = {}

    async def session():
        await client.connect(time.monotonic() + 120, alive=lambda: proc.poll() is None)
        await client.pump(lambda: {"/nav/location", "/log", IMU_TOPIC, BIAS_TOPIC} <= set(client.channels), 30)
        seen["channels"] = dict(client.channels)
        await client.subscribe(["/nav/location", "/log", "qhil/qhil1/cold_atom/gyro", "qhil/qhil1/altimeter",
                                IMU_TOPIC, BIAS_TOPIC])
        # until the run ends (the server goes with it) or enough has come (20 s of flight: 200 solutions, and a
        # filter state: one a second of data time, or one per batch the navigator takes in)
        await client.pump(lambda: len(client.messages.get("/nav/location", [])) >= 200
                          and client.messages.get(BIAS_TOPIC), 120)
        await client.ws.close()

    try:
        asyncio.run(session())
        try:  # the run ends by itself (60 s at 8x): its recording is of the whole flight
            proc.wait(120)
        except subprocess.TimeoutExpired:
            pass
    finally:
        out, err = _stop(proc, 120)
    return {"client": client, "channels": seen.get("channels", {}), "proc": proc, "stderr": err, "recording": rec}


def test_qhil_run_foxglove_serves_positions_on_the_route(embedded_run, flight):
    client, proc, err = embedded_run["client"], embedded_run["proc"], embedded_run["stderr"]
    assert client.server_info is not None and client.ws.subprotocol == "foxglove.sdk.v1"
    assert proc.returncode == 0, err
    assert "Foxglove live view on ws://127.0.0.1:" in err
    _check_advertised(client)
    # the layout reads only what the view serves (truth: only when something publishes it; the IMU of a bus
    # other than this run's, /imu/vcan0 of services on vcan0, only where that bus is read)
    assert {t for t in layout_topics() if not t.startswith("/imu/")} - {"/truth/location"} <= set(client.channels)
    assert IMU_TOPIC in layout_topics() and BIAS_TOPIC in layout_topics()
    _check_fixes(client.messages.get("/nav/location", []), flight, 50)
    windows = client.messages.get("qhil/qhil1/cold_atom/gyro", [])
    assert windows and all(w["t1_ns"] > w["t0_ns"] and lt == w["t1_ns"] for lt, w in windows)
    assert client.messages.get("qhil/qhil1/altimeter")
    logs = client.messages.get("/log", [])
    assert any(m["name"] == "navigator" and "SOLUTION_VALID" in m["message"] for _, m in logs), logs


# -- the IMU and the bias channels against physics ----------------------------------------------------

def somigliana_gravity(lat_rad: float, h_m: float) -> float:
    """WGS-84 normal gravity (m/s^2) at geodetic latitude and ellipsoidal height: Somigliana's closed
    formula on the ellipsoid and the second-order free-air series above it (NIMA TR8350.2, eqs. 4-1, 4-3),
    from the defining constants, not from hil.earth."""
    a, f, gm, w = 6378137.0, 1 / 298.257223563, 3.986004418e14, 7.292115e-5
    b = a * (1 - f)
    e2 = 1 - (b / a) ** 2
    gamma_e, k = 9.7803253359, 0.00193185265241
    m = w * w * a * a * b / gm
    s2 = math.sin(lat_rad) ** 2
    g0 = gamma_e * (1 + k * s2) / math.sqrt(1 - e2 * s2)
    return g0 * (1 - 2 / a * (1 + f + m - 2 * f * s2) * h_m + 3 * h_m * h_m / (a * a))


EARTH_RATE = 7.2921159e-5  # rad/s, WGS-84
R_MIN = 6378137.0 * (1 - 6.69437999014e-3)  # the smallest radius of curvature of the ellipsoid (meridian, equator), m


def _mcap(path, topics):
    from mcap.reader import make_reader
    out = {t: [] for t in topics}
    with open(path, "rb") as f:
        for _, ch, m in make_reader(f).iter_messages(topics=list(topics)):
            out[ch.topic].append((m.log_time, m.data))
    return out


def test_imu_channel_is_earth_rate_and_gravity(embedded_run):
    """The decoded IMU of a straight, level flight at constant speed, body axes.

    Rate: the aircraft flies a geodesic, on a sphere a rotation about the path's pole at v/(R+h) relative
    to the Earth, so the body turns at omega_ie + omega_eb with |omega_eb| = v/(R+h) (the transport rate),
    and | |omega_ib| - Omega | <= v/(R+h): 100 / (6335439 + 3000) = 1.58e-5 rad/s, R taken as the
    ellipsoid's smallest radius of curvature.  Body z is down: its component is -Omega sin(lat) within the
    same bound.  Specific force: f = -g_normal + (2 omega_ie + omega_en) x v + dv/dt, so
    | |f| - gamma(lat, h) | <= 2 Omega v + v^2/(R+h) = 0.0146 + 0.0016 m/s^2 (Coriolis, the path's curvature),
    gamma Somigliana's normal gravity at 3000 m (9.802 m/s^2 at Brighton).  Beside these: the aviation
    grade's errors (Wright et al. 2022, Table 1) at five sigma (biases 0.05e-6 rad/s and 30 micro-g per axis,
    scale factors 10 ppm) and the white noise of the mean over the messages (2e-6 rad/s/sqrt(Hz),
    15 micro-g/sqrt(Hz) over the seconds averaged), each taken over three axes."""
    from protocols.mcap_schemas import SCHEMAS
    client = embedded_run["client"]
    ch = embedded_run["channels"][IMU_TOPIC]
    assert ch["schemaName"] == "qhil.ImuSample" and ch["schema"].encode() == SCHEMAS["qhil.ImuSample"][1]
    msgs = client.messages.get(IMU_TOPIC, [])
    assert len(msgs) >= 200, f"only {len(msgs)} IMU messages"  # 20 Hz: 10 s of the 20 s served at least
    for lt, m in msgs:
        assert lt == m["t_ns"] == m["timestamp"]["sec"] * 1_000_000_000 + m["timestamp"]["nsec"]
        assert m["t_ns"] % 50_000_000 == 0 or m["dt_s"] < 0.05 - 1e-9  # 50 ms windows, ending on the grid
        assert 0 < m["dt_s"] <= 0.05 + 1e-12 and m["status"] == 3  # GYRO_VALID | ACCEL_VALID, nothing else
    span_s = sum(m["dt_s"] for _, m in msgs)
    n = len(msgs)
    v, h, lat = ROUTE.speed_mps, ROUTE.altitude_m, math.radians(ROUTE.start_lat_deg)
    transport = v / (R_MIN + h)
    sqrt3 = math.sqrt(3)
    # the mean rate vector over the messages (each a mean over its dt_s), weighted by time
    w = [m["dt_s"] / span_s for _, m in msgs]
    rate = [sum(wi * m["rate"][j] for wi, (_, m) in zip(w, msgs)) for j in range(3)]
    force = [sum(wi * m["specific_force"][j] for wi, (_, m) in zip(w, msgs)) for j in range(3)]
    gyro_err = sqrt3 * (5 * 0.05e-6 + 5 * 10e-6 * (EARTH_RATE + transport) + 5 * 2e-6 / math.sqrt(span_s))
    accel_err = sqrt3 * (5 * 30 * 9.80665e-6 + 5 * 10e-6 * 9.81 + 5 * 15 * 9.80665e-6 / math.sqrt(span_s))
    mag = math.sqrt(sum(x * x for x in rate))
    assert abs(mag - EARTH_RATE) <= transport + gyro_err, (mag, rate)
    # the body z axis points down: the Earth rate's vertical component is -Omega sin(lat)
    assert abs(rate[2] + EARTH_RATE * math.sin(lat)) <= transport + gyro_err, rate
    # the route's latitude moves by under 0.02 deg in the 20 s served: gravity by under 1e-5 m/s^2
    g = somigliana_gravity(lat, h)
    fmag = math.sqrt(sum(x * x for x in force))
    assert abs(fmag - g) <= 2 * EARTH_RATE * v + v * v / (R_MIN + h) + accel_err, (fmag, g)
    assert force[2] < -0.99 * g  # specific force up, that is along -z (down) in a level body
    # the mean of the per-message magnitudes too (noise of a 50 ms mean: 9e-6 rad/s, biasing a magnitude by
    # sigma^2/|omega| = 1e-6 rad/s at most: inside the bound)
    mean_mag = sum(math.sqrt(sum(x * x for x in m["rate"])) for _, m in msgs) / n
    assert abs(mean_mag - EARTH_RATE) <= transport + gyro_err + (2e-6 / math.sqrt(0.05)) ** 2 / (EARTH_RATE - transport)
    mean_fmag = sum(math.sqrt(sum(x * x for x in m["specific_force"])) for _, m in msgs) / n
    assert abs(mean_fmag - g) <= 2 * EARTH_RATE * v + v * v / (R_MIN + h) + accel_err


def test_imu_channel_is_the_mean_of_the_recorded_samples(embedded_run):
    """Each 50 ms message of the view is the mean of the recording's per-sample channel (the recorder
    decodes the same frames) over its window, and spans the IMU period times its sample count."""
    assert embedded_run["proc"].returncode == 0, embedded_run["stderr"]
    rec = _mcap(embedded_run["recording"], [IMU_TOPIC])[IMU_TOPIC]
    samples = {}
    for _, data in rec:
        d = json.loads(data)
        samples[d["t_ns"]] = d
    assert len(samples) == 60 * 200  # every sample of the 60 s flight at 200 Hz
    full = 0
    for t, m in embedded_run["client"].messages[IMU_TOPIC]:
        if abs(m["dt_s"] - 0.05) > 1e-12:
            continue  # a window the view had to drop frames from (a busy machine)
        window = [samples[t - k * 5_000_000] for k in range(10)]
        for field in ("rate", "specific_force"):
            want = [sum(s[field][j] for s in window) / 10 for j in range(3)]
            assert m[field] == pytest.approx(want, rel=1e-9, abs=1e-15), (t, field)
        full += 1
    assert full >= 0.9 * len(embedded_run["client"].messages[IMU_TOPIC])


def test_bias_channel_sigma_is_the_root_of_the_navigators_variances(embedded_run):
    """``/nav/bias`` against what the navigator itself published on ``qhil/qhil1/nav/bias`` (the recording
    keeps every sample raw): each sigma the square root of the reported variance, at the same data time;
    the recording's ``/nav/bias`` the same messages; the running calibration estimates no misalignment."""
    from protocols.mcap_schemas import SCHEMAS, from_mcap_json
    from hil.imu_model import grade
    from services.recording.store import RAW_ZENOH_PREFIX
    assert embedded_run["proc"].returncode == 0, embedded_run["stderr"]
    ch = embedded_run["channels"][BIAS_TOPIC]
    assert ch["schemaName"] == "qhil.NavBias" and ch["schema"].encode() == SCHEMAS["qhil.NavBias"][1]
    raw_topic = RAW_ZENOH_PREFIX + "qhil/qhil1/nav/bias"
    rec = _mcap(embedded_run["recording"], [raw_topic, BIAS_TOPIC])
    reported = {}
    for _, data in rec[raw_topic]:
        doc = json.loads(from_mcap_json("qhil.ZenohSample", data)["payload"])
        assert doc["t_ns"] > max(reported, default=-1)  # one message per filter state, in data time
        reported[doc["t_ns"]] = doc
    # at most one a second of data time (with NavStatus), fewer when the core takes the data in longer
    # batches (a loaded machine: one state per batch), the last at the flight's end
    assert 2 <= len(reported) <= 62 and max(reported) >= 59_000_000_000, sorted(reported)
    served = embedded_run["client"].messages.get(BIAS_TOPIC, [])
    assert served, "no /nav/bias message served"
    for lt, m in served:
        doc = reported[lt]  # the same data time
        assert m["t_ns"] == lt == doc["t_ns"]
        for s in ("gyro", "accel"):
            assert m[f"{s}_bias_est"] == doc[f"{s}_bias_est"]
            assert m[f"{s}_bias_sigma"] == [math.sqrt(x) for x in doc[f"{s}_bias_var"]]
        assert m["misalignment_est"] is None and m["misalignment_sigma"] is None
    recorded = {json.loads(d)["t_ns"]: json.loads(d) for _, d in rec[BIAS_TOPIC]}
    assert all(recorded[lt] == m for lt, m in served)  # one topic and schema, live and recorded
    # the filter starts from the datasheet's 1-sigma; 2 Hz of noise-free cold-atom windows tighten it
    g = grade("aviation")
    last = reported[max(reported)]
    assert max(last["gyro_bias_var"]) < g.gyro_bias ** 2 and max(last["accel_bias_var"]) < g.accel_bias ** 2


def test_qhil_run_can_foxglove_serves_the_process_mode_bus(tmp_path):
    """``qhil run --can`` (a router and four service processes) with the view in the run's own process, a
    client of that router.  python-can's ``virtual`` bus is per process, so the navigator gets no IMU here
    and sends no position: the check is the emulators' streams and the run's start reaching Foxglove."""
    port, zport = free_port(), free_port()
    proc = popen(QHIL + ["run", "--can", f"virtual:fg-{port}", "--zenoh", f"tcp/127.0.0.1:{zport}",
                         "--foxglove", f"127.0.0.1:{port}", "--duration", "600", "--speed", "5",
                         "--mavlink", "", "--out", str(tmp_path / "run")],
                 cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    client = FoxgloveClient(port)

    async def session():
        await client.connect(time.monotonic() + 120, alive=lambda: proc.poll() is None)
        await client.pump(lambda: {"/nav/location", "/log"} <= set(client.channels), 30)
        _check_advertised(client)
        await client.subscribe(["/log", "qhil/qhil1/altimeter", "qhil/qhil1/cold_atom/gyro"])
        await client.pump(lambda: len(client.messages.get("qhil/qhil1/altimeter", [])) >= 3
                          and client.messages.get("qhil/qhil1/cold_atom/gyro"), 180)
        await client.ws.close()

    try:
        asyncio.run(session())
    finally:
        out, err = _stop(proc, 120)
    assert len(client.messages.get("qhil/qhil1/altimeter", [])) >= 3, err
    alt = [m["altitude_m"] for _, m in client.messages["qhil/qhil1/altimeter"]]
    assert all(abs(a - ROUTE.altitude_m) < 50.0 for a in alt), alt
    assert any("run started" in m["message"] for _, m in client.messages.get("/log", [])), client.messages.get("/log")
    assert proc.returncode == 0, err


def test_imu_decimator_means_over_the_samples_received():
    """A constant rate and specific force in, the same out, over 50 ms windows on the grid; a lost sample
    shortens its window's span (``dt_s``) and leaves its mean unbiased; a window whose last sample is lost
    goes out when the next window's first sample comes."""
    from protocols.imu_can import ImuSample
    from services.view.foxglove_view import ImuDecimator
    dt = 0.005
    w, f = (7e-5, -2e-5, -5.6e-5), (0.01, -0.02, -9.80)
    dec = ImuDecimator(dt)
    out = []
    for k in range(1, 31):
        if k in (13, 20):  # lost: one inside window 1, the last of window 1
            continue
        status = 0x1 if k == 25 else 0x43 if k == 5 else 0x3  # 25: accelerometer invalid; 5: time not synced
        out += dec.add(ImuSample(k, k * 5_000_000, tuple(x * dt for x in w), tuple(x * dt for x in f), status))
    assert [t for t, _ in out] == [50_000_000, 95_000_000, 150_000_000]
    docs = [json.loads(d) for _, d in out]
    assert [d["status"] for d in docs] == [0x43, 0x3, 0x1]  # validity only where every sample has it
    assert [d["dt_s"] for d in docs] == pytest.approx([0.05, 0.04, 0.05], rel=1e-12)
    for d in docs:
        assert d["rate"] == pytest.approx(w, rel=1e-12) and d["specific_force"] == pytest.approx(f, rel=1e-12)


def test_nav_bias_message_refuses_what_is_not_a_filter_state():
    from services.navigator.derived import nav_bias_doc, nav_bias_message
    good = nav_bias_doc(5, [0.0] * 6, [1e-14] * 3 + [1e-8] * 3)
    t, doc = nav_bias_message(json.dumps(good).encode())
    assert t == 5 and json.loads(doc)["gyro_bias_sigma"] == [1e-7] * 3
    with_mis = nav_bias_doc(5, [0.0] * 6, [1e-14] * 6, [1e-4, 0.0, 0.0], [4e-8, 1e-8, 1e-8])
    assert json.loads(nav_bias_message(json.dumps(with_mis).encode())[1])["misalignment_sigma"] == \
        pytest.approx([2e-4, 1e-4, 1e-4], rel=1e-15)
    for bad in ({**good, "gyro_bias_var": [-1.0, 0.0, 0.0]}, {**good, "accel_bias_est": [0.0, 0.0]},
                {k: v for k, v in good.items() if k != "t_ns"}, {**good, "t_ns": -1}, [1, 2]):
        with pytest.raises(ValueError):
            nav_bias_message(json.dumps(bad).encode())
    with pytest.raises(ValueError):
        nav_bias_message(b"\xff not json")


def test_qhil_view_reads_the_imu_from_the_can_bus_it_is_given():
    """``qhil view --can virtual:NAME`` advertises ``/imu/NAME`` (``qhil.ImuSample``) and ``/nav/bias`` from its
    start, on loopback; SIGINT ends it with 0."""
    zport, wport = free_port(), free_port()
    proc = popen(QHIL + ["view", "--zenoh", f"tcp/127.0.0.1:{zport}", "--zenoh-listen",
                         "--can", "virtual:fgview", "--foxglove", f"127.0.0.1:{wport}", "--max-wall", "60"],
                 cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    client = FoxgloveClient(wport)

    async def session():
        await client.connect(time.monotonic() + 60, alive=lambda: proc.poll() is None)
        await client.pump(lambda: {"/imu/fgview", "/nav/bias"} <= set(client.channels), 30)
        socks = inet_sockets(proc.pid)
        assert not beyond_loopback(socks), socks
        await client.ws.close()

    try:
        asyncio.run(session())
    finally:
        out, err = _stop(proc)
    assert proc.returncode == 0, err
    ch = client.channels["/imu/fgview"]
    assert ch["schemaName"] == "qhil.ImuSample" and ch["schema"].encode() == ms.SCHEMAS["qhil.ImuSample"][1]
    assert client.channels["/nav/bias"]["schemaName"] == "qhil.NavBias"


def test_run_foxglove_refuses_a_non_loopback_address(tmp_path):
    r = subprocess.run(QHIL + ["run", "--foxglove", "0.0.0.0:8765", "--duration", "1", "--mavlink", "",
                               "--out", str(tmp_path)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--foxglove-allow-remote" in r.stderr and "Foxglove live view" not in r.stderr
    r = subprocess.run(QHIL + ["view", "--foxglove", "192.168.1.2:8765", "--max-wall", "1"], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "only loopback" in r.stderr


def test_qhil_view_beside_separate_commands(tmp_path, flight):
    """A router, ``qhil view`` and ``qhil replay REC --zenoh`` (the recorded navigator output and sensors put
    back on Zenoh), each its own process, meeting on tcp/127.0.0.1."""
    zport, wport = free_port(), free_port()
    ep = f"tcp/127.0.0.1:{zport}"
    procs = {}
    client = FoxgloveClient(wport)
    try:
        procs["router"] = popen(QHIL + ["router", "--zenoh", ep], cwd=ROOT, stderr=subprocess.PIPE,
                                text=True)
        assert "listening" in procs["router"].stderr.readline()
        procs["view"] = popen(QHIL + ["view", "--zenoh", ep, "--foxglove", f"127.0.0.1:{wport}"],
                              cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

        async def session():
            await client.connect(time.monotonic() + 60, alive=lambda: procs["view"].poll() is None)
            await client.pump(lambda: {"/nav/location", "/log"} <= set(client.channels), 30)
            _check_advertised(client)
            # the view's own sockets (its WebSocket server, its Zenoh link, the client's connection) on loopback
            socks = inet_sockets(procs["view"].pid)
            assert ("tcp", "127.0.0.1", wport) in socks and not beyond_loopback(socks), socks
            await client.subscribe(["/nav/location", "/log", "qhil/qhil1/cold_atom/accel", "qhil/qhil1/altimeter"])
            await asyncio.sleep(0.5)  # the subscription reaches the server before the replay starts
            procs["replay"] = popen(QHIL + ["replay", str(ROOT / "recordings" / "nominal.mcap"), "--zenoh",
                                            ep, "--speed", "20"],
                                    cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            await client.pump(lambda: procs["replay"].poll() is not None, 120)
            await client.pump(lambda: False, 1.0)  # what was still in flight
            await client.ws.close()

        asyncio.run(session())
        assert procs["replay"].returncode == 0, procs["replay"].stderr.read()
    finally:
        results = {name: _stop(p) for name, p in reversed(list(procs.items()))}
    assert procs["view"].returncode == 0, results["view"][1]
    assert "qhil view: Foxglove WebSocket on ws://127.0.0.1:" in results["view"][1]
    fixes = client.messages.get("/nav/location", [])
    _check_fixes(fixes, flight, 500)  # the recording holds 1200 solutions (120 s at 10 Hz)
    assert client.messages.get("qhil/qhil1/cold_atom/accel") and client.messages.get("qhil/qhil1/altimeter")
    assert any(m["name"] == "navigator" for _, m in client.messages.get("/log", []))


# -- schemas against foxglove-sdk's definitions -----------------------------------------------------

def _sdk_messages(cls):
    """foxglove-sdk's protobuf definition of a message: {full name: DescriptorProto}, and the enums."""
    schema = cls.get_schema()
    assert schema.encoding == "protobuf"
    fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
    msgs, enums = {}, {}
    for f in fds.file:
        for m in f.message_type:
            msgs[f".{f.package}.{m.name}"] = m
            for e in m.enum_type:
                enums[f".{f.package}.{m.name}.{e.name}"] = e
        for e in f.enum_type:
            enums[f".{f.package}.{e.name}"] = e
    return schema.name, msgs, enums


def _compare(json_props: dict, proto, msgs, enums, path: str) -> None:
    from google.protobuf.descriptor_pb2 import FieldDescriptorProto as F
    assert set(json_props) == {f.name for f in proto.field}, path
    numbers = {F.TYPE_DOUBLE, F.TYPE_FLOAT}
    integers = {F.TYPE_INT32, F.TYPE_INT64, F.TYPE_UINT32, F.TYPE_UINT64, F.TYPE_SINT32, F.TYPE_SINT64,
                F.TYPE_FIXED32, F.TYPE_FIXED64, F.TYPE_SFIXED32, F.TYPE_SFIXED64}
    for f in proto.field:
        js, where = json_props[f.name], f"{path}.{f.name}"
        if f.label == F.LABEL_REPEATED:
            assert js["type"] == "array", where
            js = js["items"]
        if f.type in numbers:
            assert js["type"] == "number", where
        elif f.type in integers:
            assert js["type"] == "integer", where
        elif f.type == F.TYPE_STRING:
            assert js["type"] == "string", where
        elif f.type == F.TYPE_BOOL:
            assert js["type"] == "boolean", where
        elif f.type == F.TYPE_ENUM:
            assert [(o["title"], o["const"]) for o in js["oneOf"]] == \
                [(v.name, v.number) for v in enums[f.type_name].value], where
        elif f.type == F.TYPE_MESSAGE and f.type_name == ".google.protobuf.Timestamp":
            assert set(js["properties"]) == {"sec", "nsec"}, where  # Foxglove's JSON time
        elif f.type == F.TYPE_MESSAGE:
            assert js["type"] == "object" and js["title"] == f.type_name.lstrip("."), where
            _compare(js["properties"], msgs[f.type_name], msgs, enums, where)
        else:
            raise AssertionError(f"{where}: protobuf type {f.type} not mapped")


@pytest.mark.parametrize("name", ["LocationFix", "Log"])
def test_foxglove_schemas_match_the_sdk_field_by_field(name):
    import foxglove.messages as fm
    full, msgs, enums = _sdk_messages(getattr(fm, name))
    assert full == f"foxglove.{name}"
    encoding, data = ms.SCHEMAS[full]
    doc = json.loads(data)
    assert encoding == "jsonschema" and doc["title"] == full and doc["type"] == "object"
    _compare(doc["properties"], msgs[f".{full}"], msgs, enums, full)


def test_the_comparison_fails_on_a_drifted_copy():
    """The old hand copy (no heading, velocity, color, metadata) and a wrong type are caught."""
    import foxglove.messages as fm
    full, msgs, enums = _sdk_messages(fm.LocationFix)
    props = json.loads(ms.SCHEMAS[full][1])["properties"]
    old = {k: v for k, v in props.items() if k not in ("heading", "velocity", "color", "metadata")}
    with pytest.raises(AssertionError):
        _compare(old, msgs[f".{full}"], msgs, enums, full)
    with pytest.raises(AssertionError):
        _compare({**props, "latitude": {"type": "string"}}, msgs[f".{full}"], msgs, enums, full)


def test_written_messages_fit_the_sdk_fields():
    """What qhil writes (a solution's LocationFix, a Log line) uses only the SDK's field names, with its enums."""
    import foxglove.messages as fm
    sol = zm.NavSolution(2_000_000_000, math.radians(51.0), math.radians(-1.0), 3000.0, (100.0, 0.0, 0.0),
                         (1.0, 0.0, 0.0, 0.0), 4.0, 3.0, (0.0,) * 3, (0.0,) * 3, 0)
    for cls, doc in ((fm.LocationFix, json.loads(ms.to_location_fix(sol))),
                     (fm.Log, json.loads(ms.to_log(5, "warning", "imu.lost +1", "navigator")))):
        full, msgs, _ = _sdk_messages(cls)
        assert set(doc) <= {f.name for f in msgs[f".{full}"].field}
    assert json.loads(ms.to_log(5, "warning", "x", "n"))["level"] == int(fm.LogLevel.Warning)
    with pytest.raises(Exception):
        ms.to_log(5, "loud", "x", "n")


# -- every Zenoh publication declares its encoding --------------------------------------------------

def test_every_service_publication_declares_its_encoding(tmp_path):
    """One embedded run recorded: the recorder keeps each Zenoh sample's encoding in its channel's metadata."""
    import threading
    from mcap.reader import make_reader
    from services.cli import pipeline
    from services.bus.common import LOCKSTEP, RunOptions
    rec = tmp_path / "run.mcap"
    pipeline.run_embedded(scenario.load("brighton-edinburgh"), RunOptions(speed=LOCKSTEP, duration_s=5.0), None,
                          record=str(rec), stop=threading.Event())
    with open(rec, "rb") as f:
        channels = make_reader(f).get_summary().channels.values()
    seen = {ch.metadata["zenoh_key"]: ch.metadata["zenoh_encoding"] for ch in channels if "zenoh_key" in ch.metadata}
    keys = zm.VehicleKeys("qhil1")
    want = {keys.nav_solution: "application/octet-stream;qhil.NavSolution/1",
            keys.nav_status: "application/json;qhil.NavStatus/1",
            keys.cold_atom_gyro: "application/octet-stream;qhil.ColdAtomMeasurement/1",
            keys.cold_atom_accel: "application/octet-stream;qhil.ColdAtomMeasurement/1",
            keys.altimeter: "application/octet-stream;qhil.AltimeterSample/1",
            keys.clock_start: "application/json", "qhil/qhil1/nav/bias": "application/json;qhil.NavBias/1"}
    for key, enc in want.items():
        assert seen.get(key) == enc, (key, seen.get(key))
    assert "zenoh/bytes" not in seen.values(), seen  # Zenoh's default: a publication that declared nothing
