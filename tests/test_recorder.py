"""The recorder on real buses (python-can virtual bus, Zenoh sessions, MAVLink over UDP on 127.0.0.1):
every frame and sample kept as it was, source times, and crash safety under SIGKILL."""
from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pytest

from procs import kill_group, popen
from protocols import imu_can, mavlink_mapping as mm, mcap_schemas as ms, zenoh_messages as zm
from services.recording import store as recording
from services.bus.common import RunOptions
from services.bus.connections import open_can, open_zenoh
from services.recording.recorder import Recorder, recover

ROOT = Path(__file__).resolve().parents[1]


def _free_port(kind=socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(pred, timeout=60.0, what="the condition"):
    """Poll ``pred`` until it holds (True); fail naming ``what`` was waited for after ``timeout`` s.
    The deadline is generous because it costs nothing when the condition comes at once."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.02)
    raise AssertionError(f"waited {timeout} s for {what}; it did not happen")


@pytest.mark.parametrize("log_time", ["scenario", "receipt"])
def test_records_every_bus_as_it_was(tmp_path, log_time) -> None:
    path = tmp_path / "r.mcap"
    channel = f"virtual:rec-{os.getpid()}-{id(path)}"
    counts = imu_can.ImuCounts(7, 35_000_000, (1, -2, 3), (4, 5, -6), int(imu_can.NOMINAL_STATUS))
    fd = imu_can.encode_fd_counts(counts)
    classic = imu_can.encode_classic_counts(imu_can.ImuCounts(8, 40_000_000, (9, 9, 9), (1, 1, 1),
                                                              int(imu_can.NOMINAL_STATUS)))
    sent = [can.Message(arbitration_id=0x108, data=fd, is_fd=True, bitrate_switch=True, is_extended_id=False)]
    sent += [can.Message(arbitration_id=i, data=d, is_extended_id=False) for i, d in classic]
    sent += [can.Message(arbitration_id=0x1ABCDE, data=b"\x01\x02", is_extended_id=True),
             can.Message(arbitration_id=0x108, data=fd[:-1] + bytes([fd[-1] ^ 1]), is_fd=True, is_extended_id=False)]
    alt = zm.AltimeterSample(3, 50_000_000, 3001.5, 0.5, True)
    sol = zm.NavSolution(60_000_000, math.radians(51.0), math.radians(-0.2), 3000.0, (100.0, 1.0, 0.0),
                         (1.0, 0.0, 0.0, 0.0), 5.0, 1.0, (0.0,) * 3, (0.0,) * 3, 1)
    bad = bytearray(zm.encode(alt))
    bad[10] ^= 0xFF
    mav_port = _free_port(socket.SOCK_DGRAM)
    with open_zenoh(None, True) as session, open_can(channel) as tx:
        rec = Recorder(path, session, [("bus0", open_can(channel))], RunOptions(vehicle="t1"), None,
                       mavlink=f"udpin:127.0.0.1:{mav_port}", log_time=log_time).start()
        for m in sent:
            tx.send(m)
        session.put("qhil/t1/altimeter", zm.encode(alt))
        session.put("qhil/t1/nav/solution", zm.encode(sol))
        session.put("qhil/t1/altimeter", bytes(bad))
        session.put("qhil/t1/clock/start", b'{"epoch_wall_ns": 1, "speed": 1.0}')
        session.put("elsewhere/x", b"not recorded")
        packet = mm.MavlinkPacker().pack(mm.global_position_int(sol))
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as udp:
            _wait(lambda: (udp.sendto(packet, ("127.0.0.1", mav_port)), rec.counts.get("/mavlink"))[1],
                  what="the recorder's MAVLink listener to record a packet")
        _wait(lambda: rec.received >= len(sent) + 6, what=f"{len(sent) + 6} messages at the recorder")
        rec.stop()
    r = recording.read(path)
    assert r.log_time == log_time == r.metadata["qhil"]["log_time"]
    assert r.metadata["qhil"]["publish_time"] == ("receipt" if log_time == "scenario" else "scenario")
    frames = [(pt, ms.from_mcap_json("qhil.CanFrame", d)) for pt, _, d in r.timed("/can/bus0")]
    # the receipt time is the wall clock, whichever MCAP field holds it
    assert all(abs(rt - time.time_ns()) < 600e9 for _, rt, _ in r.timed("/can/bus0"))
    assert [(f.arbitration_id, f.data, f.is_fd, f.is_extended) for _, f in frames] == \
        [(m.arbitration_id, bytes(m.data), m.is_fd, m.is_extended_id) for m in sent]
    assert frames[0][1].bitrate_switch and not frames[1][1].bitrate_switch
    # source time: the FD frame's own tag; classic frames 0..4 the previous sample's, frame 5 its own
    assert [pt for pt, _ in frames[:7]] == [35_000_000] * 6 + [40_000_000]
    alts = r.timed("qhil/t1/altimeter")
    assert len(alts) == 1 and alts[0][0] == 50_000_000
    assert ms.from_mcap_json("qhil.AltimeterSample", alts[0][2]) == alt
    raw = [ms.from_mcap_json("qhil.ZenohSample", d) for _, _, d in r.of_topic("/zenoh/raw/qhil/t1/altimeter")]
    assert [x["payload"] for x in raw] == [bytes(bad)]
    assert len(r.of_topic("/zenoh/raw/qhil/t1/clock/start")) == 1
    assert not any("elsewhere" in c.topic for c in r.channels.values())
    assert [pt for pt, _, _ in r.timed("/nav/location")] == [60_000_000]
    pkts = [ms.from_mcap_json("qhil.MavlinkPacket", d) for _, _, d in r.of_topic("/mavlink")]
    assert pkts[0].raw == packet
    assert r.timed("/mavlink")[0][0] == mm.time_boot_ms(sol.t_ns) * 1_000_000
    # the decoded IMU channel: the FD sample and the classic one (the corrupted FD frame decodes to nothing)
    imu = [json.loads(d) for _, _, d in r.timed("/imu/bus0")]
    assert [(d["seq"], d["t_ns"]) for d in imu] == [(7, 35_000_000), (8, 40_000_000)]
    assert imu[0]["rate"] == [c * imu_can.LSB_DTHETA_RAD / 0.005 for c in (1, -2, 3)]
    assert imu[0]["specific_force"] == [c * imu_can.LSB_DV_MPS / 0.005 for c in (4, 5, -6)]
    assert imu[1]["rate"] == [9 * imu_can.LSB_DTHETA_RAD / 0.005] * 3 and imu[0]["dt_s"] == 0.005
    assert [pt for pt, _, _ in r.timed("/imu/bus0")] == [35_000_000, 40_000_000]
    assert r.metadata["qhil"]["vehicle"] == "t1"


def test_recover_a_truncated_file(tmp_path) -> None:
    """Cutting a finished recording anywhere leaves a prefix that recover turns into a valid file."""
    src = ROOT / "recordings" / "imu-faults.mcap"
    full = recording.read(src)
    data = src.read_bytes()
    for frac in (0.3, 0.77):
        cut = tmp_path / f"cut{frac}.mcap"
        cut.write_bytes(data[:int(len(data) * frac)])
        fixed = tmp_path / f"fixed{frac}.mcap"
        got = recover(cut, fixed)
        back = recording.read(fixed)
        assert 0 < got["messages"] == len(back.messages) < len(full.messages)
        assert [m[1:] for m in back.messages] == [m[1:] for m in full.messages[:len(back.messages)]]
        assert back.metadata["qhil"] == full.metadata["qhil"]
        from mcap.reader import make_reader
        with open(fixed, "rb") as f:
            assert make_reader(f).get_summary().statistics.message_count == got["messages"]


def _recorder_token(session, vehicle: str):
    """(event set once a recorder of ``vehicle`` holds its liveliness token, the subscriber to undeclare)."""
    up = threading.Event()
    watch = session.liveliness().declare_subscriber(f"qhil/{vehicle}/health/recorder", lambda s: up.set(),
                                                    history=True)
    return up, watch


def _record(out: Path, endpoint: str, vehicle: str, *args: str) -> subprocess.Popen:
    """A ``qhil record`` process into ``out``, connected to ``endpoint``; its stderr piped, as text."""
    return popen([sys.executable, "-m", "services.cli.app", "record", str(out), "--zenoh", endpoint,
                  "--vehicle", vehicle, *args], cwd=ROOT,
                 stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def test_sigkill_loses_at_most_the_last_second(tmp_path) -> None:
    """A `qhil record` process fed over Zenoh (tcp/127.0.0.1) and SIGKILLed mid-run keeps every
    message it received up to about one second before the kill."""
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    out = tmp_path / "killed.mcap"
    with open_zenoh(endpoint, True) as session:
        up, watch = _recorder_token(session, "crash1")
        proc = _record(out, endpoint, "crash1", "--flush-period", "0.5")
        try:
            assert up.wait(30), "recorder never came up"
            pub = session.declare_publisher("qhil/crash1/altimeter")
            put_wall: list[float] = []
            rate_hz = 200.0
            k = 0
            t0 = time.monotonic()
            while time.monotonic() - t0 < 3.0:
                pub.put(zm.encode(zm.AltimeterSample(k, (k + 1) * 5_000_000, 3000.0, 0.1, True)))
                put_wall.append(time.monotonic())
                k += 1
                time.sleep(1.0 / rate_hz)
            kill_at = time.monotonic()
            proc.send_signal(signal.SIGKILL)
            proc.wait(10)
            pub.undeclare()
        finally:
            kill_group(proc)  # killed above, or left running by a failed check: waited for (30 s at most)
            watch.undeclare()
    fixed = tmp_path / "fixed.mcap"
    recover(out, fixed)
    got = [ms.from_mcap_json("qhil.AltimeterSample", d).seq for _, _, d in
           recording.read(fixed).of_topic("qhil/crash1/altimeter")]
    assert got == list(range(len(got))), "the salvaged messages are not a gap-free prefix"
    must_have = sum(1 for w in put_wall if w < kill_at - 1.0)
    assert len(got) >= must_have > 0, (len(got), must_have, len(put_wall))
    print(f"SIGKILL: {len(put_wall)} sent, {len(got)} salvaged, {must_have} sent more than 1 s before the kill")
    assert recording.read(fixed).metadata["qhil"]["vehicle"] == "crash1"


@pytest.mark.parametrize("token_first", [False, True], ids=["output-then-token-removed", "token-removed-then-output"])
def test_until_done_waits_for_a_navigator_that_lags_its_emulators(tmp_path, token_first) -> None:
    """``qhil record --until-done`` stops once every emulator reported done, the navigator has left and
    the bus has been quiet for ``QUIET_S``: a navigator still computing (quiet for several ``QUIET_S``
    after its emulators finished, as on a loaded machine) has its last output recorded.  Also when the
    navigator's token removal reaches the recorder before that last output (Zenoh hands each subscriber's
    samples to a thread of its own, :class:`services.bus.common.PeerWatch`): the quiet time counts from then.

    The peers are real Zenoh liveliness tokens and done messages (:class:`services.bus.common.EmulatorStartup`,
    as the emulators send them); the expected behaviour is the option's contract (``qhil record --help``)."""
    from protocols.zenoh_messages import key_altimeter, key_health
    from services.bus.common import EMULATORS, EmulatorStartup
    from services.cli.recording_commands import QUIET_S
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    out = tmp_path / "lag.mcap"
    with open_zenoh(endpoint, True) as session:
        up, watch = _recorder_token(session, "lag1")
        nav = session.liveliness().declare_token(key_health("lag1", "navigator"))
        proc = _record(out, endpoint, "lag1", "--until-done")
        try:
            assert up.wait(30), "the recorder never declared its liveliness token"
            with EmulatorStartup(session, "lag1", EMULATORS) as emulators:
                time.sleep(0.5)  # the recorder has seen the emulators' tokens
                emulators.done({"t_end_ns": 0, "count": 0})
            time.sleep(4 * QUIET_S)
            assert proc.poll() is None, "the recorder stopped while the navigator was still running"
            if token_first:
                nav.undeclare()
                nav = None
                time.sleep(0.3 * QUIET_S)  # longer than the recorder's poll (0.1 s), well inside QUIET_S
            session.put(key_altimeter("lag1"), zm.encode(zm.AltimeterSample(0, 5_000_000, 3000.0, 0.1, True)))
            if nav is not None:
                time.sleep(0.5)
                nav.undeclare()
                nav = None
            _, err = proc.communicate(timeout=30)
            assert proc.returncode == 0, err
        finally:
            if nav is not None:
                nav.undeclare()
            kill_group(proc)  # stopped by itself, or left running by a failed check: waited for (30 s at most)
            watch.undeclare()
    assert recording.read(out).topics().get("qhil/lag1/altimeter") == 1


@pytest.mark.parametrize("framing", ["fd", "classic"])
def test_embedded_run_records(tmp_path, framing) -> None:
    from hil import scenario
    from services.cli.pipeline import run_embedded
    from services.recording import replayer
    path = tmp_path / "run.mcap"
    res = run_embedded(scenario.load(), RunOptions(speed=400.0, duration_s=10.0), "udpout:127.0.0.1:%d"
                       % _free_port(socket.SOCK_DGRAM), framing, 10.0, str(path))
    r = recording.read(path)
    topics = r.topics()
    assert topics["/can/virtual"] == 10 * 200 * (6 if framing == "classic" else 1)
    assert topics["qhil/qhil1/nav/solution"] == len(res.calibrated.t_ns) == 100
    assert topics["/mavlink"] >= 4 * 100
    assert replayer.check(path, rec=r).passed
