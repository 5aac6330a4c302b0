"""Services on three hosts, on Zenoh's own routing: three network namespaces in the QEMU guest.

Marker ``vm``; it reads the three-host check (:data:`vm_harness.HOSTS`) of the one guest boot of the
``guest_checks`` fixture (``tests/conftest.py``).  The IMU and its CAN adapter sit on one host (namespace
qh-imu), the cold-atom sensor's control computer on another (qh-ca), the navigator, the altimeter and the
MAVLink receiver on the third (qh-nav), joined by veth pairs on private addresses that exist only inside the
guest.  Each host runs a ``qhil router`` with the shipped files of ``services/zenoh-configs/hosts/`` as they
are (only the certificates are made for the run): the IMU's and the cold-atom host's routers link to the
navigator host's over mutual TLS with a password each, and its access control lets each host publish only
its own streams (``tests/test_zenoh_hosts.py`` checks those rules on loopback).  Every service talks to its
own host's router on that host's 127.0.0.1.  CAN: the IMU is on one host and the navigator on another, so
the bus between them is a vxcan pair, the kernel's CAN tunnel between namespaces (one end on each host, as
a cable is), not a gateway: a gateway (can-gw) routes between two buses that exist already and adds a hop
that can drop or reorder; one bus that both hosts are on is what the rig has.

Expected:
- ``equal`` run: every process exits 0; the navigator takes every IMU sample (rate times duration) and two
  cold-atom windows a second; its MAVLink stream equals the single-host embedded run of the same seed (on
  the host, with the guest's generic x86-64 numba code; at most one wire LSB apart, as in
  ``tests/test_vm_vcan.py``): the output depends on the data alone, however many routers it crossed;
- ``cut`` run: the cold-atom host's link is set down for ``for_s`` wall seconds (longer than Zenoh's 10 s
  lease, so its router's session to the navigator's host ends, and what the sensor publishes meanwhile is
  lost); nothing crashes (every exit code 0), the navigator says it carries on without the sensor and that
  it is back, a position is sent for every 100 ms epoch of the flight, and cold-atom windows are applied
  before the cut and again after the link returns (two a second, less a few seconds at each edge).
"""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys

import numpy as np
import pytest

import mavlink_expect
import mavlink_receiver
import vm_harness as vm

REASON = vm.missing()
pytestmark = [pytest.mark.vm, pytest.mark.skipif(REASON is not None, reason=f"no QEMU guest: {REASON}")]

H = vm.HOSTS
PROCESSES = ("nav", "alt", "imu", "ca", "router-nav", "router-imu", "router-ca", "receiver")


@pytest.fixture(scope="module")
def hosts(guest_checks):
    unfinished = vm.check_finished(guest_checks, "hosts")
    assert unfinished is None, unfinished
    return guest_checks["hosts"]


def _exited_cleanly(out):
    logs = {p: (out / f"{p}.log").read_text() if (out / f"{p}.log").exists() else "" for p in PROCESSES}
    for p in PROCESSES:
        rc = (out / f"{p}.rc").read_text().strip() if (out / f"{p}.rc").exists() else "missing"
        assert rc == "0", f"{p} exited {rc} ({'timed out' if rc == '124' else 'see its log'}):\n{logs[p][-3000:]}"
    return logs


def test_three_hosts_stream_equals_the_single_host_run(hosts, guest_checks, tmp_path):
    out = hosts / "equal"
    logs = _exited_cleanly(out)
    nav = np.load(out / "nav" / "navigator.npz")
    c, nc = json.loads(str(nav["counters"])), json.loads(str(nav["nav_counters"]))
    assert c["imu.received"] == int(H["duration_s"] * 200) and c["imu.lost"] == 0 and c["imu.rejected"] == 0, \
        (c, logs["nav"][-2000:])
    assert nc["windows_applied_gyro"] >= 2 * (H["duration_s"] - 2), nc
    env = dict(os.environ, NUMBA_CPU_NAME="generic", NUMBA_CACHE_DIR=str(guest_checks["stage"] / "numba"))
    emb = tmp_path / "embedded"
    r = subprocess.run([sys.executable, "-m", "services.cli.app", "run", "--duration", str(H["duration_s"]),
                        "--seed", str(H["seed"]), "--mavlink", "", "--out", str(emb)],
                       cwd=vm.ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    ref = np.load(emb / "run_solutions.npz")
    expected = mavlink_expect.global_position_ints(ref["t_ns"], ref["rows"], float(nav["initial"][2]))
    got = [m for m in mavlink_receiver.read(out / "mavlink.jsonl") if m["type"] == "GLOBAL_POSITION_INT"]
    assert [m["time_boot_ms"] for m in got] == [m["time_boot_ms"] for m in expected]
    cmp = mavlink_expect.compare(got, expected)
    assert all(v <= 1 for v in cmp["worst"].values()), cmp
    assert cmp["differing"] <= len(expected) // 100, cmp


def test_a_cut_link_degrades_and_the_sensor_is_taken_back(hosts):
    cut = H["cut"]
    out = hosts / "cut"
    logs = _exited_cleanly(out)
    nav_log = logs["nav"]
    assert re.search(r"carrying on without the cold-atom-emulator from data time", nav_log), nav_log[-3000:]
    back = re.search(r"cold-atom-emulator back at data time ([0-9.]+) s: calibrating again", nav_log)
    assert back, nav_log[-3000:]
    t_back = float(back.group(1))
    t_up = cut["at_s"] + cut["for_s"] * H["speed"]  # data time at which the link came back
    assert cut["at_s"] < t_back < cut["duration_s"] - 5, (t_back, t_up)
    nav = np.load(out / "nav" / "navigator.npz")
    c, nc = json.loads(str(nav["counters"])), json.loads(str(nav["nav_counters"]))
    got = [m for m in mavlink_receiver.read(out / "mavlink.jsonl") if m["type"] == "GLOBAL_POSITION_INT"]
    epochs = {m["time_boot_ms"] for m in got}
    want = set(range(100, int(cut["duration_s"] * 1000) + 1, 100))
    assert want <= epochs, f"missing epochs {sorted(want - epochs)[:20]}"
    # two windows a second before the cut and after the sensor is back, less two seconds at each edge; fewer
    # than the whole flight's (what the sensor sent while the link was down never arrived)
    expect = 2 * (cut["at_s"] - 2) + 2 * (cut["duration_s"] - t_back - 2)
    assert 0.9 * expect <= nc["windows_applied_gyro"] < 2 * cut["duration_s"] - 2 * (t_up - cut["at_s"]) / 2, \
        (nc, t_back)
    assert c["imu.lost"] == 0 and c["imu.rejected"] == 0, c
