"""``qhil run --can`` hands its processes the options they need, and they take effect there.

In process mode (``qhil run --can socketcan:vcan0``) the recorder and the navigator are processes of
their own, so ``--log-time`` and ``--gps-input``/``--mavlink-vehicle`` work only if ``qhil run``
forwards them and the processes act on them; the host tests check the forwarding
(``tests/test_mavlink_vehicle.py``) and the in-process behaviour (``tests/test_recorder.py``), this
checks the two together on a real vcan0 (stock Debian kernel in QEMU, ``tests/vm_harness.py``).

Marker ``vm``; it reads the run of the forgery check (:data:`vm_harness.FORGERY`,
``tests/test_vm_forgery.py``: 30 s of scenario time at 0.5x, a hostile node on vcan0, the IMU frames
authenticated) in the one guest boot of the ``guest_checks`` fixture (``tests/conftest.py``).  The
recorder is given the non-default ``--log-time receipt``, so that one left on the default would fail.

Expected, from the options' definitions (README, ``services/recording/store.py``):
- the recording's ``qhil`` metadata says ``log_time: receipt``; the MCAP log time of each
  ``/nav/location`` fix is the receipt wall clock (ns since 1970, so > 1.7e18 after 2023-11) and its
  publish time the solution's scenario time (below the duration), read with the ``mcap`` package's own
  reader; paced at 0.5x, the log times span at least twice the scenario seconds the publish times span
  (allowed from 1.5: scheduling jitter; more where the recorder lags, as it may in the emulated guest);
- every solution of the navigator's own record (``run_solutions.npz``) arrives as a GPS_INPUT with its
  time and position (degE7), every message comes from component 1, and the HEARTBEATs are a vehicle's
  (``MAV_TYPE_FIXED_WING`` 1, ``MAV_AUTOPILOT_GENERIC`` 0).
"""
from __future__ import annotations

import json

import numpy as np
import pytest

import mavlink_receiver
import vm_harness as vm

REASON = vm.missing()
pytestmark = [pytest.mark.vm, pytest.mark.skipif(REASON is not None, reason=f"no QEMU guest: {REASON}")]

OPT = vm.FORGERY


@pytest.fixture(scope="module")
def options_run(guest_checks):
    return vm.finished_run(guest_checks, "forgery", OPT["timeout_s"])


def test_recorder_process_takes_the_log_time_option(options_run):
    from mcap.reader import make_reader
    path = options_run / "run.mcap"
    assert path.exists(), (options_run / "run.log").read_text()[-3000:]
    with open(path, "rb") as f:
        reader = make_reader(f)
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    assert meta["qhil"]["log_time"] == "receipt" and meta["qhil"]["publish_time"] == "scenario"
    with open(path, "rb") as f:
        fixes = [(m.log_time, m.publish_time, json.loads(m.data))
                 for _, ch, m in make_reader(f).iter_messages(topics=["/nav/location"])]
    assert len(fixes) >= 20, f"only {len(fixes)} fixes recorded"
    for log_t, pub_t, doc in fixes:
        assert log_t > 1.7e18, "log time is not the receipt wall clock"
        assert 0 < pub_t <= OPT["duration_s"] * 1e9
        assert doc["timestamp"]["sec"] * 10 ** 9 + doc["timestamp"]["nsec"] == pub_t
    log_span = fixes[-1][0] - fixes[0][0]
    pub_span = fixes[-1][1] - fixes[0][1]
    # paced at 0.5x, a fix is received no sooner than two wall seconds per scenario second after the first
    # (later, by as much as the emulated guest's recorder lags: 3.4 measured), never on the scenario's timeline
    assert log_span > 1.5 * pub_span, (log_span, pub_span)


def test_navigator_process_sends_gps_input_as_a_vehicle(options_run):
    sol = np.load(options_run / "run" / "run_solutions.npz")
    t_ns, rows = sol["t_ns"], sol["rows"]
    got = mavlink_receiver.read(options_run / "mavlink.jsonl")
    gps = [m for m in got if m["type"] == "GPS_INPUT"]
    assert len(t_ns) == int(OPT["duration_s"] * 10)
    assert [m["time_usec"] for m in gps] == (t_ns // 1000).tolist()
    assert [m["lat"] for m in gps] == np.round(np.degrees(rows[:, 0]) * 1e7).astype(int).tolist()
    assert [m["lon"] for m in gps] == np.round(np.degrees(rows[:, 1]) * 1e7).astype(int).tolist()
    assert all(m["horiz_accuracy"] > 0 for m in gps)
    assert {m["src_component"] for m in got} == {1}
    hbs = [m for m in got if m["type"] == "HEARTBEAT"]
    assert hbs and {(m["mav_type"], m["autopilot"]) for m in hbs} == {(1, 0)}
