"""Golden recordings: each replays through the current navigator core within tolerance, holds what its
scenario implies, reads with the non-seeking MCAP StreamReader, and goes back onto the buses.

Expected message counts come from the scenario rates and the regeneration
commands in recordings/README.md (200 Hz IMU, 2 Hz cold-atom windows per
sensor, 10 Hz altimeter, 10 Hz solutions; the fault periods), never from a
recording's own output.
"""
from __future__ import annotations

import json
import math
import shutil
import threading
from pathlib import Path

import can
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from protocols import mcap_schemas as ms
from services.recording import store as recording, replayer

from bounds import CROSS_MACHINE_ROUNDOFF
from test_protocols_mcap import validate

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "recordings"

# name: (flight seconds, framing, drop_every, corrupt_every), as in recordings/regenerate.sh
GOLDENS = {
    "nominal": (120.0, "fd", 0, 0),
    "imu-faults": (60.0, "fd", 97, 89),
    "turn-out-of-range": (80.0, "fd", 0, 0),
    "calibration": (60.0, "classic", 0, 0),
    "estimator": (90.0, "fd", 0, 0),
}
IMU_HZ, COLD_ATOM_HZ, ALT_HZ, SOLUTION_HZ = 200, 2, 10, 10


@pytest.fixture(scope="module")
def recordings():
    return {name: recording.read(GOLDEN / f"{name}.mcap") for name in GOLDENS}


@pytest.mark.parametrize("name", sorted(GOLDENS))
def test_golden_is_small(name) -> None:
    assert (GOLDEN / f"{name}.mcap").stat().st_size <= 5 * 1024 * 1024


@pytest.mark.parametrize("name", sorted(GOLDENS))
def test_golden_replays_within_tolerance(name, recordings) -> None:
    # To roundoff: the replay runs the same core over the same inputs, so on the machine type that recorded
    # the goldens it reproduces every solution to the last bit, and on another CPU within a few ULPs
    # (bounds.CROSS_MACHINE_ROUNDOFF says how the bound is derived); the replayer's own tolerances (1e-4 m)
    # would let a change of 1e-6 m pass.  An intended numerical change re-blesses the goldens
    # (recordings/README.md).
    result = replayer.check(GOLDEN / f"{name}.mcap", tolerances=CROSS_MACHINE_ROUNDOFF, rec=recordings[name])
    assert result.passed, result.text()
    duration = GOLDENS[name][0]
    assert result.n_compared == duration * SOLUTION_HZ


@pytest.mark.parametrize("name", sorted(GOLDENS))
def test_golden_holds_what_its_scenario_implies(name, recordings) -> None:
    duration, framing, drop, corrupt = GOLDENS[name]
    rec = recordings[name]
    n = int(duration * IMU_HZ)
    topics = rec.topics()
    frames = n - (n // drop if drop else 0)
    assert topics["/can/virtual"] == frames * (6 if framing == "classic" else 1)
    assert topics["qhil/qhil1/cold_atom/gyro"] == topics["qhil/qhil1/cold_atom/accel"] == duration * COLD_ATOM_HZ
    assert topics["qhil/qhil1/altimeter"] == duration * ALT_HZ
    assert topics["qhil/qhil1/nav/solution"] == topics["/nav/location"] == duration * SOLUTION_HZ
    # ATTITUDE_QUATERNION, ATTITUDE, GLOBAL_POSITION_INT, ESTIMATOR_STATUS per solution; HEARTBEAT and
    # SYS_STATUS once per second of data plus once at the end
    mav = [json.loads(d)["name"] for _, _, d in rec.of_topic("/mavlink")]
    assert mav.count("GLOBAL_POSITION_INT") == duration * SOLUTION_HZ
    assert mav.count("HEARTBEAT") == mav.count("SYS_STATUS") == duration + 2
    info = replayer.run_info(rec)
    inputs = replayer.decode_inputs(rec, info)
    both = (n // math.lcm(drop, corrupt)) if drop and corrupt else 0
    corrupted = (n // corrupt - both) if corrupt else 0
    dropped = n // drop if drop else 0
    assert inputs.counters["imu.received"] == n - dropped - corrupted
    assert inputs.counters.get("imu.lost", 0) == dropped + corrupted
    assert inputs.counters.get("imu.rejected.crc", 0) == corrupted
    faults = json.loads(rec.metadata["qhil"]["faults"])  # newer recordings: every fault kind, imu_ prefixed
    assert (faults.get("drop_every", faults.get("imu_drop_every")),
            faults.get("corrupt_every", faults.get("imu_corrupt_every"))) == (drop, corrupt)


def test_turn_makes_null_windows(recordings) -> None:
    """60 deg in 30 s (0.035 rad/s) is beyond the gyro range (0.01 rad/s): windows inside the turn are null."""
    rec = recordings["turn-out-of-range"]
    gyro = [ms.from_mcap_json("qhil.ColdAtomMeasurement", d) for _, _, d in rec.of_topic("qhil/qhil1/cold_atom/gyro")]
    null = [m for m in gyro if not m.valid]
    assert null, "no null gyro windows"
    assert all(25e9 - 1e9 <= m.t0_ns and m.t1_ns <= 55e9 + 1e9 for m in null)
    # the windows wholly inside the steady part of the turn (bank rolled in) are null
    assert sum(1 for m in gyro if 30e9 <= m.t0_ns and m.t1_ns <= 50e9 and not m.valid) >= 35


@pytest.mark.parametrize("changes", [{"gyro_bias_walk": 1e-7}, {"calibration": "none"}, {"accel_bias_walk": 1e-5}])
def test_changed_navigator_fails_the_check(changes, recordings) -> None:
    result = replayer.check(GOLDEN / "nominal.mcap", rec=recordings["nominal"], **changes)
    assert not result.passed, result.text()


def test_check_exit_codes(tmp_path, capsys) -> None:
    from services.cli.app import main
    assert main(["replay", str(GOLDEN / "imu-faults.mcap"), "--check"]) == 0
    assert main(["replay", str(GOLDEN / "imu-faults.mcap"), "--check", "--nav-set", "gyro_bias_walk=1e-7"]) == 1
    out = capsys.readouterr().out
    assert "PASS" in out and "FAIL" in out and "max position difference" in out


def test_bless_rewrites_the_solutions(tmp_path) -> None:
    src = tmp_path / "faults.mcap"
    shutil.copy(GOLDEN / "imu-faults.mcap", src)
    before = replayer.check(src, gyro_bias_walk=1e-7)
    assert not before.passed
    replayer.bless(src, gyro_bias_walk=1e-7)
    rec = recording.read(src)
    assert "blessed" in rec.metadata
    assert float(rec.metadata["blessed"]["max_position_m"]) == pytest.approx(before.max_position_m)
    after = replayer.check(src, rec=rec)          # the new setting now lives in the scenario metadata
    assert after.passed, after.text()
    assert replayer.run_info(rec).scenario.navigator.gyro_bias_walk == 1e-7
    # every other channel is untouched
    orig = recording.read(GOLDEN / "imu-faults.mcap")
    assert rec.topics() == orig.topics()
    assert rec.of_topic("/can/virtual") == orig.of_topic("/can/virtual")
    fixes = [json.loads(d) for _, _, d in rec.of_topic("/nav/location")]
    sols = [ms.from_mcap_json("qhil.NavSolution", d) for _, _, d in rec.of_topic("qhil/qhil1/nav/solution")]
    assert fixes[-1]["latitude"] == pytest.approx(math.degrees(sols[-1].lat_rad), abs=1e-12)


def test_stream_reader_reads_a_golden_independently() -> None:
    """Only mcap's StreamReader: schemas, channels, metadata, and a LocationFix channel Foxglove can draw."""
    schemas, channels, counts, fixes, meta = {}, {}, {}, [], {}
    with open(GOLDEN / "nominal.mcap", "rb") as f:
        for r in StreamReader(f, validate_crcs=True).records:
            if isinstance(r, Schema):
                schemas[r.id] = r
            elif isinstance(r, Channel):
                channels[r.id] = r
            elif isinstance(r, Metadata):
                meta[r.name] = r.metadata
            elif isinstance(r, Message):
                ch = channels[r.channel_id]
                counts[ch.topic] = counts.get(ch.topic, 0) + 1
                assert r.publish_time >= 0 and r.log_time > 1_600_000_000 * 10**9
                if ch.topic == "/nav/location":
                    fixes.append((r.publish_time, json.loads(r.data)))
    loc = [c for c in channels.values() if c.topic == "/nav/location"]
    assert len(loc) == 1 and loc[0].message_encoding == "json"
    s = schemas[loc[0].schema_id]
    assert s.name == "foxglove.LocationFix" and s.encoding == "jsonschema"
    schema = json.loads(s.data)
    assert len(fixes) == 120 * SOLUTION_HZ
    for t, fix in fixes:
        validate(fix, schema)
        assert fix["timestamp"]["sec"] * 10**9 + fix["timestamp"]["nsec"] == t
        assert fix["position_covariance_type"] == 1
    # 120 s at 100 m/s roughly north-north-west from Brighton, 3000 m up
    lat0, lat1 = fixes[0][1]["latitude"], fixes[-1][1]["latitude"]
    assert lat0 == pytest.approx(50.8374669, abs=1e-3)
    assert (lat1 - lat0) * 111_000 == pytest.approx(12_000 * 0.93, rel=0.1)
    assert fixes[-1][1]["altitude"] == pytest.approx(3000.0, abs=5.0)
    assert meta["qhil"]["seed"] == "1" and "[navigator]" in meta["scenario"]["toml"]
    # the seeking reader agrees on the counts (the file is finished and indexed)
    with open(GOLDEN / "nominal.mcap", "rb") as f:
        stats = make_reader(f).get_summary().statistics
    assert stats.message_count == sum(counts.values())


def test_can_frames_are_as_on_the_bus(recordings) -> None:
    frames = [ms.from_mcap_json("qhil.CanFrame", d) for _, _, d in recordings["nominal"].of_topic("/can/virtual")]
    assert all(f.is_fd and f.bitrate_switch and len(f.data) == 64 and f.arbitration_id == 0x108 for f in frames)
    classic = [ms.from_mcap_json("qhil.CanFrame", d) for _, _, d in recordings["calibration"].of_topic("/can/virtual")]
    assert {f.arbitration_id for f in classic} == set(range(0x100, 0x106))
    assert all(not f.is_fd and len(f.data) <= 8 for f in classic)
    # publish time: the IMU time tag, 5 ms steps (FD: the frame's own)
    pubs = [pt for _, pt, _ in recordings["nominal"].of_topic("/can/virtual")]
    assert pubs[:3] == [5_000_000, 10_000_000, 15_000_000]


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf"])
def test_export_can(tmp_path, suffix, recordings) -> None:
    rec = recordings["imu-faults"]
    out = tmp_path / f"imu{suffix}"
    n = replayer.export_can(rec, out)
    frames = [ms.from_mcap_json("qhil.CanFrame", d) for _, _, d in rec.of_topic("/can/virtual")]
    assert n == len(frames)
    back = list(can.LogReader(str(out)))
    assert len(back) == n
    for a, b in zip(frames[:50], back[:50]):
        assert bytes(b.data) == a.data and b.arbitration_id == a.arbitration_id and b.is_fd == a.is_fd
    assert back[1].timestamp - back[0].timestamp == pytest.approx(0.005, abs=1e-6)


def test_replay_onto_the_buses(recordings) -> None:
    from services.bus.connections import open_can, open_zenoh
    rec = recordings["imu-faults"]
    got: dict[str, int] = {}
    lock = threading.Lock()

    def on(sample):
        with lock:
            k = str(sample.key_expr)
            got[k] = got.get(k, 0) + 1
    channel = f"virtual:replay-{id(got)}"
    with open_zenoh(None, True) as session, open_can(channel) as tx, open_can(channel) as rx:
        sub = session.declare_subscriber("qhil/**", on)
        frames = []
        stop = threading.Event()

        def drain():
            while not stop.is_set():
                m = rx.recv(0.05)
                if m is not None:
                    frames.append(m)
        t = threading.Thread(target=drain, daemon=True)
        t.start()
        stats = replayer.replay_to_buses(rec, speed=2000.0, bus=tx, session=session, inputs_only=True)
        import time
        time.sleep(0.3)
        stop.set()
        t.join()
        sub.undeclare()
    rec_frames = [ms.from_mcap_json("qhil.CanFrame", d) for _, _, d in rec.of_topic("/can/virtual")]
    assert len(frames) == len(rec_frames) == stats.sent["/can/virtual"]
    assert [bytes(f.data) for f in frames] == [f.data for f in rec_frames]
    assert got == {k: 60 * COLD_ATOM_HZ for k in ("qhil/qhil1/cold_atom/gyro", "qhil/qhil1/cold_atom/accel")} | \
        {"qhil/qhil1/altimeter": 60 * ALT_HZ}


def test_replay_drives_a_live_navigator_to_the_recorded_output(recordings) -> None:
    """The recorded inputs, replayed in front of a live navigator service, give the recorded solutions."""
    from services.bus.common import RunOptions
    from services.bus.connections import open_can, open_zenoh
    from services.navigator.service import NavigatorService
    rec = recordings["imu-faults"]
    info = replayer.run_info(rec)
    channel = f"virtual:live-{id(rec)}"
    options = RunOptions(vehicle=info.vehicle, speed=400.0, duration_s=info.duration_s, seed=1)
    with open_zenoh(None, True) as session, open_can(channel) as tx, open_can(channel) as rx:
        nav = NavigatorService(info.scenario, options, rx, session, None, info.expect, info.rate_hz)
        stop = threading.Event()
        t = threading.Thread(target=replayer.replay_to_buses,
                             kwargs=dict(rec=rec, speed=400.0, bus=tx, session=session, as_emulators=True, stop=stop),
                             daemon=True)
        t.start()
        try:
            nav.run(stop)
        finally:
            stop.set()
            t.join(10)
    sol = nav.all_solutions()
    result = replayer.compare(replayer.recorded_solutions(rec, info), sol, tolerances=CROSS_MACHINE_ROUNDOFF)
    assert result.passed, result.text()  # recorded on another machine, perhaps: roundoff at most
    # and on this machine the live service and the replay of the same recording agree to the last bit
    replayed = replayer.navigate(replayer.decode_inputs(rec, info), info)
    np.testing.assert_array_equal(sol.t_ns, replayed.t_ns)
    np.testing.assert_array_equal(sol.rows, replayed.rows)
    assert result.n_compared == 60 * SOLUTION_HZ


def test_the_estimator_golden_learnt_the_cold_atom_sensors_misalignment_on_the_buses() -> None:
    """recordings/estimator.mcap: the navigator service ran the ekf calibration (hil/estimator.py)
    through a 10 deg S-turn.  Its last published calibration state (/nav/bias, derived from nav/bias)
    holds the misalignment that the cold-atom emulator drew (realisation 0 of seed 5, 0.02 deg per
    axis, eq. 14's angles read back from delta-R) to within 3 of its own sigma, with the turn having
    taken roll and pitch's sigma below a quarter of the 0.02 deg prior (3.5e-4 rad)."""
    from hil.cold_atom import ColdAtomConfig
    from hil.flight import realisation_rngs
    with open(GOLDEN / "estimator.mcap", "rb") as f:
        docs = [json.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=["/nav/bias"])]
    assert docs, "the navigator published its calibration state"
    last = docs[-1]
    d = ColdAtomConfig(misalignment_deg=0.02).draw_misalignment(realisation_rngs(5, 0)["misalignment"])
    truth = np.array([d[1, 2], d[2, 0], d[0, 1]])
    est, sig = np.array(last["misalignment_est"]), np.array(last["misalignment_sigma"])
    assert np.all(np.abs(est - truth) < 3 * sig)
    assert np.all(sig[:2] < 0.25 * math.radians(0.02))


@pytest.mark.parametrize("name", ["imu-faults", "calibration"])
def test_the_message_columns_hold_what_the_mcap_library_reads(name):
    """services.recording.store.read's message columns (tuples through ``messages``) against the mcap library's
    own reader (``iter_messages`` in file order): every message, its channel, times and data; and a read
    that keeps some channels holds exactly their messages, with the metadata and channels of the whole."""
    path = GOLDEN / f"{name}.mcap"
    with open(path, "rb") as f:
        want = [(c.id, m.log_time, m.publish_time, bytes(m.data))
                for _, c, m in make_reader(f).iter_messages(log_time_order=False)]
    full = recording.read(path)
    assert full.messages == want and full.kept == "all"
    assert full.topics() == {t: sum(1 for m in want if full.channels[m[0]].topic == t)
                             for t in {full.channels[m[0]].topic for m in want}}
    part = recording.read(path, keep=lambda ch: ch.schema in replayer.CHECKED_SCHEMAS)
    assert part.kept == "some channels" and part.channels == full.channels and part.metadata == full.metadata
    subset = [m for m in want if full.channels[m[0]].schema in replayer.CHECKED_SCHEMAS]
    assert 0 < len(subset) < len(want) and part.messages == subset
