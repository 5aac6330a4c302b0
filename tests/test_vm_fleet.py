"""Two aircraft on one real vcan0, their services as processes (stock Debian kernel in QEMU).

Marker ``vm``; it reads the fleet check (:data:`vm_harness.FLEET`) of the one guest boot of the
``guest_checks`` fixture (``tests/conftest.py``): ``qhil run --can socketcan:vcan0 --vehicles 2`` starts a
Zenoh router, each vehicle's navigator, IMU, cold-atom and altimeter emulators (``--vehicle qhil1/qhil2``,
``--seed S/S+1``, ``--base-id 0x100/0x110``, the navigators' ``--system-id 1/2``) and one recorder, each its
own process; both navigators send MAVLink to one receiver.

Expected, from the interfaces (services/emulators/fleet.py, protocols/IMU_CAN_ICD.md), not from a run:
- each navigator takes every sample of its own IMU (scenario rate times duration), loses and rejects none, and
  counts the other IMU's FD frames apart, under the other's base identifier (at most one a sample: those
  sent while it listened);
- the receiver hears both vehicles, each GLOBAL_POSITION_INT once per solution, from its own system id;
- each vehicle's solutions equal the same vehicle flown alone, embedded on the host (same seed, base identifier
  and system id), to rounding: the navigator's output depends on its own data alone.  The guest's numba code
  is compiled for a generic x86-64, so the host's run uses the same (``NUMBA_CPU_NAME``, as in
  ``tests/test_vm_vcan.py``);
- the one recording replays each vehicle to the last bit (``qhil replay --check``, every vehicle).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

import mavlink_receiver
import vm_harness as vm

REASON = vm.missing()
pytestmark = [pytest.mark.vm, pytest.mark.skipif(REASON is not None, reason=f"no QEMU guest: {REASON}")]

F = vm.FLEET


@pytest.fixture(scope="module")
def fleet_run(guest_checks):
    return vm.finished_run(guest_checks, "fleet", F["timeout_s"])


def _members():
    from services.emulators import fleet
    return fleet.plan(F["vehicles"], "qhil1", F["seed"])


def test_each_navigator_takes_its_own_imu_and_sets_the_other_apart(fleet_run):
    members = _members()
    n_imu = int(F["duration_s"] * 200)
    log = (fleet_run / "run.log").read_text()[-3000:]
    for m, other in zip(members, members[::-1]):
        nav = np.load(fleet_run / "run" / m.vehicle / "navigator.npz")
        c = json.loads(str(nav["counters"]))
        assert c["imu.received"] == n_imu and c["imu.lost"] == 0 and c["imu.rejected"] == 0, (m.vehicle, c, log)
        # the other IMU's frames while this navigator listened: as processes, the other vehicle may start
        # streaming before this navigator's socket is open (a guest run counted 1688 of 2000)
        assert 0 < c[f"other.can.0x{other.base_id:03X}"] <= n_imu, (m.vehicle, c)
        assert c.get(f"other.zenoh.{other.vehicle}", 0) > 0, (m.vehicle, c)
    got = [x for x in mavlink_receiver.read(fleet_run / "mavlink.jsonl") if x["type"] == "GLOBAL_POSITION_INT"]
    for m in members:
        mine = [x for x in got if x["src_system"] == m.system_id]
        assert len(mine) == int(F["duration_s"] * 10), (m.vehicle, len(mine))
        assert [x["time_boot_ms"] for x in mine] == [100 * (k + 1) for k in range(len(mine))]


def test_each_vehicle_equals_its_run_alone(fleet_run, guest_checks, tmp_path):
    env = dict(os.environ, NUMBA_CPU_NAME="generic", NUMBA_CACHE_DIR=str(guest_checks["stage"] / "numba"))
    for m in _members():
        out = tmp_path / m.vehicle
        r = subprocess.run([sys.executable, "-m", "services.cli.app", "run", "--duration", str(F["duration_s"]),
                            "--vehicle", m.vehicle, "--seed", str(m.seed), "--base-id", str(m.base_id),
                            "--system-id", str(m.system_id), "--mavlink", "", "--out", str(out)],
                           cwd=vm.ROOT, env=env, capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
        ref = np.load(out / "run_solutions.npz")
        nav = np.load(fleet_run / "run" / m.vehicle / "navigator.npz")
        np.testing.assert_array_equal(nav["t_ns"], ref["t_ns"])
        np.testing.assert_allclose(nav["rows"][:, :3], ref["rows"][:, :3], rtol=0, atol=1e-9)


def test_the_fleet_recording_replays_each_vehicle(fleet_run, guest_checks):
    """Replayed with the guest's generic-x86-64 code, as the recording was made."""
    env = dict(os.environ, NUMBA_CPU_NAME="generic", NUMBA_CACHE_DIR=str(guest_checks["stage"] / "numba"))
    r = subprocess.run([sys.executable, "-m", "services.cli.app", "replay", str(fleet_run / "run.mcap"), "--check"],
                       cwd=vm.ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    for m in _members():
        assert f"{m.vehicle}: replay check" in r.stdout, r.stdout
    assert r.stdout.count("PASS") == F["vehicles"], r.stdout
