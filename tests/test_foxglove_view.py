"""The live view in Foxglove (issue 13, item 1): a real WebSocket client speaking Foxglove's protocol.

- ``qhil run --foxglove 127.0.0.1:PORT`` (embedded): the client connects, reads the server's
  advertise, subscribes to ``/nav/location`` and decodes binary message data (opcode 1, u32
  subscription id, u64 log time ns, payload): positions on the Brighton-Edinburgh route, each within
  10 m of the flight's truth at its own time.
- ``qhil run --can --foxglove`` (services as processes; the view a client of their router): the
  emulators' streams reach Foxglove.
- ``qhil view`` as its own process beside a ``qhil router`` and a ``qhil replay`` of a golden
  recording onto Zenoh (separate commands, Zenoh over tcp/127.0.0.1): the same positions reach
  Foxglove, with the cold-atom windows and the altimeter.
- The ``foxglove.LocationFix`` and ``foxglove.Log`` JSON schemas of the recordings and of the view
  match foxglove-sdk's own definitions field by field (names, types, enum values, nested messages).
- Every Zenoh publication of the services declares its encoding with the schema name.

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
from test_loopback_only import beyond_loopback, inet_sockets

ROOT = Path(__file__).resolve().parents[1]
QHIL = [sys.executable, "-m", "services.cli"]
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
    want = {"/nav/location": "foxglove.LocationFix", "/log": "foxglove.Log",
            keys.nav_solution: "qhil.NavSolution", keys.nav_status: "qhil.NavStatus",
            keys.cold_atom_gyro: "qhil.ColdAtomMeasurement", keys.cold_atom_accel: "qhil.ColdAtomMeasurement",
            keys.altimeter: "qhil.AltimeterSample"}
    for topic, name in want.items():
        ch = client.channels[topic]
        assert ch["schemaName"] == name and ch["encoding"] == "json" and ch["schemaEncoding"] == "jsonschema"
        assert ch["schema"].encode() == ms.SCHEMAS[name][1]  # the recordings' schema, byte for byte


LAYOUT = ROOT / "services" / "foxglove-layout.json"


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
    if proc.poll() is None:
        proc.send_signal(2)  # SIGINT: a clean stop
    try:
        return proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.communicate()


def test_qhil_run_foxglove_serves_positions_on_the_route(tmp_path, flight):
    port = free_port()
    proc = subprocess.Popen(QHIL + ["run", "--foxglove", f"127.0.0.1:{port}", "--duration", "60", "--speed", "8",
                                    "--mavlink", "", "--out", str(tmp_path / "run")],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    client = FoxgloveClient(port)

    async def session():
        await client.connect(time.monotonic() + 120, alive=lambda: proc.poll() is None)
        await client.pump(lambda: {"/nav/location", "/log"} <= set(client.channels), 30)
        _check_advertised(client)
        # the layout reads only what the view serves (truth: only when something publishes it)
        assert layout_topics() - {"/truth/location"} <= set(client.channels)
        await client.subscribe(["/nav/location", "/log", "qhil/qhil1/cold_atom/gyro", "qhil/qhil1/altimeter"])
        # until the run ends (the server goes with it) or enough has come
        await client.pump(lambda: len(client.messages.get("/nav/location", [])) >= 200, 120)
        await client.ws.close()

    try:
        asyncio.run(session())
    finally:
        out, err = _stop(proc, 120)
    assert client.server_info is not None and client.ws.subprotocol == "foxglove.sdk.v1"
    assert proc.returncode == 0, err
    assert "Foxglove live view on ws://127.0.0.1:" in err
    _check_fixes(client.messages.get("/nav/location", []), flight, 50)
    windows = client.messages.get("qhil/qhil1/cold_atom/gyro", [])
    assert windows and all(w["t1_ns"] > w["t0_ns"] and lt == w["t1_ns"] for lt, w in windows)
    assert client.messages.get("qhil/qhil1/altimeter")
    logs = client.messages.get("/log", [])
    assert any(m["name"] == "navigator" and "SOLUTION_VALID" in m["message"] for _, m in logs), logs


def test_qhil_run_can_foxglove_serves_the_process_mode_bus(tmp_path):
    """``qhil run --can`` (a router and four service processes) with the view in the run's own process, a
    client of that router.  python-can's ``virtual`` bus is per process, so the navigator gets no IMU here
    and sends no position: the check is the emulators' streams and the run's start reaching Foxglove."""
    port, zport = free_port(), free_port()
    proc = subprocess.Popen(QHIL + ["run", "--can", f"virtual:fg-{port}", "--zenoh", f"tcp/127.0.0.1:{zport}",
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
        procs["router"] = subprocess.Popen(QHIL + ["router", "--zenoh", ep], cwd=ROOT, stderr=subprocess.PIPE,
                                           text=True)
        assert "listening" in procs["router"].stderr.readline()
        procs["view"] = subprocess.Popen(QHIL + ["view", "--zenoh", ep, "--foxglove", f"127.0.0.1:{wport}"],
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
            procs["replay"] = subprocess.Popen(QHIL + ["replay", str(ROOT / "recordings" / "nominal.mcap"), "--zenoh",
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
    from services import pipeline
    from services.common import LOCKSTEP, RunOptions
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
            keys.clock_start: "application/json"}
    for key, enc in want.items():
        assert seen.get(key) == enc, (key, seen.get(key))
    assert "zenoh/bytes" not in seen.values(), seen  # Zenoh's default: a publication that declared nothing
