"""Faults on real buses in a real kernel: vcan0 set down and up, the navigator and a Zenoh peer SIGKILLed.

Marker ``vm`` (stock Debian kernel in QEMU, ``tests/vm_harness.py``); skipped with
the reason when qemu, a /boot kernel, busybox or vng is missing.  It shares one guest
boot with ``tests/test_vm_vcan.py`` (the ``guest_checks`` fixture); its own part takes
about 9 minutes on a 2-core host without KVM (542 s measured; every guest check in one boot: 1259 s).  The guest commands are
:func:`vm_harness.faults_body`; the data times below are :data:`vm_harness.FAULTS`.

In the guest, every service is its own process: ``qhil router`` on
tcp/127.0.0.1:7447 (so that killing one peer cuts no other off), the
navigator with a checkpoint, the three emulators (the IMU in classic CAN
framing, six 8-byte frames per sample: the equality test
``tests/test_vm_vcan.py`` runs CAN FD) and a MAVLink receiver.  The
run is 150 s of scenario time at 0.5x, counted from the instant the navigator
writes its first checkpoint (it does so when it publishes the run's epoch).

- Data time 15-16 s: the IMU emulator's fault ``imu_bus_down`` sets vcan0 itself
  down and up (``ip link``); the navigator's socket sees ENETDOWN and the
  silence, and carries on with the same socket once the interface is up.
- Data time 10 s: the cold-atom emulator is killed with SIGKILL and started again
  at once; the new one joins the running epoch (after its start-up: one to three
  minutes of wall time in the guest, i.e. 30-90 s of data time).
- Data time 50 s: the navigator is killed with SIGKILL and started again with the
  same command; it resumes from its checkpoint, bridges the IMU gap and says so.
  The schedule runs on the wall clock, and the guest's navigator may lag its input by
  tens of seconds (its last checkpoint was at data time 8.6 s in one CI rehearsal,
  about 20 s in the one before): the assertions take what it had done from that
  checkpoint, and ask for the bus-down's lost samples and ENETDOWN only when it had
  read past the bus-down second.
- After the run: the IMU emulator with the same fault but without CAP_NET_ADMIN
  (``setpriv --bounding-set=-net_admin``) fails at start-up with one line.

Expected, from the design, not from a previous run's output: every service not
killed exits 0; the receiver holds a GLOBAL_POSITION_INT for every 100 ms epoch
of the flight up to the last IMU sample accepted (the restarted navigator resumes
at its checkpoint, before the kill, and bridges the gap, so no epoch is missing); the IMU samples missing in
the bus-down second (200 at 200 Hz) show as lost; the navigator counted the bus
error, one restart, and applied cold-atom windows after the new emulator joined
at 2 per second of the time it was there.
"""
from __future__ import annotations

import json
import re

import numpy as np
import pytest

import mavlink_receiver
import vm_harness as vm

REASON = vm.missing()
pytestmark = [pytest.mark.vm, pytest.mark.skipif(REASON is not None, reason=f"no QEMU guest: {REASON}")]

F = vm.FAULTS
DURATION_S, SPEED, SEED = F["duration_s"], F["speed"], F["seed"]
BUS_DOWN_AT_S, BUS_DOWN_S = F["bus_down_at_s"], F["bus_down_s"]
KILL_CA_AT_S, KILL_NAV_AT_S = F["kill_ca_at_s"], F["kill_nav_at_s"]


def test_services_survive_bus_down_and_sigkilled_peers_on_real_vcan0(guest_checks):
    out = guest_checks["faults"]
    logs = {p.name: p.read_text() for p in out.glob("*.log")}
    why = ("\n".join(f"--- {k}\n{v[-2500:]}" for k, v in sorted(logs.items())) + "\n--- guest\n"
           + guest_checks["log"][-3000:] + guest_checks["boot"].stderr[-2000:])
    unfinished = vm.check_finished(guest_checks, "faults")
    assert unfinished is None, unfinished + why
    timed_out = [p.stem for p in out.glob("*.rc") if p.read_text().strip() == "124"]
    assert not timed_out, f"timed out after {vm.RUN_TIMEOUT_S} s in the guest: {timed_out}\n{why}"
    for name in ("nav2", "imu", "ca2", "alt", "router", "receiver"):
        assert (out / f"{name}.rc").read_text().strip() == "0", f"{name} failed\n{why}"

    # vcan0 was really set down and up by the emulator, and the navigator's socket saw it
    assert "link cycles 1" in logs["imu.log"], why
    # without CAP_NET_ADMIN the same fault is refused at start-up, in one line
    nocap = [ln for ln in logs["nocap.log"].splitlines() if ln.strip()]
    assert (out / "nocap.rc").read_text().strip() == "2" and len(nocap) == 1 and "CAP_NET_ADMIN" in nocap[0], nocap
    nav = np.load(out / "nav" / "navigator.npz")
    counters = json.loads(str(nav["counters"]))
    nav_counters = json.loads(str(nav["nav_counters"]))
    # the restart: resumed from the checkpoint, said so, bridged the gap.  The kill is scheduled by the wall
    # clock (data time KILL_NAV_AT_S at the run's pace), but the navigator may lag its input by tens of
    # seconds in the guest: what it had done when killed is its last checkpoint's data time, ``resumed_s``
    assert counters["navigator.restarts"] == 1, counters
    assert "resumed from checkpoint" in logs["nav2.log"] and "re-synchronised" in logs["nav2.log"], why
    resumed_s = float(re.search(r"resumed from checkpoint \S+ at data time ([0-9.]+) s", logs["nav2.log"]).group(1))
    assert 0.0 < resumed_s <= KILL_NAV_AT_S + 1.0, logs["nav2.log"]
    assert counters["imu.bridged"] > 0
    if resumed_s > BUS_DOWN_AT_S + BUS_DOWN_S:
        # the first navigator read past the bus-down second: the 200 samples never sent are a sequence gap
        # (the counters travel in the checkpoint; a restart's own gap is bridged, not counted lost), and its
        # socket reported ENETDOWN (the kernel reports a socket error once the receive queue is empty, so a
        # navigator still reading what was queued before the bus went down has not seen it yet)
        assert counters["imu.lost"] >= BUS_DOWN_S * 200, counters
        assert counters.get("can.errors", 0) >= 1, counters

    # MAVLink: a position for every 100 ms epoch of the flight, despite the navigator's death, up to
    # the last sample it accepted (a gap is bridged when the next sample comes: the stream's very
    # last samples, when lost under the guest's load, have none after them)
    got = [m for m in mavlink_receiver.read(out / "mavlink.jsonl") if m["type"] == "GLOBAL_POSITION_INT"]
    epochs = {m["time_boot_ms"] for m in got}
    t_last_ms = int(nav["imu_t"][-1]) // 1_000_000
    assert t_last_ms >= (DURATION_S - 1.0) * 1000, t_last_ms
    want = set(range(100, t_last_ms // 100 * 100 + 1, 100))
    assert want <= epochs, f"missing epochs {sorted(want - epochs)[:20]}"

    # cold-atom: 2 windows applied per second of data time while both the sensor and the navigator
    # were there: before the kill, from the new emulator's join to the navigator's kill, and from
    # the later of the join and the restarted navigator's re-synchronisation to the end
    n2 = int(re.search(r"cold-atom-emulator: sent (\d+) windows", logs["ca2.log"]).group(1))
    joined_s = DURATION_S - n2 / 2.0  # the windows from its join to the end, 2 per second
    resync_s = float(re.search(r"re-synchronised at data time ([0-9.]+) s", logs["nav2.log"]).group(1))
    assert KILL_CA_AT_S < joined_s < DURATION_S - 10, logs["ca2.log"]
    assert resumed_s < resync_s < DURATION_S - 10, logs["nav2.log"]
    spans = [min(KILL_CA_AT_S, resumed_s), max(resumed_s - joined_s, 0.0), DURATION_S - max(joined_s, resync_s)]
    expect = sum(2.0 * max(x - 2.0, 0.0) for x in spans)  # less a second or so at each edge
    assert nav_counters["windows_applied_gyro"] >= 0.9 * expect, (nav_counters, joined_s, resync_s)
    print(f"vm faults: navigator killed at data time {resumed_s:.1f} s, can.errors {counters.get('can.errors', 0)}, IMU lost {counters['imu.lost']}, bridged "
          f"{counters['imu.bridged']}, cold-atom rejoined at {joined_s:.1f} s, navigator re-synchronised at "
          f"{resync_s:.1f} s, windows applied {nav_counters['windows_applied_gyro']} (>= 0.9 x {expect:.0f}); "
          f"guest {guest_checks['boot'].wall_s:.0f} s")
