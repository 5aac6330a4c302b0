"""Several vehicles on one bus system (services/emulators/fleet.py, issue 14 section 2).

What is expected comes from the interfaces, not from a run: the ICD gives each IMU the 16 identifiers
from its base ``B`` and says how many frames a sample takes (one FD frame; six classic frames), MAVLink's
system id is one byte with 0 broadcast, and a navigator's output depends on its own vehicle's data alone
(services/navigator/service.py, the horizon), so a vehicle flown in a fleet must give, to the last bit, what the
same vehicle flown alone gives.
"""
import base64
import json
import logging
import threading
import time

import numpy as np
import pytest

from hil import scenario
from hil.flight import Flight
from protocols import imu_can
from services.emulators import fleet
from services.recording import replayer
from services.bus.common import LOCKSTEP, RunOptions
from services.cli.pipeline import run_embedded, run_fleet
from services.recording.store import read

DURATION_S = 20.0
FRAMES_PER_SAMPLE = {"fd": 1, "classic": 6}
"""protocols/IMU_CAN_ICD.md: one 64-byte FD frame at B + 8, or six classic frames at B + 0 .. B + 5."""


# -- who each vehicle is ------------------------------------------------------------------------------------------
def test_a_fleet_gives_each_vehicle_its_own_identity_on_every_bus():
    members = fleet.plan(3, "qhil1", 7, 0x100, 1)
    assert [m.vehicle for m in members] == ["qhil1", "qhil2", "qhil3"]
    assert [m.seed for m in members] == [7, 8, 9]
    assert [m.base_id for m in members] == [0x100, 0x110, 0x120]
    assert [m.system_id for m in members] == [1, 2, 3]
    ids = [imu_can.ImuCanIds.from_base(m.base_id) for m in members]
    for i, own in enumerate(ids):  # every identifier an IMU sends passes its own acceptance filter, no other's
        for a in (*own.classic, own.fd, own.auth):
            assert [(a & f.filter_mask) == f.filter_id for f in ids] == [j == i for j in range(len(ids))]
    assert fleet.vehicle_names("uav", 3) == ["uav", "uav2", "uav3"]
    assert fleet.vehicle_names("ac09", 2) == ["ac9", "ac10"]  # the number counts on; its zero padding does not
    # the last block is 0x7F0 (11-bit identifiers); the last system id 255
    assert len(fleet.plan(2, base_id=0x7E0)) == 2
    with pytest.raises(ValueError, match="2 vehicles fit"):
        fleet.plan(3, base_id=0x7E0)
    with pytest.raises(ValueError, match="1 vehicle fit"):
        fleet.plan(2, system_id=255)
    with pytest.raises(ValueError):
        fleet.plan(0)
    meta = {"fleet": fleet.fleet_metadata(members)}
    assert fleet.members_of(meta) == members
    assert fleet.member_of(meta, "qhil2") == members[1]
    with pytest.raises(ValueError, match="qhil1, qhil2, qhil3"):
        fleet.member_of(meta, "qhil4")
    # a recording of one vehicle, made before fleets: its vehicle at the default identities
    assert fleet.members_of({"vehicle": "qhil5", "seed": "4"}) == [fleet.FleetMember("qhil5", 4)]


# -- two vehicles in one run ----------------------------------------------------------------------------------------
def _mavlink_packets(path, topic) -> list[bytes]:
    """The MAVLink packets of ``topic``, as the navigator wrote them to its link."""
    rec = read(path, keep=lambda ch: ch.topic == topic)
    return [base64.b64decode(json.loads(d)["raw"]) for _, _, d in rec.of_topic(topic)]


@pytest.mark.parametrize("framing", ["fd", "classic"])
def test_two_vehicles_each_fly_as_they_would_alone(tmp_path, framing):
    """Two aircraft on one CAN bus and one Zenoh session, lockstep: each navigator's solutions, and its
    MAVLink stream as written to the link, equal those of the same vehicle (same seed, base identifier and
    system id) flown alone; each counts the other's frames and samples apart, and rejects nothing.  The
    fleet's one recording replays per vehicle to the last bit."""
    scn = scenario.load()
    opts = RunOptions(speed=LOCKSTEP, duration_s=DURATION_S)
    flight = Flight(scn, DURATION_S)
    members = fleet.plan(2, "qhil1", 3)
    mav = "udpout:127.0.0.1:14593"  # a real pymavlink link per navigator; the recorder taps each as written
    both = run_fleet(scn, opts, members, mav, framing, record=str(tmp_path / "fleet.mcap"), flight=flight)
    alone = [run_embedded(scn, opts, mav, framing, record=str(tmp_path / f"{m.vehicle}.mcap"), flight=flight,
                          fleet=[m]) for m in members]
    n_imu = int(DURATION_S * scn.imu.rate_hz)
    for m, other, r, solo in zip(members, members[::-1], both, alone):
        assert np.array_equal(r.calibrated.t_ns, solo.calibrated.t_ns)
        assert np.array_equal(r.calibrated.rows, solo.calibrated.rows)
        c, c_solo = r.counters, solo.counters
        assert c["imu.received"] == c_solo["imu.received"] == n_imu
        assert c["imu.rejected"] == c["imu.lost"] == 0
        # the other IMU's frames were set aside, none taken for a bad frame of this one's (no rejection
        # above): those that came while this navigator listened, as on Zenoh below.  Each navigator stops
        # when its own streams end, and the other IMU, held back by its own navigator, may still be sending
        # then, or may not have started: with both cores busy, one run here counted 23339 of the 24000
        # classic frames, another none of the other vehicle's samples (its vehicle had flown first); the
        # replay below counts every one the recording holds
        assert c.get(f"other.can.0x{other.base_id:03X}", 0) <= FRAMES_PER_SAMPLE[framing] * n_imu
        # the other's samples on Zenoh: those that came while this navigator listened (from its run's start
        # to its end; the other vehicle's own navigator may start before it and finish after it)
        n_other = sum(both[members.index(other)].counters[f"{s}.received"]
                      for s in ("cold_atom_gyro", "cold_atom_accel", "altimeter"))
        assert c.get(f"other.zenoh.{other.vehicle}", 0) <= n_other  # a run here counted 80 of 280
        assert not any(k.startswith("other.") for k in c_solo)  # alone, there is nothing else on the buses
        assert (_mavlink_packets(tmp_path / "fleet.mcap", f"/mavlink/{m.vehicle}")
                == _mavlink_packets(tmp_path / f"{m.vehicle}.mcap", "/mavlink"))
    # the MAVLink streams tell the vehicles apart by system id (MAVLink 2: magic 0xFD, system id at byte 5)
    for m in members:
        packets = _mavlink_packets(tmp_path / "fleet.mcap", f"/mavlink/{m.vehicle}")
        assert packets and {p[0] for p in packets} == {0xFD} and {p[5] for p in packets} == {m.system_id}
    # the recording: every vehicle's channels, each replayed alone
    rec = read(tmp_path / "fleet.mcap")
    topics = rec.topics()
    for m in members:
        for t in (f"qhil/{m.vehicle}/cold_atom/gyro", f"qhil/{m.vehicle}/nav/solution", f"/{m.vehicle}/imu/virtual",
                  f"/{m.vehicle}/nav/location", f"/mavlink/{m.vehicle}"):
            assert topics.get(t, 0) > 0, t
        assert topics[f"/{m.vehicle}/imu/virtual"] == n_imu
    assert replayer.fleet_of(rec) == [m.vehicle for m in members]
    for m, r in zip(members, both):
        result = replayer.check(tmp_path / "fleet.mcap", vehicle=m.vehicle)
        assert result.passed and result.n_compared == len(r.calibrated.t_ns)
        assert result.max_position_m == 0.0 and result.max_attitude_rad == 0.0
        info = replayer.run_info(rec, m.vehicle)
        assert info.base_id == m.base_id
        inputs = replayer.decode_inputs(rec, info)
        assert np.array_equal(inputs.accepted_t, r.services["navigator"].received_imu()[0])
        # replay sets aside every frame and sample of the other vehicle the recording holds (all its IMU's
        # frames: the recorder ran until both were done), the live navigator those that came while it listened
        other_can = f"other.can.0x{members[1 - members.index(m)].base_id:03X}"
        assert [k for k in r.counters if k.startswith("other.can.")] in ([other_can], [])
        assert inputs.counters[other_can] == FRAMES_PER_SAMPLE[framing] * n_imu >= r.counters.get(other_can, 0)
        other = members[1 - members.index(m)].vehicle
        recorded = sum(n for t, n in topics.items() if t.startswith(f"qhil/{other}/")
                       and t.split("/", 2)[2] in ("cold_atom/gyro", "cold_atom/accel", "altimeter"))
        assert inputs.counters[f"other.zenoh.{other}"] == recorded > 0
        assert recorded >= r.counters.get(f"other.zenoh.{other}", 0)


# -- a navigator given the wrong identity says so ---------------------------------------------------------------------
def test_a_navigator_that_has_finished_holds_no_lockstep_emulator_back():
    """In a fleet every navigator's bus gets every IMU's frames, and a lockstep emulator sends only while
    the navigators' summed backlog is under LOCKSTEP_BACKLOG.  A navigator whose run has ended reads its bus
    no more: the frames another IMU still sends must not count as its backlog, or that IMU waits for good,
    and so does its own navigator (a fleet run hung so when one vehicle finished before the other)."""
    import can
    from services.bus.common import LOCKSTEP_BACKLOG, LockstepPacer
    from services.bus.connections import open_can, open_zenoh
    from services.navigator.service import NavigatorService
    scn = scenario.load()
    stop = threading.Event()
    stop.set()  # the run ends at once, as a navigator whose streams have all ended
    channel = f"virtual:finished-{id(stop)}"
    with open_zenoh(None, True) as session, open_can(channel) as tx, open_can(channel) as rx:
        nav = NavigatorService(scn, RunOptions(speed=LOCKSTEP, duration_s=1.0), rx, session, None)
        nav.run(stop)
        frame = can.Message(arbitration_id=0x118, data=bytes(64), is_fd=True, is_extended_id=False)
        for _ in range(LOCKSTEP_BACKLOG + 1):  # another IMU's FD frames, one per sample, as in a fleet
            tx.send(frame)
        assert rx.queue.qsize() == LOCKSTEP_BACKLOG + 1  # they are there, unread: this test can fail
        assert nav.backlog() == 0
        assert LockstepPacer(nav.backlog).wait_until(0, threading.Event())  # sends on at once


def test_a_navigator_at_the_wrong_base_id_says_what_it_sees(caplog):
    """The vehicle's IMU sends at 0x100; its navigator listens at 0x110.  It takes none of the frames (they
    are another IMU's, counted apart, not rejected), and within IDENTITY_HINT_S says which IMUs it does hear."""
    from services.bus.connections import CanLink, open_can, open_zenoh
    from services.emulators.sensors import AltimeterEmulator, ColdAtomEmulator, ImuEmulator
    from services.navigator.service import IDENTITY_HINT_S, NavigatorService
    scn = scenario.load()
    duration = IDENTITY_HINT_S + 3.0
    opts = RunOptions(speed=1.0, duration_s=duration)  # paced: the run lasts past the hint's time
    flight = Flight(scn, duration)
    stop = threading.Event()
    channel = f"virtual:wrong-base-{id(stop)}"
    caplog.set_level(logging.WARNING, logger="qhil.navigator")
    with open_zenoh(None, True) as session, CanLink(channel) as link, open_can(channel) as rx:
        emus = [ImuEmulator(flight, opts, link.bus, session, "fd", link=link),
                ColdAtomEmulator(flight, opts, session), AltimeterEmulator(flight, opts, session)]
        nav = NavigatorService(scn, opts, rx, session, None, base_id=0x110)
        threads = [threading.Thread(target=e.run, args=(stop,), daemon=True) for e in emus]
        for t in threads:
            t.start()
        try:
            nav.run(stop)
        finally:
            stop.set()
            for t in threads:
                t.join(5.0)
            for e in emus[1:]:
                e.close()
    c = nav.counters.snapshot()
    assert c["imu.received"] == c["imu.rejected"] == 0
    assert c["other.can.0x100"] > 0
    said = [r.getMessage() for r in caplog.records if "--base-id" in r.getMessage()]
    assert len(said) == 1 and "0x110" in said[0] and "0x100" in said[0], said
    assert "--base-id" in nav._status_text


def test_a_navigator_waiting_for_another_vehicle_id_names_the_vehicles_it_sees(caplog):
    """The emulators are qhil1's; the navigator was told --vehicle qhil7.  Nothing of its own is alive, so it
    waits; after IDENTITY_HINT_S it says which vehicles' services are (their liveliness tokens on Zenoh)."""
    from services.bus.connections import open_can, open_zenoh
    from services.emulators.sensors import ColdAtomEmulator
    from services.navigator.service import IDENTITY_HINT_S, NavigatorService
    scn = scenario.load()
    flight = Flight(scn, 10.0)
    stop = threading.Event()
    caplog.set_level(logging.WARNING, logger="qhil.navigator")
    with open_zenoh(None, True) as session, open_can(f"virtual:wrong-vehicle-{id(stop)}") as rx:
        emu = ColdAtomEmulator(flight, RunOptions(duration_s=10.0), session)
        t_emu = threading.Thread(target=emu.run, args=(stop,), daemon=True)
        t_emu.start()
        nav = NavigatorService(scn, RunOptions(vehicle="qhil7", duration_s=10.0), rx, session, None)
        t_nav = threading.Thread(target=nav.run, args=(stop,), daemon=True)
        t_nav.start()
        deadline = time.monotonic() + IDENTITY_HINT_S + 10.0
        while time.monotonic() < deadline and not any("--vehicle" in r.getMessage() for r in caplog.records):
            time.sleep(0.1)
        stop.set()
        t_nav.join(10.0)
        t_emu.join(10.0)
        emu.close()
    said = [r.getMessage() for r in caplog.records if "--vehicle" in r.getMessage()]
    assert len(said) == 1 and "qhil7" in said[0] and "qhil1" in said[0], said


def test_one_vehicle_of_a_fleet_recording_goes_back_on_the_buses_alone(tmp_path):
    """``qhil replay REC --vehicle qhil2`` onto a CAN bus and a Zenoh session: the frames of qhil2's IMU alone
    (its block from base 0x110, one FD frame a sample, every sample of the flight) and the samples of its key
    space alone: nothing of the other vehicle."""
    from services.bus.connections import open_can, open_zenoh
    scn = scenario.load()
    duration = 5.0
    members = fleet.plan(2, "qhil1", 3)
    run_fleet(scn, RunOptions(speed=LOCKSTEP, duration_s=duration), members, None,
              record=str(tmp_path / "fleet.mcap"), flight=Flight(scn, duration))
    rec = read(tmp_path / "fleet.mcap")
    channel = f"virtual:replay-one-{id(rec)}"
    got_keys: list[str] = []
    with open_zenoh(None, True) as session, open_can(channel) as tx, open_can(channel) as rx:
        sub = session.declare_subscriber("qhil/**", lambda s: got_keys.append(str(s.key_expr)))
        stats = replayer.replay_to_buses(rec, 1000.0, tx, session, None, inputs_only=True, vehicle="qhil2")
        time.sleep(0.5)
        sub.undeclare()
        ids = []
        while (m := rx.recv(0.0)) is not None:
            ids.append(m.arbitration_id)
    n_imu = int(duration * scn.imu.rate_hz)
    fd_id = imu_can.ImuCanIds.from_base(members[1].base_id).fd
    assert ids == [fd_id] * n_imu
    assert got_keys and all(k.startswith("qhil/qhil2/") for k in got_keys), set(got_keys)
    assert {t for t in stats.sent} >= {"/can/virtual", "qhil/qhil2/cold_atom/gyro", "qhil/qhil2/altimeter"}
    assert not any(t.startswith("qhil/qhil1/") for t in stats.sent), stats.sent
