"""Recordings that play right (issue 13, item 2), and truth on the bus.

One ``qhil run --record`` (embedded, lockstep: far faster than real time) is read back with the
``mcap`` package's own reader (not qhil's):

- its MCAP log time is scenario time: the IMU channel's log times are the IMU's time tags,
  k / rate for k = 1 .. duration x rate, so the recording spans the scenario's duration however fast
  it ran; the receipt wall clock is the publish time, inside the run's wall-clock window; the
  metadata says which is which;
- the decoded IMU channel (``qhil.ImuSample``) over the straight, level flight: the mean rate is
  Earth rate plus transport rate (and the attitude's own rate, both from the recorded truth) in body
  axes, the mean specific force is WGS-84 normal gravity at the position (Somigliana, written out
  here, not taken from ``hil.earth``) plus the Coriolis and transport terms, to a tolerance of four
  sigma of the aviation-grade IMU's errors (:data:`hil.imu_model.GRADES`: bias, scale factor,
  non-orthogonality, white noise averaged over the stretch);
- every channel's messages validate against its schema; the Foxglove schemas match foxglove-sdk's
  definitions field by field (the helper of ``tests/test_foxglove_view.py``);
- ``/log`` (``foxglove.Log``) holds the navigator's status lines (one per change of its flags) and the
  emulators' ends of stream;
- truth is recorded (``qhil/<v>/truth``, ``/truth/location``) and the navigator ignores it: its
  output is what the core gives from the sensor inputs alone (``replay --check``), and no input counter
  of its gate names truth;
- ``--log-time receipt`` gives the old convention (log time = receipt wall clock), and the golden
  recordings, made before the metadata said, still read as that.

The live view (a Foxglove WebSocket client, as in ``tests/test_foxglove_view.py``) serves the truth
and the horizontal error against it, each below three times the navigator's own 1-sigma.
"""
from __future__ import annotations

import asyncio
import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from hil import scenario
from hil.imu_model import GRADES, increment_sigma
from procs import popen
from protocols import zenoh_messages as zm

ROOT = Path(__file__).resolve().parents[1]
QHIL = [sys.executable, "-m", "services.cli.app"]
DURATION_S = 20
SEED = 1
SCENARIO = scenario.load("brighton-edinburgh")
RATE_HZ = SCENARIO.imu.rate_hz
DT_NS = round(1e9 / RATE_HZ)
STRETCH_S = (2.0, float(DURATION_S))
"""The straight, level stretch the IMU means are taken over (s of scenario time)."""

# WGS-84 (NIMA TR8350.2), written out here so the check does not lean on hil.earth
OMEGA_IE = 7.292115e-5          # rad/s
A = 6378137.0                   # m
F = 1 / 298.257223563
E2 = F * (2 - F)
GAMMA_E = 9.7803253359          # m/s^2, normal gravity at the equator
K_SOM = 0.00193185265241        # Somigliana's constant
M_GRAV = 0.00344978650684       # omega^2 a^2 b / GM


def normal_gravity(lat: float, h: float) -> float:
    s2 = math.sin(lat) ** 2
    g0 = GAMMA_E * (1 + K_SOM * s2) / math.sqrt(1 - E2 * s2)
    return g0 * (1 - 2 * h / A * (1 + F + M_GRAV - 2 * F * s2) + 3 * h * h / (A * A))


def radii(lat: float) -> tuple[float, float]:
    d = 1 - E2 * math.sin(lat) ** 2
    return A * (1 - E2) / d ** 1.5, A / math.sqrt(d)


def dcm_nb(q) -> np.ndarray:
    """C_b^n of q_nb = (w, x, y, z)."""
    w, x, y, z = q
    return np.array([[w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z]])


def read_mcap(path: Path):
    """(summary, {name: metadata}, {topic: [(log_time, publish_time, JSON)]}) by the mcap package's reader."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        msgs: dict[str, list] = {}
        for _, ch, m in reader.iter_messages(log_time_order=False):
            msgs.setdefault(ch.topic, []).append((m.log_time, m.publish_time, json.loads(m.data)))
    return summary, meta, msgs


def ns(doc) -> int:
    return doc["timestamp"]["sec"] * 1_000_000_000 + doc["timestamp"]["nsec"]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("timeline")
    path = out / "run.mcap"
    wall0 = time.time_ns()
    p = subprocess.run(QHIL + ["run", "--duration", str(DURATION_S), "--seed", str(SEED), "--mavlink", "",
                               "--out", str(out / "run"), "--record", str(path)],
                       cwd=ROOT, capture_output=True, text=True, timeout=600)
    wall1 = time.time_ns()
    assert p.returncode == 0, p.stderr
    summary, meta, msgs = read_mcap(path)
    return {"path": path, "summary": summary, "meta": meta, "msgs": msgs, "wall": (wall0, wall1)}


def test_log_time_is_scenario_time_and_spans_the_duration(run):
    meta, msgs, st = run["meta"]["qhil"], run["msgs"], run["summary"].statistics
    assert meta["log_time"] == "scenario" and meta["publish_time"] == "receipt"
    n = DURATION_S * int(RATE_HZ)
    imu = msgs["/imu/virtual"]
    assert len(imu) == n == len(msgs["/can/virtual"])
    # the IMU's k-th increment ends at k / rate: its log time
    assert sorted(lt for lt, _, _ in imu) == [k * DT_NS for k in range(1, n + 1)]
    assert all(lt == ns(d) == d["t_ns"] for lt, _, d in imu)
    assert sorted(lt for lt, _, _ in msgs["/can/virtual"]) == [k * DT_NS for k in range(1, n + 1)]
    # the file spans the flight: from its start (clock messages at 0, or the first increment's end)
    # to its end, the last increment's time tag
    assert st.message_end_time == DURATION_S * 1_000_000_000
    assert 0 <= st.message_start_time <= DT_NS
    span = st.message_end_time - st.message_start_time
    assert DURATION_S * 1e9 - DT_NS <= span <= DURATION_S * 1e9
    # every message's log time is its own timestamp (scenario time); the receipt wall clock is the
    # publish time, inside the run's wall-clock window, and much shorter than the flight (lockstep)
    wall0, wall1 = run["wall"]
    pubs = []
    for topic, ms in msgs.items():
        for lt, pt, d in ms:
            if "timestamp" in d:
                assert lt == ns(d), topic
            assert wall0 <= pt <= wall1, topic
            pubs.append(pt)
    assert max(pubs) - min(pubs) < span


def test_imu_channel_is_earth_rate_and_gravity_in_body_axes(run):
    msgs = run["msgs"]
    t0, t1 = (int(x * 1e9) for x in STRETCH_S)
    imu = [d for lt, _, d in msgs["/imu/virtual"] if t0 < lt <= t1]
    n = len(imu)
    assert n == (t1 - t0) // DT_NS
    assert all(d["dt_s"] == 1 / RATE_HZ and d["status"] == 3 for d in imu)
    rate = np.array([d["rate"] for d in imu])
    force = np.array([d["specific_force"] for d in imu])
    # the same samples as the raw frames carry, decoded here with the ICD's own decoder
    import base64
    from protocols import imu_can
    raw = {s.t_ns: s for s in (imu_can.decode_fd(base64.b64decode(d["data"])) for _, _, d in msgs["/can/virtual"])}
    assert np.allclose(rate, np.array([raw[d["t_ns"]].dtheta for d in imu]) * RATE_HZ, rtol=1e-12, atol=0)
    assert np.allclose(force, np.array([raw[d["t_ns"]].dv for d in imu]) * RATE_HZ, rtol=1e-12, atol=0)
    assert [raw[d["t_ns"]].seq for d in imu] == [d["seq"] for d in imu]
    mean_rate, mean_force = rate.mean(axis=0), force.mean(axis=0)

    truth = sorted((d for _, _, d in msgs[zm.key_truth("qhil1")] if t0 <= d["t_ns"] <= t1), key=lambda d: d["t_ns"])
    assert truth[0]["t_ns"] == t0 and truth[-1]["t_ns"] == t1 and len(truth) == 2 * (t1 - t0) // 10**9 + 1
    # straight and level: roll and pitch zero, constant speed at 3000 m
    for d in truth:
        w, x, y, z = d["quat_nb"]
        assert abs(math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))) < 1e-9
        assert abs(math.asin(2 * (w * y - z * x))) < 1e-9
        assert abs(d["alt_m"] - 3000.0) < 1e-6
    # expected body rate and specific force at each truth epoch (w_ib^b = C_n^b (w_ie^n + w_en^n) + w_nb^b,
    # f^b = C_n^b (dv/dt - g^n + (2 w_ie^n + w_en^n) x v^n)); w_nb^b and dv/dt from the truth itself
    exp_rate, exp_force = [], []
    for d in truth:
        lat, h = d["lat_rad"], d["alt_m"]
        vn, ve, vd = d["vel_ned"]
        rn, re = radii(lat)
        w_ie = OMEGA_IE * np.array([math.cos(lat), 0.0, -math.sin(lat)])
        w_en = np.array([ve / (re + h), -vn / (rn + h), -ve * math.tan(lat) / (re + h)])
        c_bn = dcm_nb(d["quat_nb"]).T
        g = np.array([0.0, 0.0, normal_gravity(lat, h)])
        exp_rate.append(c_bn @ (w_ie + w_en))
        exp_force.append(c_bn @ (-g + np.cross(2 * w_ie + w_en, [vn, ve, vd])))
    trap = lambda v: (np.sum(v, axis=0) - 0.5 * (v[0] + v[-1])) / (len(v) - 1)  # noqa: E731 (mean over the stretch)
    T = (t1 - t0) * 1e-9
    qa, qb = np.array(truth[0]["quat_nb"]), np.array(truth[-1]["quat_nb"])
    # the attitude's own rate over the stretch: the rotation q_a^-1 q_b in body axes, over T
    wa, va = qa[0], -qa[1:]
    dq_w = wa * qb[0] - va @ qb[1:]
    dq_v = wa * qb[1:] + qb[0] * va + np.cross(va, qb[1:])
    w_nb = 2 * math.atan2(np.linalg.norm(dq_v), dq_w) * dq_v / max(np.linalg.norm(dq_v), 1e-300) / T
    dvdt = (np.array(truth[-1]["vel_ned"]) - np.array(truth[0]["vel_ned"])) / T
    c_mid = dcm_nb(truth[len(truth) // 2]["quat_nb"]).T
    want_rate = trap(np.array(exp_rate)) + w_nb
    want_force = trap(np.array(exp_force)) + c_mid @ dvdt

    # tolerance: four sigma of the IMU grade's errors (per axis), white noise averaged over n samples
    g = GRADES[SCENARIO.imu.grade]
    s_th, s_dv = increment_sigma(g, SCENARIO.imu.noise_convention, 1 / RATE_HZ)
    w_mag, f_mag = np.linalg.norm(want_rate), np.linalg.norm(want_force)
    tol_rate = 4 * math.sqrt(g.gyro_bias ** 2 + (g.gyro_scale * w_mag) ** 2 + 2 * (g.gyro_nonorthogonality * w_mag) ** 2
                             + (s_th * RATE_HZ) ** 2 / n)
    tol_force = 4 * math.sqrt(g.accel_bias ** 2 + (g.accel_scale * f_mag) ** 2
                              + 2 * (g.accel_nonorthogonality * f_mag) ** 2 + (s_dv * RATE_HZ) ** 2 / n)
    assert tol_rate < 0.05 * OMEGA_IE and tol_force < 2e-3  # tight enough to see transport rate and Coriolis
    print(f"IMU over {T:.0f} s: rate {mean_rate} rad/s (want {want_rate}, tol {tol_rate:.2e}); "
          f"force {mean_force} m/s^2 (want {want_force}, tol {tol_force:.2e})")
    assert np.all(np.abs(mean_rate - want_rate) < tol_rate), (mean_rate - want_rate, tol_rate)
    assert np.all(np.abs(mean_force - want_force) < tol_force), (mean_force - want_force, tol_force)
    # Earth rate itself: the measured mean rate back in NED, less transport and attitude rates, is
    # 7.292115e-5 rad/s about the Earth's axis (cos L, 0, -sin L)
    mid = truth[len(truth) // 2]
    lat, h = mid["lat_rad"], mid["alt_m"]
    rn, re = radii(lat)
    vn, ve, _ = mid["vel_ned"]
    w_en = np.array([ve / (re + h), -vn / (rn + h), -ve * math.tan(lat) / (re + h)])
    c_nb_mid = c_mid.T  # body to NED
    earth = c_nb_mid @ (mean_rate - w_nb) - w_en
    assert abs(np.linalg.norm(earth) - OMEGA_IE) < tol_rate * math.sqrt(3)
    assert np.allclose(earth / np.linalg.norm(earth), [math.cos(lat), 0, -math.sin(lat)], atol=tol_rate * 2 / OMEGA_IE)
    # and gravity: the down component of the mean specific force in NED, less the Coriolis and
    # transport terms, is minus normal gravity at the position
    cor = np.cross(2 * OMEGA_IE * np.array([math.cos(lat), 0, -math.sin(lat)]) + w_en, mid["vel_ned"])
    assert abs((c_nb_mid @ mean_force - cor)[2] + normal_gravity(lat, h)) < tol_force


def test_every_channel_validates_against_its_schema(run):
    from test_foxglove_view import _compare, _sdk_messages
    from test_protocols_mcap import validate
    import foxglove.messages as fm
    summary, msgs = run["summary"], run["msgs"]
    by_topic = {ch.topic: summary.schemas[ch.schema_id] for ch in summary.channels.values()}
    assert {"/imu/virtual": "qhil.ImuSample", "/log": "foxglove.Log", "/nav/location": "foxglove.LocationFix",
            "/truth/location": "foxglove.LocationFix", "/nav/error": "qhil.NavError",
            "/can/virtual": "qhil.CanFrame"}.items() <= {t: s.name for t, s in by_topic.items()}.items()
    for topic, sch in by_topic.items():
        assert sch.encoding == "jsonschema", topic
        doc = json.loads(sch.data)
        if sch.name.startswith("foxglove."):
            full, sdk, enums = _sdk_messages(getattr(fm, sch.name.split(".", 1)[1]))
            assert full == sch.name
            _compare(doc["properties"], sdk[f".{full}"], sdk, enums, full)
            fields = {f.name for f in sdk[f".{full}"].field}
        for _, _, m in msgs[topic][:400] + msgs[topic][-50:]:
            validate(m, doc, topic)
            if sch.name.startswith("foxglove."):
                assert set(m) <= fields, topic


def test_log_channel_holds_the_navigator_status_lines(run):
    msgs = run["msgs"]
    logs = [d for _, _, d in msgs["/log"]]
    status = sorted((d for _, _, d in msgs[zm.key_nav_status("qhil1")]), key=lambda d: d["t_ns"])
    changes = [s for i, s in enumerate(status) if i == 0 or (s["flags"], s["text"]) != (status[i - 1]["flags"],
                                                                                         status[i - 1]["text"])]
    nav = [d for d in logs if d["name"] == "navigator" and d["message"].startswith("flags ")]
    assert [ns(d) for d in nav] == [s["t_ns"] for s in changes] and len(nav) >= 2
    assert any("SOLUTION_VALID" in d["message"] and d["level"] == 2 for d in nav)  # INFO
    assert any(d["message"].startswith("run started") for d in logs)
    ends = {d["name"] for d in logs if d["message"].startswith("end of stream")}
    assert ends == {"imu-emulator", "cold-atom-emulator", "altimeter-emulator"}


def test_truth_is_recorded_and_never_reaches_the_navigator(run):
    from services.recording import store as recording, replayer
    msgs = run["msgs"]
    truth = msgs[zm.key_truth("qhil1")]
    assert len(truth) == 2 * DURATION_S  # 2 Hz
    fixes = msgs["/truth/location"]
    assert len(fixes) == len(truth) and all(f["frame_id"] == "truth" for _, _, f in fixes)
    # published with its declared encoding (services.bus.common.zenoh_encoding), kept in the channel's metadata
    enc = {ch.metadata.get("zenoh_key"): ch.metadata.get("zenoh_encoding") for ch in run["summary"].channels.values()}
    assert enc[zm.key_truth("qhil1")] == "application/octet-stream;qhil.TruthSample/1"
    from hil.flight import Flight
    flight = Flight(SCENARIO, DURATION_S)
    t = np.array([d["t_ns"] for _, _, d in truth])
    s = flight.trajectory.state(t * 1e-9)
    assert np.allclose([d["lat_rad"] for _, _, d in truth], s["lat"], atol=1e-12, rtol=0)
    assert np.allclose([d["lon_rad"] for _, _, d in truth], s["lon"], atol=1e-12, rtol=0)
    # the navigator's output is the core's from the sensor inputs alone; its gate counts no truth stream
    res = replayer.check(run["path"])
    assert res.passed and res.n_compared == DURATION_S * 10
    last = msgs[zm.key_nav_status("qhil1")][-1][2]
    assert not any("truth" in k for k in last["counters"])
    rec = recording.read(run["path"])
    assert rec.log_time == "scenario" and rec.source_at == 1 and rec.receipt_at == 2


def test_receipt_log_time_is_the_old_convention_and_goldens_still_read(tmp_path):
    import threading
    from services.cli import pipeline
    from services.recording import store as recording, replayer
    from services.bus.common import LOCKSTEP, RunOptions
    path = tmp_path / "receipt.mcap"
    wall0 = time.time_ns()
    pipeline.run_embedded(SCENARIO, RunOptions(speed=LOCKSTEP, duration_s=3.0), None, record=str(path),
                          stop=threading.Event(), log_time="receipt")
    _, meta, msgs = read_mcap(path)
    assert meta["qhil"]["log_time"] == "receipt" and meta["qhil"]["publish_time"] == "scenario"
    imu = msgs["/imu/virtual"]
    assert [pt for _, pt, _ in imu] == [k * DT_NS for k in range(1, 3 * int(RATE_HZ) + 1)]
    assert all(wall0 <= lt <= time.time_ns() for lt, _, _ in imu)
    rec = recording.read(path)
    assert rec.log_time == "receipt" and rec.source_at == 2
    assert [s for s, _, _ in rec.timed("/imu/virtual")] == [pt for _, pt, _ in imu]
    assert replayer.check(path, rec=rec).passed
    golden = recording.read(ROOT / "recordings" / "nominal.mcap")
    assert "log_time" not in golden.metadata["qhil"] and golden.log_time == "receipt"


def test_live_view_shows_truth_and_an_error_within_the_navigators_sigma(tmp_path):
    from test_foxglove_view import FoxgloveClient, _stop, free_port, on_route
    port = free_port()
    proc = popen(QHIL + ["run", "--foxglove", f"127.0.0.1:{port}", "--duration", "30", "--speed", "6",
                         "--mavlink", "", "--out", str(tmp_path / "run")],
                 cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    client = FoxgloveClient(port)
    topics = ["/truth/location", "/nav/error", "/nav/location"]

    async def session():
        await client.connect(time.monotonic() + 120, alive=lambda: proc.poll() is None)
        await client.pump(lambda: set(topics) <= set(client.channels), 30)
        assert client.channels["/nav/error"]["schemaName"] == "qhil.NavError"
        await client.subscribe(topics)
        await client.pump(lambda: len(client.messages.get("/nav/error", [])) >= 40, 120)
        await client.ws.close()

    try:
        asyncio.run(session())
    finally:
        _, err = _stop(proc, 120)
    assert proc.returncode == 0, err
    truth = client.messages.get("/truth/location", [])
    errors = client.messages.get("/nav/error", [])
    assert len(truth) >= 40 and len(errors) >= 40, (len(truth), len(errors), err)
    from hil.flight import Flight
    flight = Flight(SCENARIO, 30.0)
    for lt, fix in truth:
        assert fix["frame_id"] == "truth" and lt == ns(fix) and on_route(fix["latitude"], fix["longitude"])
        s = flight.trajectory.state(lt * 1e-9)
        assert abs(math.radians(fix["latitude"]) - s["lat"][0]) < 1e-12
    # the error is the solution against the truth: recomputed from the served fixes where both are at one epoch
    nav = {ns(f): f for _, f in client.messages.get("/nav/location", [])}
    tru = {ns(f): f for _, f in truth}
    both = 0
    for lt, e in errors:
        assert lt == e["t_ns"] == ns(e)
        if lt in nav and lt in tru:
            rn, re = radii(math.radians(tru[lt]["latitude"]))
            dn = math.radians(nav[lt]["latitude"] - tru[lt]["latitude"]) * (rn + tru[lt]["altitude"])
            de = (math.radians(nav[lt]["longitude"] - tru[lt]["longitude"]) * (re + tru[lt]["altitude"])
                  * math.cos(math.radians(tru[lt]["latitude"])))
            assert abs(math.hypot(dn, de) - e["horizontal_error_m"]) < 1e-6
            both += 1
    assert both >= 10
    # below three times the navigator's own 1-sigma: the accuracy in force at an epoch is the one of the
    # navigator's next once-a-second refresh (it steps up at each), so take the largest within 1 s after
    sig = sorted((e["t_ns"], e["horiz_accuracy_m"]) for _, e in errors)
    for _, e in errors:
        bound = 3 * max(s for t, s in sig if e["t_ns"] <= t <= e["t_ns"] + 1_000_000_000)
        assert e["horizontal_error_m"] < bound, (e, bound)


def test_bless_recomputes_the_error_against_truth(run, tmp_path):
    """After an intended change, bless gives ``/nav/error`` the new solutions' error against the recorded truth."""
    import shutil
    from services.recording import replayer
    path = tmp_path / "blessed.mcap"
    shutil.copy(run["path"], path)
    res = replayer.bless(path, gyro_bias_walk=1e-6)
    assert res.max_position_m > 1e-6  # the change moved the solutions
    _, _, before = read_mcap(run["path"])
    _, _, after = read_mcap(path)
    sols = {d["t_ns"]: d for _, _, d in after[zm.key_nav_solution("qhil1")]}
    truth = {d["t_ns"]: d for _, _, d in after[zm.key_truth("qhil1")]}
    assert len(after["/nav/error"]) == len(before["/nav/error"]) >= 2 * DURATION_S - 1
    moved = 0
    for (_, _, e), (_, _, e0) in zip(after["/nav/error"], before["/nav/error"]):
        s, tr = sols[e["t_ns"]], truth[e["t_ns"]]
        rn, re = radii(tr["lat_rad"])
        dn = (s["lat_rad"] - tr["lat_rad"]) * (rn + tr["alt_m"])
        de = (s["lon_rad"] - tr["lon_rad"]) * (re + tr["alt_m"]) * math.cos(tr["lat_rad"])
        assert abs(math.hypot(dn, de) - e["horizontal_error_m"]) < 1e-9
        moved += e != e0
    assert moved > 0


@pytest.mark.parametrize("which", ["new", "golden"])
def test_bus_replay_paces_by_scenario_time_in_either_convention(run, which):
    """``replay_to_buses`` paces by each message's source time: the log time of a new recording, the publish
    time of a golden one.  Paced by the receipt clock instead, the replay would take the recording's wall
    span / speed (a few seconds of lockstep / speed), not its flight / speed."""
    import threading
    from services.recording import store as recording, replayer
    from services.bus.connections import open_zenoh
    path = run["path"] if which == "new" else ROOT / "recordings" / "nominal.mcap"
    rec = recording.read(path)
    flight_s = (DURATION_S if which == "new" else 120.0)
    speed = flight_s / 1.0  # one second of wall clock
    got: list[int] = []
    with open_zenoh(None, True) as session:
        sub = session.declare_subscriber("qhil/qhil1/altimeter", lambda s: got.append(len(got)))
        stats = replayer.replay_to_buses(rec, speed, session=session, inputs_only=True, stop=threading.Event())
        time.sleep(0.2)
        sub.undeclare()
    n_alt = len(rec.of_topic(zm.key_altimeter("qhil1")))
    assert len(got) == n_alt == stats.sent[zm.key_altimeter("qhil1")] > 0
    assert 0.85 <= stats.wall_s <= 3.0, stats.wall_s
    assert "/imu/virtual" not in stats.sent and "/log" not in stats.sent  # derived channels stay off the buses
