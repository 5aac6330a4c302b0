"""Forgery on a real vcan0: a hostile node wins without authentication and never with it.

Issue 14's attack, as a process of its own on vcan0 beside ``qhil run --can socketcan:vcan0`` (stock
Debian kernel in QEMU, ``tests/vm_harness.py``; the host-side version, in one process on a python-can
virtual bus, is ``tests/test_can_auth.py``).  The node (``tests/hostile_can_node.py``) answers each
genuine FD frame of samples [first, last) at once with the frame for the next sample, prepared from the
one it just saw: next sequence, time tag one period on, the increments with a tilt of TILT_COUNTS about
body x, a valid CRC-32.  At 0.5x the genuine frame for that sample comes 10 ms later.

One run (:data:`vm_harness.FORGERY`): ``qhil run --can-auth-key`` with the node in its keyed mode (the
next frame forged with the genuine MAC copied, forged without an authenticator, or a genuine frame 41
samples old again), recorded by a recorder process on the same vcan0.

- With the key (the live navigator): every frame of the node is rejected by its reason (``mac``,
  ``unauthenticated``, ``stale``), each forged frame collides with the genuine one for its sequence
  (``imu.auth.collisions``), the recorded solutions carry the alarm flag, and the solutions equal those of
  a clean embedded run of the same seed and key on the host (to 1e-9 in latitude, longitude and height:
  the arithmetic of ``tests/test_vm_vcan.py``, numba compiled for a generic CPU on both sides).
- Without the key: the same bus, as the recorder received it from vcan0, through the navigator's gate
  without the key (``services.recording.replayer.decode_inputs``, the live service's rules).  Of each pair with
  one sequence number the gate takes the first frame and rejects the second as a repeat; where the
  forged frame came first its increments are the ones navigated: where the accepted samples differ from
  the keyed navigator's (the genuine stream), each is the genuine sample before it with exactly
  TILT_COUNTS LSB added about x, at sequence numbers in (first, last].  At least one must: the test shows the threat.  The keyed replay of the same recording
  accepts exactly what the live keyed navigator accepted.

Marker ``vm``; it shares the one guest boot of the ``guest_checks`` fixture (``tests/conftest.py``).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

import vm_harness as vm
from hostile_can_node import TILT_COUNTS
from protocols import imu_can as ic
from protocols.nav_flags import NavFlags

REASON = vm.missing()
pytestmark = [pytest.mark.vm, pytest.mark.skipif(REASON is not None, reason=f"no QEMU guest: {REASON}")]

F = vm.FORGERY
N = int(F["duration_s"] * 200)  # genuine samples sent


@pytest.fixture(scope="module")
def forgery_run(guest_checks):
    out = vm.finished_run(guest_checks, "forgery", F["timeout_s"])
    assert (out / "hostile.rc").read_text().strip() == "0", (out / "hostile.log").read_text()
    sent = json.loads((out / "sent.json").read_text())
    nav = np.load(out / "run" / "navigator.npz")
    return out, sent, nav, json.loads(str(nav["counters"]))


def test_with_the_key_every_hostile_frame_is_rejected_and_the_solution_is_the_clean_one(forgery_run, guest_checks,
                                                                                        tmp_path):
    out, sent, nav, c = forgery_run
    assert min(sent.values()) > 0, sent
    imu = {k: v for k, v in c.items() if k.startswith("imu") and v}
    forged = sent["mac"] + sent["unauthenticated"]
    assert imu == {"imu.received": N, "imu.rejected": sum(sent.values()),
                   "imu.rejected.mac": sent["mac"], "imu.rejected.unauthenticated": sent["unauthenticated"],
                   "imu.rejected.stale": sent["stale"], "imu.auth.collisions": forged}, imu

    stage = guest_checks["stage"]
    env = dict(os.environ, NUMBA_CPU_NAME="generic", NUMBA_CACHE_DIR=str(stage / "numba"))
    emb = tmp_path / "embedded"
    r = subprocess.run([sys.executable, "-m", "services.cli.app", "run", "--duration", str(F["duration_s"]),
                        "--seed", str(F["seed"]), "--can-auth-key", str(out / "imu.key"),
                        "--mavlink", "", "--out", str(emb)], cwd=vm.ROOT, env=env, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    ref = np.load(emb / "run_solutions.npz")
    np.testing.assert_array_equal(nav["t_ns"], ref["t_ns"])
    np.testing.assert_allclose(nav["rows"][:, :3], ref["rows"][:, :3], rtol=0, atol=1e-9)

    from mcap.reader import make_reader
    with open(out / "run.mcap", "rb") as f:
        flags = [json.loads(m.data)["flags"] for _, _, m in make_reader(f).iter_messages(topics=["qhil/qhil1/nav/solution"])]
    assert flags and any(fl & NavFlags.IMU_AUTH_ALARM for fl in flags)


def test_without_the_key_the_hostile_nodes_increments_are_navigated(forgery_run):
    from services.recording import store as recording, replayer
    out, sent, nav, _ = forgery_run
    rec = recording.read(out / "run.mcap")
    info = replayer.run_info(rec)
    keyed = replayer.decode_inputs(rec, info, can_auth_key=bytes.fromhex(F["key_hex"]))
    # the keyed gate on the recorded bus takes what the live keyed navigator took (over what was recorded)
    live = np.isin(nav["imu_t"], keyed.accepted_t)
    assert live.sum() > N // 2, "the recorder missed most of the run"
    np.testing.assert_array_equal(keyed.accepted_t, nav["imu_t"][live])
    np.testing.assert_array_equal(keyed.accepted, nav["imu"][live])
    bare = replayer.decode_inputs(rec, info)  # the navigator without the key
    assert bare.counters.get("imu.auth.unverified", 0) > 0  # it says what it sees: authenticated frames unverified
    np.testing.assert_array_equal(bare.accepted_t, keyed.accepted_t)  # one sample per sequence, as before
    won = np.flatnonzero(np.any(bare.accepted != keyed.accepted, axis=1))
    assert len(won) > 0, "no forged frame came before its genuine one: the threat is not shown"
    assert np.all(np.diff(keyed.accepted_t[np.stack([won - 1, won], 1)], axis=1) == 5_000_000)  # consecutive
    # a forged sample is the genuine one before it with the tilt added about x (tests/hostile_can_node.py)
    np.testing.assert_array_equal(bare.accepted[won, 1:], keyed.accepted[won - 1, 1:])
    np.testing.assert_allclose(bare.accepted[won, 0] - keyed.accepted[won - 1, 0], TILT_COUNTS * ic.LSB_DTHETA_RAD,
                               rtol=1e-9)
    seq = keyed.accepted_t[won] // 5_000_000 - 1  # sample k's interval ends at (k + 1) * 5 ms
    assert seq.min() > F["first"] and seq.max() <= F["last"]
    assert len(won) <= sent["mac"] + sent["unauthenticated"]  # only a forged frame can win
