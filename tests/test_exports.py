"""Exports that open in the tools people already use: a tlog for mavlogdump, a candump log for can-utils.

Expected values come from reading the golden MCAP files with the ``mcap`` package's own reader
(not :mod:`services.recording.store`) and from the scenario rates of recordings/README.md; the outputs are
read back by the tools themselves: pymavlink's ``mavlogdump.py``, python-can's log reader and
``cantools decode``.  The candump line format is the one can-utils' ``candump -L`` writes and
``canplayer`` reads: ``(SECONDS.USEC) IFACE ID#DATA``, ``ID##FDATA`` for CAN FD.
"""
from __future__ import annotations

import base64
import hashlib
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import can
import pytest
from mcap.reader import make_reader
from pymavlink.dialects.v20 import common as mavlink

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "recordings"
BIN = Path(sys.executable).parent
DBC = ROOT / "protocols" / "qhil_imu.dbc"
CANPLAYER_LINE = re.compile(r"^\((\d{10})\.(\d{6})\) (\S+) ([0-9A-F]{3}|[0-9A-F]{8})#(#[0-9A-F])?((?:[0-9A-F]{2})*)$")


def qhil(args, cwd, timeout=300):
    return subprocess.run([sys.executable, "-m", "services.cli.app", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=timeout, env={**os.environ, "PYTHONPATH": str(ROOT)})


def mcap_messages(path: Path, schema: str) -> list[tuple[int, int, dict]]:
    """(log_time, publish_time, JSON document) of every message of ``schema``, by the mcap package's reader."""
    with open(path, "rb") as f:
        return [(m.log_time, m.publish_time, json.loads(m.data))
                for s, _, m in make_reader(f).iter_messages() if s is not None and s.name == schema]


def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


# ---------------------------------------------------------------------------
# tlog

def recorded_positions(path: Path) -> list[tuple[int, dict]]:
    """(log_time ns, GLOBAL_POSITION_INT fields) of every recorded MAVLink packet that is one."""
    out = []
    for log_ns, _, doc in mcap_messages(path, "qhil.MavlinkPacket"):
        parser = mavlink.MAVLink(None)
        for m in parser.parse_buffer(base64.b64decode(doc["raw"])) or []:
            if m.get_type() == "GLOBAL_POSITION_INT":
                d = m.to_dict()
                d.pop("mavpackettype")
                out.append((log_ns, d))
    return out


def mavlogdump(tlog: Path, kind: str) -> list[dict]:
    p = subprocess.run([sys.executable, str(BIN / "mavlogdump.py"), "--types", kind, "--format", "json", str(tlog)],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    return [json.loads(line) for line in p.stdout.splitlines() if line.startswith("{")]


def recorded_epoch_ns(path: Path) -> int:
    """The run's epoch (wall-clock ns of scenario time 0) in the recorded clock start, by the mcap package's
    reader: the raw Zenoh sample's payload is the navigator's JSON (services/bus/common.py)."""
    with open(path, "rb") as f:
        docs = [json.loads(m.data) for s, ch, m in make_reader(f).iter_messages()
                if ch.topic.endswith("/clock/start")]
    return json.loads(base64.b64decode(docs[0]["payload"]))["epoch_wall_ns"]


@pytest.mark.parametrize("name, seconds", [("nominal", 120), ("imu-faults", 60)])
def test_mavlogdump_reads_every_position_of_the_recording_on_the_flights_clock(tmp_path, name, seconds) -> None:
    """Every recorded GLOBAL_POSITION_INT back from mavlogdump, stamped by default with the flight's clock:
    the run's epoch plus the solution's scenario time (its MCAP publish time in these receipt-time
    recordings), so the first and last positions of an N s flight at 10 Hz are N - 0.1 s apart, whatever
    the speed it was run at; ``--clock log`` gives the receipt times (the MCAP log times) instead."""
    src = GOLDEN / f"{name}.mcap"
    digest = sha(src)
    p = qhil(["export-mavlink", str(src), str(tmp_path / "out.tlog")], tmp_path)
    assert p.returncode == 0, p.stderr
    expected = recorded_positions(src)
    assert len(expected) == seconds * 10  # one per solution: 10 Hz (recordings/README.md)
    got = mavlogdump(tmp_path / "out.tlog", "GLOBAL_POSITION_INT")
    assert len(got) == len(expected)
    assert [g["data"] for g in got] == [e for _, e in expected]
    stamps = [round(g["meta"]["timestamp"] * 1e6) for g in got]
    assert stamps[-1] - stamps[0] == (seconds - 0.1) * 1e6  # 0.1 s .. N s of scenario time
    epoch_us = recorded_epoch_ns(src) // 1000
    assert stamps[0] == epoch_us + 100_000 and stamps[-1] == epoch_us + seconds * 1_000_000
    pub = [t for _, t, doc in mcap_messages(src, "qhil.MavlinkPacket")]
    assert max(pub) - min(pub) >= (seconds - 1) * 1e9  # the publish times are the scenario's
    n_packets = len(mcap_messages(src, "qhil.MavlinkPacket"))
    assert f"{n_packets} packets" in p.stdout
    assert sha(src) == digest and sorted(os.listdir(tmp_path)) == ["out.tlog"]  # no partial file left
    p = qhil(["export-mavlink", str(src), str(tmp_path / "log.tlog"), "--clock", "log"], tmp_path)
    assert p.returncode == 0, p.stderr
    got = mavlogdump(tmp_path / "log.tlog", "GLOBAL_POSITION_INT")
    assert [round(g["meta"]["timestamp"] * 1e6) for g in got] == [t // 1000 for t, _ in expected]


def test_an_export_of_nothing_is_a_one_line_error_and_writes_no_file(tmp_path) -> None:
    """A recording of a run without MAVLink output (``--mavlink ''``) has no packet to export, and a ``--bus``
    that was not recorded no frame: each export says so in one line, exits 1 and leaves no file behind
    (before, an empty tlog and exit 0)."""
    rec = tmp_path / "quiet.mcap"
    p = qhil(["run", "--duration", "3", "--mavlink", "", "--no-plot", "--out", str(tmp_path / "run"),
              "--record", str(rec)], tmp_path)
    assert p.returncode == 0, p.stderr
    assert mcap_messages(rec, "qhil.MavlinkPacket") == [] and mcap_messages(rec, "qhil.CanFrame")
    for args, what in ((["export-mavlink", str(rec), "out.tlog"], "no MAVLink packets recorded"),
                       (["export-can", str(rec), "out.log", "--bus", "nosuch"], "no CAN frames recorded on /can/nosuch")):
        p = qhil(args, tmp_path)
        lines = p.stderr.strip().splitlines()
        assert p.returncode == 1 and len(lines) == 1 and what in lines[0], (args, p.stderr)
        assert not (tmp_path / args[2]).exists() and not [f for f in os.listdir(tmp_path) if "partial" in f]


def test_tlog_layout_is_big_endian_microseconds_then_the_packet(tmp_path) -> None:
    src = GOLDEN / "nominal.mcap"
    p = qhil(["export-mavlink", str(src), str(tmp_path / "src.tlog"), "--clock", "source"], tmp_path)
    assert p.returncode == 0, p.stderr
    data = (tmp_path / "src.tlog").read_bytes()
    at = 0
    for _, pub_ns, doc in mcap_messages(src, "qhil.MavlinkPacket")[:200]:
        raw = base64.b64decode(doc["raw"])
        assert int.from_bytes(data[at:at + 8], "big") == pub_ns // 1000
        assert data[at + 8:at + 8 + len(raw)] == raw
        at += 8 + len(raw)


def test_export_mavlink_refuses_its_input_and_reports_damage(tmp_path) -> None:
    rec = tmp_path / "rec.mcap"
    rec.write_bytes((GOLDEN / "nominal.mcap").read_bytes())
    digest = sha(rec)
    p = qhil(["export-mavlink", "rec.mcap", "rec.mcap"], tmp_path)
    assert p.returncode == 2 and "the output is the input" in p.stderr and sha(rec) == digest
    bad = bytearray(rec.read_bytes())
    for i in range(16):  # inside one chunk's compressed data: that chunk's CRC fails
        bad[len(bad) // 2 + i] ^= 0xFF
    (tmp_path / "bad.mcap").write_bytes(bytes(bad))
    p = qhil(["export-mavlink", "bad.mcap", "out.tlog"], tmp_path)
    assert p.returncode == 1, p.stderr  # written, but incomplete: said, not hidden behind exit 0
    assert "damaged chunk" in p.stderr.splitlines()[-1]
    n = int(p.stdout.split("qhil export-mavlink: ")[1].split()[0])
    total = len(mcap_messages(rec, "qhil.MavlinkPacket"))
    assert total // 2 < n < total
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil
    log = mavutil.mavlink_connection(str(tmp_path / "out.tlog"), dialect="common")
    back = 0
    while log.recv_match() is not None:
        back += 1
    assert back == n
    assert not [f for f in os.listdir(tmp_path) if "partial" in f]


# ---------------------------------------------------------------------------
# candump .log for canplayer and cantools

def expected_lines(path: Path, iface: str, relative: bool, clock: str = "source") -> list[str]:
    docs = mcap_messages(path, "qhil.CanFrame")
    times = [pub if clock == "source" else log for log, pub, _ in docs]
    t0 = min(times) if relative else 0
    out = []
    for t, (_, _, d) in zip(times, docs):
        sec, usec = (t - t0) // 10 ** 9, (t - t0) % 10 ** 9 // 1000
        ident = f"{d['arbitration_id']:08X}" if d["is_extended"] else f"{d['arbitration_id']:03X}"
        data = base64.b64decode(d["data"]).hex().upper()
        fd = f"#{1 if d.get('bitrate_switch') else 0:X}" if d["is_fd"] else ""
        out.append(f"({sec:010d}.{usec:06d}) {iface} {ident}#{fd}{data}")
    return out


@pytest.mark.parametrize("name, timestamps", [("nominal", "relative"), ("calibration", "absolute")])
def test_candump_log_is_canplayers_format_exactly(tmp_path, name, timestamps) -> None:
    src = GOLDEN / f"{name}.mcap"
    p = qhil(["export-can", str(src), "out.log", "--channel", "vcan0", "--timestamps", timestamps], tmp_path)
    assert p.returncode == 0, p.stderr
    lines = (tmp_path / "out.log").read_text().splitlines()
    assert lines == expected_lines(src, "vcan0", timestamps == "relative")
    assert all(CANPLAYER_LINE.match(x) for x in lines)
    n = {"nominal": 120 * 200, "calibration": 60 * 200 * 6}[name]  # 200 Hz samples, FD: 1 frame, classic: 6
    assert len(lines) == n
    if timestamps == "relative":
        assert lines[0].startswith("(0000000000.000000) vcan0 108##1")
    frames = list(can.LogReader(str(tmp_path / "out.log")))
    assert len(frames) == n and {f.channel for f in frames} == {"vcan0"}
    assert frames[1].timestamp - frames[0].timestamp == pytest.approx(0.005 if name == "nominal" else 0.0, abs=1e-6)


def test_log_clock_gives_absolute_wall_times(tmp_path) -> None:
    src = GOLDEN / "imu-faults.mcap"
    p = qhil(["export-can", str(src), "out.log", "--channel", "can1", "--clock", "log"], tmp_path)
    assert p.returncode == 0, p.stderr
    assert (tmp_path / "out.log").read_text().splitlines() == expected_lines(src, "can1", False, "log")


def test_cantools_decodes_every_exported_frame(tmp_path) -> None:
    src = GOLDEN / "nominal.mcap"
    assert qhil(["export-can", str(src), "out.log", "--channel", "vcan0"], tmp_path).returncode == 0
    with open(tmp_path / "out.log") as f:
        p = subprocess.run([str(BIN / "cantools"), "decode", "--single-line", str(DBC)], stdin=f,
                           capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    out = p.stdout.splitlines()
    assert len(out) == 120 * 200
    seq = [int(re.search(r"IMU_FD\(Seq: (\d+),", x).group(1)) for x in out]
    tag = [int(re.search(r"TimeTag: (\d+) ns", x).group(1)) for x in out]
    assert seq == list(range(120 * 200))  # no faults in nominal: every sample, in order
    assert tag == [5_000_000 * (i + 1) for i in range(120 * 200)]  # 200 Hz: the end of each 5 ms interval


def test_channel_is_for_candump_logs_only(tmp_path) -> None:
    p = qhil(["export-can", str(GOLDEN / "nominal.mcap"), "out.asc", "--channel", "vcan0"], tmp_path)
    assert p.returncode == 2 and "candump .log" in p.stderr
    assert not list(tmp_path.iterdir())
