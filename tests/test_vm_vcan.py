"""Services as separate processes on a real vcan0 (stock Debian kernel in QEMU) equal the embedded run.

Marker ``vm``; skipped with the reason when qemu, a /boot kernel, busybox or vng
is missing.  It reads the process-mode run of the one guest boot of the ``guest_checks`` fixture
(:data:`vm_harness.FORGERY`, shared with ``tests/test_vm_forgery.py`` and ``tests/test_vm_run_options.py``):
30 s of scenario time at 0.5x (the guest emulates the CPU 20-40x slower) in CAN FD, the IMU frames
authenticated, with a hostile node on the same vcan0 whose every frame the navigator rejects.  Inside the
guest: ``qhil run --can socketcan:vcan0 --zenoh tcp/127.0.0.1:7448 --mavlink udpout:127.0.0.1:14563`` starts
the navigator, the three emulators and a recorder as processes; a separate receiver process
(``tests/mavlink_receiver.py``) records the MAVLink stream into the shared directory.  On the host: the same
scenario, seed, key and duration, embedded, with nothing hostile on its bus.

Equality.  The navigator's output depends on the data only (its horizon), so
the two runs must agree message for message.  Arithmetic must also agree:
the guest's emulated CPU runs numba kernels compiled for a *generic* x86-64
(no FMA), which changes the height by ~1 mm after 20 s against native code,
so the host's embedded run uses the same generic code (``NUMBA_CPU_NAME``);
numpy's own SIMD paths then leave differences ~1e-14 relative, well below one
wire LSB (1e-7 deg, 1 mm, 1 cm/s), which may flip a rounding at most once in a
while: the test allows 1 LSB and requires almost every message bit-equal.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

import mavlink_expect
import mavlink_receiver
import vm_harness as vm

REASON = vm.missing()
pytestmark = [pytest.mark.vm, pytest.mark.skipif(REASON is not None, reason=f"no QEMU guest: {REASON}")]

F = vm.FORGERY
DURATION_S, SPEED, SEED = F["duration_s"], F["speed"], F["seed"]


def test_processes_on_real_vcan0_stream_equals_embedded_run(guest_checks, tmp_path):
    stage = guest_checks["stage"]
    env = dict(os.environ, NUMBA_CPU_NAME="generic", NUMBA_CACHE_DIR=str(stage / "numba"))
    guest_out = vm.finished_run(guest_checks, "forgery", F["timeout_s"])
    emb = tmp_path / "embedded"
    r = subprocess.run([sys.executable, "-m", "services.cli.app", "run", "--duration", str(DURATION_S), "--seed", str(SEED),
                        "--can-auth-key", str(guest_out / "imu.key"), "--mavlink", "", "--out", str(emb)],
                       cwd=vm.ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    run_log = (guest_out / "run.log").read_text()

    nav = np.load(guest_out / "run" / "navigator.npz")
    counters = json.loads(str(nav["counters"]))
    t = nav["imu_t"]
    gaps = [(int(a), int(b)) for a, b in zip(t[:-1], t[1:]) if b - a != 5_000_000][:10]
    why = f"{counters}\nIMU time-tag gaps (ns) among accepted samples: {gaps}\n{run_log}"
    assert counters["imu.received"] == int(DURATION_S * 200) and counters["imu.lost"] == 0, why
    # what was rejected is the hostile node's, every frame of it (sent.json: what it sent), nothing genuine
    sent = json.loads((guest_out / "sent.json").read_text())
    assert counters["imu.rejected"] == sum(sent.values()), why

    ref = np.load(emb / "run_solutions.npz")
    home = float(nav["initial"][2])
    expected = mavlink_expect.global_position_ints(ref["t_ns"], ref["rows"], home)
    got = [m for m in mavlink_receiver.read(guest_out / "mavlink.jsonl") if m["type"] == "GLOBAL_POSITION_INT"]
    assert len(expected) == int(DURATION_S * 10)
    # complete, in order, no duplicates: every solution of the embedded run arrived once
    assert [m["time_boot_ms"] for m in got] == [m["time_boot_ms"] for m in expected]
    cmp = mavlink_expect.compare(got, expected)
    assert all(v <= 1 for v in cmp["worst"].values()), cmp
    assert cmp["differing"] <= len(expected) // 100, cmp
    # the navigator's float solutions agree to rounding
    np.testing.assert_array_equal(nav["t_ns"], ref["t_ns"])
    np.testing.assert_allclose(nav["rows"][:, :3], ref["rows"][:, :3], rtol=0, atol=1e-9,
                               err_msg=f"guest counters {counters}\nthe embedded run's log:\n{r.stderr[-3000:]}")
    for kind in ("ATTITUDE_QUATERNION", "ESTIMATOR_STATUS"):
        assert sum(m["type"] == kind for m in mavlink_receiver.read(guest_out / "mavlink.jsonl")) == len(expected)
