"""Navigator checkpoint and restart; peers killed and restarted (issue 6).

(a) a checkpoint taken mid-flight and restored into a fresh service gives, from
    that point, the solutions of the uninterrupted run to the last bit (and both
    equal the batch core over the same inputs);
(b) checkpoint writes killed with SIGKILL at random moments never leave a file
    that fails to load; a corrupt or foreign file is refused with one line;
(c) a navigator stopped without a final checkpoint (as SIGKILL leaves it) and
    replaced by a fresh service on the same file resumes: same epoch, restart
    flag, counter and text in NavStatus, IMU gap bridged, calibration goes on;
(d) the cold-atom emulator, a real process on Zenoh tcp/127.0.0.1, killed with
    SIGKILL mid-run and started again: the navigator carries on degraded, the
    new emulator rejoins the running epoch skipping past windows, and
    calibration resumes.

Buses: python-can ``virtual`` (in-process) and Zenoh on 127.0.0.1 only.
"""
from __future__ import annotations

import dataclasses
import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from hil import cold_atom, kernel as kn, scenario
from hil.study import montecarlo
from hil.navigator import Navigator, windows_array
from protocols import imu_can, zenoh_messages as zm
from protocols.nav_flags import NavFlags
from bounds import bridging_sigma_m
from procs import kill_group, popen
from services.navigator import checkpoint as ckpt
from services.bus.common import JOIN_LATE_S, RunOptions
from services.navigator.service import NavigatorService

DURATION_S = 60.0
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def scn():
    return scenario.load("brighton-edinburgh")


@pytest.fixture(scope="module")
def flight(scn):
    return montecarlo.Flight(scn, DURATION_S)


# -- (a) round trip, driven without buses ------------------------------------------------
class _Session:
    """Stands in for a Zenoh session: keeps what is put."""

    def __init__(self):
        self.puts = []

    def put(self, key, payload, **kw):
        self.puts.append((key, bytes(payload)))


class _Watch:
    alive = {"imu-emulator", "cold-atom-emulator", "altimeter-emulator"}
    done: dict = {}

    def finished(self, names):
        return False


def _events(scn, flight):
    """Every input as the service gets it, in arrival order: (arrival ns, kind, message)."""
    rngs = montecarlo.realisation_rngs(1, 0)
    imu = flight.measured_imu(scn.imu.grade, scn.imu.noise_convention, rngs)
    dth, dv, sat = imu_can.ImuEncoder().quantise_batch(imu[:, :3], imu[:, 3:])
    ev = []
    for k, t in enumerate(flight.imu_t.tolist()):
        counts = imu_can.ImuCounts(k & 0xFFFF, t, tuple(map(int, dth[k])), tuple(map(int, dv[k])),
                                   int(imu_can.NOMINAL_STATUS | int(sat[k])))
        ev.append((t, 0, "imu", imu_can.decode_fd(imu_can.encode_fd(counts))))
    cfg = scn.cold_atom
    m = cold_atom.observe(cfg, flight.windows(cfg), cfg.draw_misalignment(rngs["misalignment"]), rngs["cold_atom_noise"])
    for k in range(len(m.t0)):
        for sensor, vals, ok in (("gyro", m.gyro, m.gyro_valid), ("accel", m.accel, m.accel_valid)):
            ok = bool(ok[k])
            nan3 = (float("nan"),) * 3
            sig = m.gyro_sigma if sensor == "gyro" else m.accel_sigma
            msg = zm.ColdAtomMeasurement(sensor, 0, k, int(m.t0[k]), int(m.t1[k]),
                                         tuple(map(float, vals[k])) if ok else nan3, (float(sig),) * 3 if ok else nan3, ok)
            ev.append((int(m.t1[k]), 1, f"cold_atom_{sensor}", msg))
    h = flight.altitude(rngs["altimeter"])
    for k, t in enumerate(flight.alt_t.tolist()):
        # the accuracy the emulator states with each fix (services/emulators/sensors.py)
        ev.append((t, 2, "altimeter", zm.AltimeterSample(k, t, float(h[k]), scn.altimeter.accuracy_m, True)))
    ev.sort(key=lambda e: (e[0], e[1]))
    return [(kind, msg) for _, _, kind, msg in ev]


def _service(scn, session, checkpoint=None):
    return NavigatorService(scn, RunOptions(duration_s=DURATION_S), None, session, None, rate_hz=10.0,
                            checkpoint=checkpoint)


def _drive(svc, events, step=37, offset=0):
    """Hand ``events`` to the service, advancing it after every ``step``-th event (counted from ``offset``)."""
    watch = _Watch()
    for i, (kind, msg) in enumerate(events, offset):
        svc._handle(kind, msg)
        if i % step == step - 1:
            svc._emit(svc.nav.advance(svc.horizon(watch)))


def _solutions(session):
    return [zm.decode(zm.NavSolution, p) for k, p in session.puts if k.endswith("nav/solution")]


def _bits(sol):
    """Everything of a NavSolution but its flags: its encoding with flags 0 (exact bytes of every float)."""
    return zm.encode(dataclasses.replace(sol, flags=0))


def _with_faults(events, seed=5):
    """The same inputs as a faulty bus delivers them: IMU samples lost (1 %), duplicated (0.5 %), swapped
    with the next (0.5 %), a stretch of 15 frozen samples, a saturated one; cold-atom windows repeated."""
    rng = np.random.default_rng(seed)
    imu_k = [i for i, (kind, _) in enumerate(events) if kind == "imu"]
    frozen = events[imu_k[3000]][1]
    for i in imu_k[3001:3016]:
        m = events[i][1]
        events[i] = ("imu", dataclasses.replace(m, dtheta=frozen.dtheta, dv=frozen.dv))
    i = imu_k[4000]
    events[i] = ("imu", dataclasses.replace(events[i][1], status=events[i][1].status | imu_can.ImuStatus.GYRO_SATURATED))
    out, skip = [], False
    for i, ev in enumerate(events):
        if skip:
            skip = False
            continue
        u = rng.random()
        if ev[0] == "imu" and u < 0.01:
            continue
        if ev[0] == "imu" and u < 0.015 and i + 1 < len(events) and events[i + 1][0] == "imu":
            out += [events[i + 1], ev]
            skip = True
            continue
        out.append(ev)
        if (ev[0] == "imu" and u < 0.02) or (ev[0].startswith("cold_atom") and u < 0.1):
            out.append(ev)
    return out


@pytest.mark.parametrize("faults, without_vertical", [(False, False), (True, False), (False, True)],
                         ids=["clean", "faults", "clean-checkpoint-without-vertical"])
def test_checkpoint_round_trip_is_bitwise_identical(tmp_path, scn, flight, faults, without_vertical):
    """... and a checkpoint written before the vertical accuracy model (no ``vertical`` entry) restores it
    from the core's last fix and queued fixes: the altimeter here is periodic, so the same accuracies."""
    events = _events(scn, flight)
    step = 37
    split = len(events) * 11 // 20 // step * step + 20  # mid-flight, with inputs queued and not yet integrated
    if faults:
        events = _with_faults(events)
        # where the reorder buffer holds a sample: just after the first of a swapped pair arrived
        split = next(i + 1 for i in range(split, len(events)) if events[i][0] == events[i + 1][0] == "imu"
                     and events[i][1].t_ns > events[i + 1][1].t_ns)
    whole = _Session()
    a = _service(scn, whole)
    _drive(a, events, step)
    a._emit(a.nav.advance(a.horizon(_Watch(), final=True)))

    path = tmp_path / "nav.ckpt"
    first = _Session()
    b = _service(scn, first, str(path))
    _drive(b, events[:split], step)
    assert b.nav.queued_imu, "the split should leave queued IMU rows"
    if faults:
        assert len(b.gate._reorder) == 1, "the split should leave a sample held for reordering"
        c = b.counters.snapshot()
        assert all(c.get(f"imu.rejected.{r}") for r in ("duplicate", "stuck", "saturated")) and c["imu.bridged"]
    b.save_checkpoint({"epoch_wall_ns": 123, "speed": 1.0})
    t_ck = b.nav.t_ns
    if without_vertical:
        arrays, meta = ckpt.read(path)
        del meta["vertical"]
        ckpt.write_atomic(path, ckpt.encode(arrays, meta))

    rest = _Session()
    c = _service(scn, rest, str(path))
    assert c.restarts == 1 and c.resumed_epoch == {"epoch_wall_ns": 123, "speed": 1.0}
    _drive(c, events[split:], step, split)  # the same blocks as the whole run
    c._emit(c.nav.advance(c.horizon(_Watch(), final=True)))

    sa = [s for s in _solutions(whole) if s.t_ns > t_ck]
    sc = _solutions(rest)
    assert len(sc) == len(sa) > 100
    assert [_bits(s) for s in sc] == [_bits(s) for s in sa]
    assert all(s.flags & NavFlags.RESTARTED_FROM_CHECKPOINT for s in sc)
    assert not any(s.flags & NavFlags.RESTARTED_FROM_CHECKPOINT for s in sa)
    assert c.nav.counters == a.nav.counters
    # the restored counters carry on: by reason, the uninterrupted run's, plus the restart itself
    assert {k: v for k, v in c.counters.snapshot().items() if k != "navigator.restarts"} == a.counters.snapshot()
    assert c.counters.c["navigator.restarts"] == 1

    # the service streaming in blocks equals the core run over the whole flight at once (with faults,
    # the gate's bridged rows and rejected repeats sit between the two: tests/test_input_gate.py)
    if faults:
        return
    imu_t, imu = a.received_imu()
    wins = {}
    for kind, msg in events:
        if kind.startswith("cold_atom"):
            wins.setdefault((msg.t0_ns, msg.t1_ns), []).append(msg)
    batch = Navigator(scn.navigator_config(output_rate_hz=10.0), a.initial)
    for (t0, t1), msgs in wins.items():
        for msg in msgs:
            batch.add_cold_atom(msg.sensor, t0, t1, msg.integral, msg.sigma, msg.valid)
    for t, row in zip(imu_t, imu):
        batch.add_imu(int(t), row)
    for t, h in a.alt_log:
        batch.add_altitude(t, h)
    ref = batch.advance(int(imu_t[-1]))
    got = a.all_solutions()
    assert np.array_equal(ref.t_ns, got.t_ns) and np.array_equal(ref.rows, got.rows)


# -- (b) atomicity and bad files -------------------------------------------------------------
WRITER = textwrap.dedent("""
    import sys, numpy as np
    sys.path.insert(0, sys.argv[2])
    from services.navigator import checkpoint as ckpt
    rng = np.random.default_rng(int(sys.argv[3]))
    i = 0
    while True:
        n = int(rng.integers(1, 200_000))
        ckpt.write_atomic(sys.argv[1], ckpt.encode({"x": np.full(n, float(i))}, {"version": ckpt.VERSION, "i": i, "n": n}))
        i += 1
""")


def _check_file(path):
    arrays, meta = ckpt.read(path)
    assert arrays["x"].shape == (meta["n"],) and np.all(arrays["x"] == meta["i"])
    return meta["i"]


def test_checkpoint_writes_killed_midway_always_leave_a_loadable_file(tmp_path):
    path = tmp_path / "c.ckpt"
    script = tmp_path / "writer.py"
    script.write_text(WRITER)
    rng = np.random.default_rng(7)
    reads = 0
    for trial in range(5):
        p = popen([sys.executable, str(script), str(path), str(ROOT), str(trial)])
        try:
            deadline = time.monotonic() + 60
            while not path.exists() and time.monotonic() < deadline:  # the first write (after imports)
                time.sleep(0.01)
            t_end = time.monotonic() + 0.3 + 0.5 * rng.random()
            while time.monotonic() < t_end:  # a concurrent reader only ever sees whole checkpoints
                if path.exists():
                    _check_file(path)
                    reads += 1
        finally:
            p.send_signal(signal.SIGKILL)  # the writer killed at a random moment (the test's point)
            kill_group(p, 10)
        _check_file(path)
    assert reads > 20


def test_bad_checkpoint_files_are_refused_with_one_line(tmp_path, scn):
    path = tmp_path / "nav.ckpt"
    b = _service(scn, _Session(), str(path))
    b.save_checkpoint({"epoch_wall_ns": 1, "speed": 1.0})
    good = path.read_bytes()
    for name, data, words in (("truncated", good[:len(good) // 2], "corrupt"), ("flipped", good[:-5] + b"x" + good[-4:],
                              "corrupt"), ("alien", b"hello world" * 9, "not a qhil checkpoint")):
        path.write_bytes(data)
        with pytest.raises(ckpt.CheckpointError, match=words) as e:
            _service(scn, _Session(), str(path))
        assert "\n" not in str(e.value), name
    path.write_bytes(good)
    with pytest.raises(ckpt.CheckpointError, match="another run"):  # another vehicle's (or configuration's) state
        NavigatorService(scn, RunOptions(duration_s=DURATION_S, vehicle="other"), None, _Session(), None,
                         rate_hz=10.0, checkpoint=str(path))
    path.write_bytes(good[:100])
    r = subprocess.run([sys.executable, "-m", "services.cli.app", "navigator", "--can", "virtual:x", "--zenoh",
                        f"tcp/127.0.0.1:{_free_port()}", "--listen", "--duration", str(DURATION_S),
                        "--checkpoint", str(path)], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and "corrupt" in r.stderr, r.stderr


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_peer_that_hears_the_epoch_after_its_time_is_late_only_if_it_began_listening_after_the_issue():
    """Start-up on a starved machine: an emulator the navigator waited for may hear the epoch after the
    epoch's own time.  It must still send everything (it is at the run's start); only one that began
    listening after the epoch was issued (a restart) joins late and skips what is overdue.  Real Zenoh
    session on tcp/127.0.0.1; the start documents are published as the navigator publishes them."""
    from services.bus.common import EmulatorStartup, publish_json
    from services.bus.connections import open_zenoh
    stop = threading.Event()
    with open_zenoh(f"tcp/127.0.0.1:{_free_port()}", True) as session:
        key = zm.key_clock_start("qhil1")
        with EmulatorStartup(session, "qhil1", ["imu-emulator"]) as waited_for:
            issued = time.time_ns()
            time.sleep(0.05)  # the epoch (0.01 s after issue) is past before anyone hears it
            publish_json(session, key, {"epoch_wall_ns": issued + 10_000_000, "speed": 1.0,
                                        "issued_wall_ns": issued})
            assert waited_for.wait(stop, 10) is not None
            assert time.time_ns() > issued + 10_000_000 and not waited_for.late
            with EmulatorStartup(session, "qhil1", ["cold-atom-emulator"]) as restarted:
                publish_json(session, key, {"epoch_wall_ns": issued + 10_000_000, "speed": 1.0,
                                            "issued_wall_ns": issued})  # the navigator's repeat
                assert restarted.wait(stop, 10) is not None and restarted.late
        # a start document that does not say when it was issued: heard after the epoch is late
        with EmulatorStartup(session, "qhil1", ["altimeter-emulator"]) as old:
            publish_json(session, key, {"epoch_wall_ns": time.time_ns() - 10_000_000, "speed": 1.0})
            assert old.wait(stop, 10) is not None and old.late


# -- (c), (d): live services on the in-process virtual CAN bus and Zenoh on 127.0.0.1 ------------
SPEED = 20.0


def _wait(cond, timeout_s, what):
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.01)


class _Collector:
    def __init__(self, session, vehicle="qhil1"):
        keys = zm.VehicleKeys(vehicle)
        self.status, self.solutions, self.epochs, self.gyro = [], [], [], []
        self._subs = [
            session.declare_subscriber(keys.nav_status, lambda s: self.status.append(
                zm.decode(zm.NavStatus, bytes(s.payload.to_bytes())))),
            session.declare_subscriber(keys.nav_solution, lambda s: self.solutions.append(
                zm.decode(zm.NavSolution, bytes(s.payload.to_bytes())))),
            session.declare_subscriber(f"qhil/{vehicle}/clock/start", lambda s: self.epochs.append(
                json.loads(bytes(s.payload.to_bytes()))["epoch_wall_ns"])),
            session.declare_subscriber(keys.cold_atom_gyro, lambda s: self.gyro.append(
                (time.monotonic(), zm.decode(zm.ColdAtomMeasurement, bytes(s.payload.to_bytes())).seq)))]

    def close(self):
        for s in self._subs:
            s.undeclare()


def _start(target, *args):
    t = threading.Thread(target=target, args=args, daemon=True)
    t.start()
    return t


KILLED_SPEED = 5.0
"""The killed-navigator test's speed factor: 60 s of flight in 12 s of wall."""


def test_navigator_killed_and_restarted_resumes_from_its_checkpoint(tmp_path, scn, flight):
    from services.bus.connections import open_can, open_zenoh
    from services.emulators.sensors import AltimeterEmulator, ColdAtomEmulator, ImuEmulator
    # 5x, not SPEED: the emulators must still be streaming when the second navigator starts, however far
    # the first lags them on a busy machine (at 20x the 60 s flight ended 3 s of wall in, and a lag of
    # 2 s at data time 20 s, seen in a full run beside other work, left no emulator alive to resume on)
    speed = KILLED_SPEED
    options = RunOptions(speed=speed, duration_s=DURATION_S)
    path = tmp_path / "nav.ckpt"
    channel = f"virtual:restart-{os.getpid()}"
    stop_emu = threading.Event()
    with open_zenoh(None, True) as session, open_can(channel) as bus_tx:
        col = _Collector(session)
        emus = [ImuEmulator(flight, options, bus_tx, session), ColdAtomEmulator(flight, options, session),
                AltimeterEmulator(flight, options, session)]
        bus1 = open_can(channel)
        nav1 = NavigatorService(scn, options, bus1, session, None, rate_hz=10.0, checkpoint=str(path),
                                checkpoint_period_s=0.1)
        stop1 = threading.Event()
        th1 = _start(nav1.run, stop1)
        threads = [_start(e.run, stop_emu) for e in emus]
        try:
            _wait(lambda: nav1.nav.t_ns > 20e9, 60, "20 s of flight")
            nav1.checkpoint_path = None  # what SIGKILL leaves: the last periodic checkpoint, nothing after it
            stop1.set()
            th1.join(10)
            bus1.shutdown()
            arrays, meta = ckpt.read(path)
            time.sleep(0.5)  # the navigator is down; the emulators stream on (2.5 s of data at 5x)
            assert all(t.is_alive() for t in threads)
            bus2 = open_can(channel)
            nav2 = NavigatorService(scn, options, bus2, session, None, rate_hz=10.0, checkpoint=str(path),
                                    checkpoint_period_s=0.1)
            th2 = _start(nav2.run, threading.Event())
            th2.join(60)
            assert not th2.is_alive()
            bus2.shutdown()
        finally:
            stop_emu.set()
            for t in threads:
                t.join(10)
            for e in emus[1:]:
                e.close()
            col.close()
    assert len(set(col.epochs)) == 1  # the restarted navigator re-published the run's own epoch
    assert nav2.restarts == 1 and nav2.counters.c["navigator.restarts"] == 1
    t_gap0, t_gap1 = meta["gate"]["last_imu_t"], nav2.gate.resync_until_ns
    assert (t_gap1 - t_gap0) > 0.5 * speed * 1e9  # the half second of wall the navigator was down, as data time
    assert nav2.counters.c["imu.bridged"] == (t_gap1 - t_gap0) // 5_000_000 - 1
    restarted = [s for s in col.status if s.flags & NavFlags.RESTARTED_FROM_CHECKPOINT]
    assert restarted and "restarted from checkpoint" in restarted[-1].text and "bridged" in restarted[-1].text
    assert restarted[-1].counters["navigator.restarts"] == 1
    sol = nav2.all_solutions()
    assert sol.t_ns[0] - meta["t_ns"] <= 100_000_000 and np.all(np.diff(sol.t_ns) == 100_000_000)
    assert sol.t_ns[-1] >= (DURATION_S - 0.1) * 1e9
    applied = nav2.nav.counters["windows_applied_gyro"] - int(arrays["core.cal"][kn.N_APPLIED_G])
    assert applied > 0.8 * 2.0 * (DURATION_S - t_gap1 * 1e-9 - 1)  # calibration goes on at 2 windows/s
    from services.cli.pipeline import horizontal_errors
    err = horizontal_errors(flight, sol)
    # Bound: the uninterrupted 60 s run's error (0.05 m, tests/test_faults.py's baseline; 0.5 m allows
    # ten times that for this run's own timing) plus 4 sigma of the error that bridging the gap with
    # the last row predicts (tests/bounds.py: linear propagation of the bridged rows' noise).
    gap = (flight.imu_t > t_gap0) & (flight.imu_t < t_gap1)
    bound = 0.5 + 4.0 * bridging_sigma_m(flight.imu_t, gap, DURATION_S)
    assert err[-1] < bound, (f"restart: gap {(t_gap1 - t_gap0) * 1e-9:.2f} s bridged, final horizontal error "
                             f"{err[-1]:.2f} m over the bound {bound:.2f} m (max {err.max():.2f} m)")


CA_SPEED = 4.0
"""Slower than SPEED: a restarted emulator process takes a few wall seconds to start (imports, the flight)."""


def _cold_atom_process(ep: str, log: Path) -> subprocess.Popen:
    return popen([sys.executable, "-m", "services.cli.app", "cold-atom", "--zenoh", ep, "--speed", str(CA_SPEED),
                  "--duration", str(DURATION_S)], cwd=ROOT, stdout=subprocess.DEVNULL,
                 stderr=log.open("w"))


def test_cold_atom_emulator_process_killed_and_restarted_navigator_degrades_then_calibrates_again(scn, flight, tmp_path):
    """(d) The cold-atom emulator is a real ``qhil cold-atom`` process on Zenoh tcp/127.0.0.1, killed
    with SIGKILL (no goodbye: its session's link just drops) and started again."""
    from services.bus.connections import open_can, open_zenoh
    from services.emulators.sensors import AltimeterEmulator, ImuEmulator
    options = RunOptions(speed=CA_SPEED, duration_s=DURATION_S)
    ep = f"tcp/127.0.0.1:{_free_port()}"
    channel = f"virtual:ca-rejoin-{os.getpid()}"
    stop_emu = threading.Event()
    procs = []
    with open_zenoh(ep, True) as session, open_can(channel) as bus_tx, open_can(channel) as bus_rx:
        col = _Collector(session)
        emus = [ImuEmulator(flight, options, bus_tx, session), AltimeterEmulator(flight, options, session)]
        nav = NavigatorService(scn, options, bus_rx, session, None, rate_hz=10.0)
        procs.append(_cold_atom_process(ep, tmp_path / "ca1.log"))
        th = _start(nav.run, threading.Event())  # waits for the emulators' tokens, the process's included
        threads = [_start(e.run, stop_emu) for e in emus]
        try:
            _wait(lambda: nav.nav.t_ns > 15e9, 120, "15 s of flight")
            procs[0].send_signal(signal.SIGKILL)
            procs[0].wait(10)
            applied_at_loss = nav.nav.counters["windows_applied_gyro"]
            _wait(lambda: any(s.flags & NavFlags.DEGRADED for s in col.solutions), 30, "DEGRADED")
            t_degraded = nav.nav.t_ns
            t_ca2 = time.monotonic()
            procs.append(_cold_atom_process(ep, tmp_path / "ca2.log"))
            th.join(120)
            assert not th.is_alive()
            assert procs[1].wait(30) == 0, (tmp_path / "ca2.log").read_text()
        finally:
            stop_emu.set()
            for p in procs:
                kill_group(p)  # exited (killed or done), or left running by a failed check: 30 s at most
            for t in threads:
                t.join(10)
            emus[1].close()
            col.close()
    assert procs[0].returncode == -signal.SIGKILL
    c = nav.nav.counters
    skipped = min(seq for t, seq in col.gyro if t > t_ca2)  # the new emulator's first window: the ones before it
    skipped_s = skipped / 2.0  # were already past (windows at 2 Hz)
    rejoin_s = max(t_degraded * 1e-9, skipped_s)
    assert skipped_s > 15  # it joined the running epoch, skipping the windows already past
    # and did not flood the navigator with them: at most the windows within JOIN_LATE_S of its join, plus the
    # one (or two) in flight when the navigator's horizon caught it
    assert nav.counters.c["cold_atom_gyro.rejected"] <= JOIN_LATE_S * CA_SPEED * 2.0 + 2
    assert c["windows_applied_gyro"] - applied_at_loss > 0.8 * 2.0 * (DURATION_S - rejoin_s - 1)
    sol = nav.all_solutions()
    assert sol.t_ns[-1] >= (DURATION_S - 0.1) * 1e9 and np.all(np.diff(sol.t_ns) == 100_000_000)
    # DEGRADED says "now": once the sensor is back and calibrating, the solutions are healthy again
    last = [s.flags for s in col.solutions if s.t_ns > (DURATION_S - 5) * 1e9]
    assert last and all(f & NavFlags.COLD_ATOM_GYRO_OK and not f & NavFlags.DEGRADED for f in last)
    print(f"cold-atom rejoin: killed at {applied_at_loss} windows, degraded by {t_degraded * 1e-9:.1f} s, "
          f"{skipped} windows skipped by the new process, {c['windows_applied_gyro']} applied in all")
