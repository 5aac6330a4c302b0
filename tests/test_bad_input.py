"""Issue 15: bad input gets one short line that says what to fix (exit code 2), nothing half-written is
left, nothing that was there before is lost, and nothing hangs.

Every case runs the real command (``python -m services.cli.app``) with a timeout; most are start-up refusals
and take about a second.  The bounds themselves are derived in :mod:`hil.validation` (from the IMU frame's
48-bit time tag and int32 fields, the CAN FD bus's capacity, the sensor's declared range, the Earth), so
each case here is a value well outside its physical range, and the expected line names the key.
"""
from __future__ import annotations

import hashlib
import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from procs import kill_group, popen

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "recordings" / "nominal.mcap"
ROUTE = ("[route]\nstart_lat_deg = 50.8374669\nstart_lon_deg = -0.1412091\n"
         "end_lat_deg = 55.9412846\nend_lon_deg = -3.2753782\n")


def qhil(args, cwd: Path, timeout: float = 30.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.cli.app", *map(str, args)], cwd=cwd, capture_output=True,
                          text=True, timeout=timeout, env={**os.environ, "PYTHONPATH": str(ROOT)})


def one_line_error(p: subprocess.CompletedProcess, *words: str, code: int = 2) -> str:
    """The exit code is ``code``, stderr is exactly one line, no traceback, and the line holds ``words``."""
    lines = p.stderr.strip().splitlines()
    assert p.returncode == code, (p.returncode, p.stderr[-2000:])
    assert "Traceback" not in p.stderr
    assert len(lines) == 1, p.stderr
    for w in words:
        assert w in lines[0], (w, lines[0])
    return lines[0]


def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def files_in(d: Path) -> set[str]:
    return {str(p.relative_to(d)) for p in d.rglob("*")}


# -- hangs: refused at start-up, at once --------------------------------------------------------------------------
SCENARIOS = {
    # a turn of 1e9 deg used to loop for ever; the bound is ten circles (hil.validation.TURN_MAX_DEG)
    "turn.toml": (ROUTE + '[[route.manoeuvres]]\nkind = "turn"\nstart_s = 10.0\nduration_s = 60.0\n'
                  'change = 1e9\n', "route.manoeuvres[1].change"),
    # 1e9 Hz asked for a 224 GiB allocation; CAN FD at 5 Mbit/s carries at most ~5896 samples/s
    "rate_high.toml": (ROUTE + "[imu]\nrate_hz = 1e9\n", "imu.rate_hz"),
    # below ~2.45 Hz one sample's int32 delta-v field cannot hold even 1 g
    "rate_low.toml": (ROUTE + "[imu]\nrate_hz = 0.001\n", "imu.rate_hz"),
    "noise_inf.toml": (ROUTE + "[altimeter]\nnoise_m = inf\n", "altimeter.noise_m"),
    "altitude.toml": (ROUTE.replace("[route]\n", "[route]\naltitude_m = -1e7\n"), "route.altitude_m"),
    "gyro_range.toml": (ROUTE + "[cold_atom]\ngyro_range = 0.0\n", "cold_atom.gyro_range"),
    "seed.toml": ("[scenario]\nseed = 1.5\n" + ROUTE, "seed"),
    "empty.toml": ("", "[route] must give"),
    "no_end.toml": ("[route]\nstart_lat_deg = 50.0\nstart_lon_deg = 0.0\n", "end_lat_deg"),
    "zero_route.toml": ("[route]\nstart_lat_deg = 50.0\nstart_lon_deg = 0.0\nend_lat_deg = 50.0\n"
                        "end_lon_deg = 0.0\n", "same point"),
    "manoeuvre_before_start.toml": (ROUTE + '[[route.manoeuvres]]\nkind = "turn"\nstart_s = -120.0\n'
                                    'duration_s = 60.0\nchange = 10.0\n', "start_s"),
    "climb_underground.toml": (ROUTE + '[[route.manoeuvres]]\nkind = "climb"\nstart_s = 10.0\n'
                               'duration_s = 60.0\nchange = -5000.0\n', "route.altitude_m + climbs"),
}


@pytest.mark.parametrize("args, words", [
    (["run", "--duration", "inf"], ["--duration", "78", "time tag"]),
    (["run", "--duration", "1e300"], ["--duration"]),
    (["run", "--duration", "1e-9"], ["--duration", "0.005"]),   # less than one 200 Hz IMU sample
    (["run", "--scenario", "turn.toml"], ["turn.toml", "change", "3600"]),
    (["run", "--scenario", "rate_high.toml"], ["imu.rate_hz", "5896"]),
])
def test_what_would_hang_is_refused_at_start_up(tmp_path, args, words):
    for name, (text, _) in SCENARIOS.items():
        (tmp_path / name).write_text(text)
    t0 = time.monotonic()
    p = qhil(args + ["--out", "out"], tmp_path, timeout=20)
    one_line_error(p, *words)
    assert time.monotonic() - t0 < 15
    assert not (tmp_path / "out").exists()


def test_a_missing_can_interface_fails_at_once(tmp_path):
    t0 = time.monotonic()
    p = qhil(["run", "--can", "socketcan:doesnotexist", "--out", "out"], tmp_path, timeout=20)
    one_line_error(p, "doesnotexist", "no network interface")
    assert time.monotonic() - t0 < 15
    assert not (tmp_path / "out").exists()


# -- scenario values out of physical range -------------------------------------------------------------------------
@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_a_scenario_value_out_of_range_is_one_line(tmp_path, name):
    text, key = SCENARIOS[name]
    (tmp_path / name).write_text(text)
    p = qhil(["run", "--scenario", name, "--duration", "5", "--out", "out"], tmp_path)
    one_line_error(p, name, key)
    assert not (tmp_path / "out").exists()


def test_a_recording_into_a_directory_not_yet_made_is_made_there(tmp_path):
    """The README's main command on a fresh clone records into out/run/, which does not exist yet: the
    recorder makes it (it is probed first, so an impossible one is still a one-line error)."""
    p = qhil(["run", "--duration", "2", "--mavlink", "", "--record", "new/sub/run.mcap", "--out", "o"], tmp_path,
             timeout=120)
    assert p.returncode == 0, p.stderr
    assert (tmp_path / "new" / "sub" / "run.mcap").read_bytes()[:8] == b"\x89MCAP0\r\n"  # the MCAP magic
    one_line_error(qhil(["run", "--duration", "2", "--record", "/proc/qhil-no/run.mcap", "--out", "o2"], tmp_path),
                   "--record", "/proc")


def test_the_scenario_output_rate_is_not_taken_silently_by_the_services(tmp_path):
    """A scenario's ``[navigator] output_rate_hz`` sets the batch navigator's rows; ``qhil run`` publishes at
    ``--rate``.  A scenario that changes it gets one line saying which rate the run uses, and the run's
    solutions come at ``--rate`` (10 Hz by default: 2 s of flight are 20 rows, the count derived from the rate,
    not read from a run); the shipped scenario, at the default 1 Hz, gets no such line."""
    (tmp_path / "fast.toml").write_text(ROUTE + "[navigator]\noutput_rate_hz = 50.0\n")
    p = qhil(["run", "--scenario", "fast.toml", "--duration", "2", "--mavlink", "", "--out", "out"], tmp_path,
             timeout=120)
    assert p.returncode == 0, p.stderr
    notes = [ln for ln in p.stderr.splitlines() if "output_rate_hz" in ln]
    assert len(notes) == 1 and "50 Hz" in notes[0] and "--rate 10 Hz" in notes[0] and "--rate 50" in notes[0], p.stderr
    assert len(np.load(tmp_path / "out" / "run_solutions.npz")["t_ns"]) == 2 * 10
    p = qhil(["run", "--scenario", "fast.toml", "--duration", "2", "--rate", "50", "--mavlink", "", "--out", "o50"],
             tmp_path, timeout=120)
    assert p.returncode == 0 and "output_rate_hz" not in p.stderr, p.stderr  # the rates agree: nothing to say
    assert len(np.load(tmp_path / "o50" / "run_solutions.npz")["t_ns"]) == 2 * 50
    p = qhil(["run", "--duration", "2", "--mavlink", "", "--out", "o1"], tmp_path, timeout=120)
    assert p.returncode == 0 and "output_rate_hz" not in p.stderr, p.stderr


# -- command-line values, fault files, output paths ----------------------------------------------------------------
@pytest.mark.parametrize("args, words", [
    (["run", "--checkpoint-period", "-1"], ["--checkpoint-period"]),
    (["run", "--rate", "1e9"], ["--rate", "Hz"]),
    (["run", "--seed", "-1"], ["--seed"]),
    (["imu", "--can", "virtual:x", "--speed", "inf"], ["--speed"]),
    (["replay", GOLDEN, "--check", "--tol-position", "-1"], ["--tol-position"]),
    (["replay", GOLDEN, "--check", "--nav-set", "bogus=1"], ["--nav-set bogus", "known:"]),
    (["replay", GOLDEN, "--check", "--nav-set", "gyro_bias_walk=abc"], ["gyro_bias_walk", "number"]),
    (["replay", GOLDEN, "--check", "--nav-set", "gyro_bias_walk=-1"], ["gyro_bias_walk"]),
    (["reproduce", "--out", "study", "--workers", "0"], ["--workers"]),
    (["faults", "--only", "nonexistent"], ["nonexistent", "known:"]),
    (["run", "--faults", "number.toml"], ["faults", "[faults] table"]),
    (["run", "--faults", "misnamed.toml"], ["fault", "unknown table"]),
    (["run", "--faults", "adir"], ["adir", "directory"]),
    (["run", "--fault", "imu_burst_rate=1e9"], ["imu_burst_rate"]),
    (["run", "--record", "adir"], ["--record", "directory"]),
    (["run", "--record", "/proc/qhil.mcap"], ["--record", "/proc"]),
    (["run", "--out", "afile"], ["--out", "not a directory"]),
    (["run", "--out", "/proc/qhil-out"], ["--out", "/proc"]),
    (["run", "--checkpoint", "adir"], ["--checkpoint", "directory"]),
    (["run", "--zenoh", "tcp/0.0.0.0:7447"], ["--zenoh", "embedded"]),   # used to be ignored silently
    (["run", "--zenoh", "garbage"], ["--zenoh"]),
    (["run", "--mavlink", "/dev/doesnotexist"], ["/dev/doesnotexist"]),  # was "No module named 'serial'"
    (["replay", GOLDEN], ["nothing to replay onto"]),                    # sent 0 messages, exit 0
    # a fleet (services/emulators/fleet.py): identities that do not fit the ICD's 11-bit blocks or MAVLink's one byte
    (["run", "--vehicles", "0"], ["--vehicles"]),
    (["run", "--vehicles", "3", "--base-id", "0x7E0"], ["--vehicles 3", "2 vehicles fit"]),  # 0x7E0, 0x7F0
    (["run", "--vehicles", "2", "--system-id", "255"], ["--vehicles 2", "1 vehicle fit"]),
    (["run", "--base-id", "0x105"], ["--base-id", "0x105", "multiple of 0x10"]),
    (["run", "--base-id", "0x800"], ["--base-id", "0x800"]),
    (["navigator", "--can", "virtual:x", "--base-id", "abc"], ["--base-id", "abc"]),
    (["run", "--vehicles", "2", "--checkpoint", "ck.npz"], ["--checkpoint", "one vehicle"]),
    (["replay", GOLDEN, "--check", "--vehicle", "qhil9"], ["--vehicle qhil9", "qhil1"]),
])
def test_a_bad_option_is_one_line(tmp_path, args, words):
    (tmp_path / "number.toml").write_text("faults = 3\n")
    (tmp_path / "misnamed.toml").write_text("[fault]\nimu_loss_rate = 0.1\n")
    (tmp_path / "adir").mkdir()
    (tmp_path / "afile").write_text("x")
    before = files_in(tmp_path)
    p = qhil(args + ([] if "--out" in args or args[0] != "run" else ["--out", "out"]) +
             (["--duration", "5"] if args[0] == "run" else []), tmp_path)
    one_line_error(p, *words)
    assert files_in(tmp_path) == before  # nothing written, nothing half-written


# -- checkpoints --------------------------------------------------------------------------------------------------
def _checkpoint(tmp_path) -> Path:
    """A real checkpoint of seed 1 (a 2 s run)."""
    ck = tmp_path / "nav.ckpt"
    p = qhil(["run", "--duration", "2", "--mavlink", "", "--checkpoint", ck, "--out", "o1"], tmp_path, timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    return ck


def _rewrite(ck: Path, change) -> None:
    from services.navigator import checkpoint
    arrays, meta = checkpoint.read(ck)
    arrays, meta = change(arrays, meta)
    ck.write_bytes(checkpoint.encode(arrays, meta))


def test_checkpoints_another_seed_nan_state_and_a_list_meta_are_refused(tmp_path):
    from services.navigator import checkpoint
    ck = _checkpoint(tmp_path)
    _rewrite(ck, lambda arrays, meta: (arrays, {**meta, "finished": False}))  # as if killed mid-run
    ok = ck.read_bytes()
    p = qhil(["run", "--duration", "2", "--mavlink", "", "--checkpoint", ck, "--seed", "5", "--out", "o2"], tmp_path)
    one_line_error(p, "written by another run", "seed")

    def nan(arrays, meta):
        arrays["core.nav"] = np.array(arrays["core.nav"], float)
        arrays["core.nav"].flat[0] = np.nan
        return arrays, meta

    def huge(arrays, meta):
        arrays["err_p"] = np.full_like(arrays["err_p"], 1e300)
        return arrays, meta

    for change, word in ((nan, "NaN"), (huge, "beyond")):
        ck.write_bytes(ok)
        _rewrite(ck, change)
        p = qhil(["run", "--duration", "2", "--mavlink", "", "--checkpoint", ck, "--out", "o3"], tmp_path)
        one_line_error(p, "--checkpoint", word)
    # a sound digest over a payload whose meta is a list (written by something else)
    buf = io.BytesIO()
    np.savez(buf, meta=np.array(json.dumps([1, 2, 3])))
    payload = buf.getvalue()
    ck.write_bytes(checkpoint.MAGIC + hashlib.sha256(payload).digest() + payload)
    p = qhil(["run", "--duration", "2", "--mavlink", "", "--checkpoint", ck, "--out", "o4"], tmp_path)
    one_line_error(p, "--checkpoint", "meta")


# -- recordings ---------------------------------------------------------------------------------------------------
BAD_FILES = {"empty.mcap": b"", "random.mcap": np.random.default_rng(15).bytes(5000), "text.mcap": b"hello\n"}


@pytest.mark.parametrize("kind", ["empty.mcap", "random.mcap", "text.mcap", "missing.mcap", "adir"])
@pytest.mark.parametrize("command", ["recover", "export-can", "replay"])
def test_a_file_that_is_not_a_recording_is_one_line_and_writes_nothing(tmp_path, command, kind):
    for name, data in BAD_FILES.items():
        (tmp_path / name).write_bytes(data)
    (tmp_path / "adir").mkdir()
    before = files_in(tmp_path)
    args = {"recover": ["recover", kind, "fixed.mcap"], "export-can": ["export-can", kind, "out.log"],
            "replay": ["replay", kind, "--check"]}[command]
    p = qhil(args, tmp_path)
    one_line_error(p, kind)
    assert files_in(tmp_path) == before


def test_recover_onto_its_input_refuses_and_leaves_it(tmp_path):
    f = tmp_path / "rec.mcap"
    f.write_bytes(GOLDEN.read_bytes())
    digest = sha(f)
    p = qhil(["recover", "rec.mcap", "rec.mcap"], tmp_path)
    one_line_error(p, "the output is the input")
    p = qhil(["recover", "rec.mcap", "./sub/../rec.mcap"], tmp_path)  # the same file by another name
    assert p.returncode == 2
    assert sha(f) == digest
    assert files_in(tmp_path) == {"rec.mcap"}


@pytest.mark.parametrize("command", [["run", "--duration", "1", "--mavlink", "", "--record", "old.mcap"],
                                     ["record", "old.mcap", "--max-wall", "1"]], ids=["run --record", "record"])
def test_a_recording_is_not_written_over_an_existing_file(tmp_path, command):
    old = tmp_path / "old.mcap"
    old.write_bytes(GOLDEN.read_bytes())
    digest = sha(old)
    p = qhil(command, tmp_path)
    one_line_error(p, "old.mcap", "exists", "--overwrite")
    assert sha(old) == digest
    assert files_in(tmp_path) == {"old.mcap"}


def test_overwrite_replaces_the_old_recording_only_once_the_new_one_is_finished(tmp_path):
    """With --overwrite the new recording is written beside the old file: while it is written (and
    after a crash) the old file is untouched; once finished, it replaces the old one."""
    from services.bus.common import RunOptions
    from services.bus.connections import open_can
    from services.recording.recorder import Recorder
    from services.recording.store import read
    old = tmp_path / "old.mcap"
    old.write_bytes(GOLDEN.read_bytes())
    digest = sha(old)
    with pytest.raises(FileExistsError, match="--overwrite"):
        Recorder(old, None, [], RunOptions(vehicle="t1"), None)
    rec = Recorder(old, None, [("bus0", open_can("virtual:overwrite-test"))], RunOptions(vehicle="t1"), None,
                   overwrite=True, flush_period_s=0.05).start()
    tx = open_can("virtual:overwrite-test")
    import can
    tx.send(can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False))
    deadline = time.monotonic() + 60
    while rec.received < 1 and time.monotonic() < deadline:  # until the recorder has the frame
        time.sleep(0.02)
    assert sha(old) == digest and (tmp_path / "old.mcap.partial").exists()
    rec.stop()
    tx.shutdown()
    assert files_in(tmp_path) == {"old.mcap"}
    topics = read(old).topics()
    assert topics.get("/can/bus0") == 1, topics  # the new recording, with its one frame, not the golden


@pytest.fixture(scope="module", params=["data", "framing"])
def damaged(tmp_path_factory, request):
    """The golden recording with 16 bytes flipped: in the middle of the file (inside one chunk's compressed
    data: its CRC / zstd check fails) or over a chunk record's opcode and length (the stream cannot go on;
    the summary's chunk index says where the next chunks are)."""
    from mcap.reader import SeekingReader
    d = tmp_path_factory.mktemp("damaged")
    data = bytearray(GOLDEN.read_bytes())
    at = len(data) // 2
    if request.param == "framing":
        with open(GOLDEN, "rb") as f:
            chunks = sorted(SeekingReader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
        at = chunks[len(chunks) // 2].chunk_start_offset
    for i in range(16):
        data[at + i] ^= 0xFF
    (d / "bad.mcap").write_bytes(bytes(data))
    return d


def test_a_damaged_chunk_is_named_skipped_and_the_rest_kept(damaged):
    from services.recording import store as recording
    good = recording.read(GOLDEN)
    bad = recording.read(damaged / "bad.mcap")
    chunks = [x for x in bad.damaged if x.kind == "chunk"]
    assert len(chunks) == 1
    lost = chunks[0]
    # what the message index says the chunk held is exactly what is missing; everything else is there
    assert lost.messages and len(bad.messages) + lost.messages == len(good.messages)
    outside = [m for m in good.messages if not lost.start_ns <= m[1] <= lost.end_ns]
    assert len(outside) == len(bad.messages)
    assert [m[1:] for m in outside] == [m[1:] for m in bad.messages]


def test_recover_and_export_can_carry_on_past_a_damaged_chunk(damaged):
    from services.recording import store as recording
    digest = sha(damaged / "bad.mcap")
    good = recording.read(GOLDEN)
    p = qhil(["recover", "bad.mcap", "fixed.mcap"], damaged, timeout=60)
    assert p.returncode == 0, p.stderr
    assert "chunk" in p.stderr and "messages skipped" in p.stderr and "log time" in p.stderr
    assert "skipped 1 damaged chunk" in p.stdout and "left as it was" in p.stdout
    fixed = recording.read(damaged / "fixed.mcap")
    assert not fixed.damaged
    kept = int(p.stdout.split("kept ")[1].split()[0])
    assert kept == len(fixed.messages) > len(good.messages) // 2
    assert sha(damaged / "bad.mcap") == digest  # the input is untouched
    n_can = sum(n for t, n in good.topics().items() if t.startswith("/can/"))
    p = qhil(["export-can", "bad.mcap", "out.log"], damaged, timeout=60)
    assert p.returncode == 1  # written, but incomplete: said, not hidden behind exit 0
    assert "damaged chunk" in p.stderr.splitlines()[-1]
    frames = int(p.stdout.split("qhil export-can: ")[1].split()[0])
    n_can_fixed = sum(n for t, n in fixed.topics().items() if t.startswith("/can/"))
    assert frames == n_can_fixed and n_can // 2 < frames < n_can
    assert len((damaged / "out.log").read_text().splitlines()) >= frames
    assert not [f for f in os.listdir(damaged) if "partial" in f or f.endswith(".tmp")]


def test_replay_check_names_the_damaged_chunk_in_its_report(damaged):
    """A check of a damaged recording fails (what the chunk held is missing) and its report says why,
    with the number of messages the chunk held (its message index), not only "epochs differ"."""
    from services.recording import store as recording
    lost = [x for x in recording.read(damaged / "bad.mcap").damaged if x.kind == "chunk"][0]
    p = qhil(["replay", "bad.mcap", "--check"], damaged, timeout=120)
    assert p.returncode == 1, p.stdout + p.stderr
    notes = [ln for ln in p.stdout.splitlines() if "damaged recording" in ln]
    assert len(notes) == 1 and f"{lost.messages} messages skipped" in notes[0], p.stdout


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_long_run_stops_on_a_signal_within_a_second_even_while_it_computes_its_flight(tmp_path, sig):
    """A 100000 s flight (allowed: under the time tag's 78 h) takes minutes to compute before the services start;
    a signal then ends the command at once, cleanly (exit 0, as the README promises) with one line."""
    p = popen([sys.executable, "-m", "services.cli.app", "run", "--duration", "100000", "--out", "out"],
              cwd=tmp_path, stderr=subprocess.PIPE, text=True,
              # a crash in native code is shown with its Python stack (seen once: SIGSEGV on SIGINT)
              env={**os.environ, "PYTHONPATH": str(ROOT), "PYTHONFAULTHANDLER": "1"})
    try:
        # qhil run makes its --out directory after its imports and checks, just before it computes the flight
        # (services/cli/commands.py _cmd_run): waited for, not a fixed sleep, so a busy machine still signals it there
        deadline = time.monotonic() + 120.0
        while not (tmp_path / "out").is_dir():
            assert p.poll() is None, p.stderr.read()
            assert time.monotonic() < deadline, "qhil run did not make its --out directory within 120 s"
            time.sleep(0.05)
        time.sleep(1.0)  # well inside the flight's minutes of computing
        assert p.poll() is None
        t0 = time.monotonic()
        p.send_signal(sig)
        p.wait(10)
        assert time.monotonic() - t0 < 2.0
        err = p.stderr.read()
        assert "Traceback" not in err, err
        assert p.returncode == 0 and err.strip().splitlines() == [
            "qhil: stopped while computing the flight; nothing was started"], (p.returncode, err[-3000:])
    finally:
        kill_group(p)  # stopped or not (a failed check): it and anything it started, waited for (30 s at most)
