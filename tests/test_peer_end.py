"""A peer's end can reach the navigator before its last data: the navigator waits for that data.

Zenoh hands each subscriber's samples to a callback thread of its own, so the navigator may hear
an emulator's done message (or its liveliness token's removal) before the samples that emulator
published just before it (``services.bus.common.PeerWatch``).  In a lockstep run an emulator held back by
the navigator's backlog may also have sent nothing for longer than ``PEER_QUIET_S``.  The two together
once made an embedded run take the altimeter for one whose last data was lost: it carried on
without the last 3.8 s of fixes, and the run's heights were no longer those of the same data
navigated again.

Here the orders that Zenoh can produce are made on purpose, with real services: the real IMU
emulator in lockstep over a python-can virtual bus, the real navigator service, and the real
altimeter emulator's publisher and start-up (token, epoch, done message) on one in-process Zenoh
session, driven by the test.  The altimeter sends its first half, says nothing for longer than
``PEER_QUIET_S`` while the IMU's whole stream is taken in, then ends (done message, or token
removed) and only then sends its second half.  Expected: every one of the scenario's fixes
(10 Hz x 10 s = 100) is applied, none rejected, no "carrying on" warning.  And the rule that
the wait serves still holds: a done peer whose last data never comes is carried on without,
``PEER_QUIET_S`` after its done message, with the fixes it did send (50).
"""
from __future__ import annotations

import logging
import os
import threading
import time

import pytest

from hil import scenario
from hil.flight import Flight
from services.bus.common import LOCKSTEP, EmulatorStartup, RunOptions
from services.bus.connections import open_can, open_zenoh
from services.emulators.sensors import AltimeterEmulator, ImuEmulator
from services.navigator.service import PEER_QUIET_S, NavigatorService

DURATION_S = 10.0
ALT = "altimeter-emulator"


def _run(end: str, caplog) -> tuple[NavigatorService, list[str]]:
    """The navigator's run with the altimeter ending as ``end`` says: "done" or "token" before its
    second half, or "lost" (done, and its second half never sent)."""
    scn = scenario.load()
    opts = RunOptions(speed=LOCKSTEP, duration_s=DURATION_S)
    flight = Flight(scn, DURATION_S)
    channel = f"virtual:qhil-peer-end-{os.getpid()}-{end}"
    stop = threading.Event()
    with open_zenoh(None, True) as session, open_can(channel) as tx, open_can(channel, receiver=True) as rx:
        imu = ImuEmulator(flight, opts, tx, session, "fd")
        alt = AltimeterEmulator(flight, opts, session)
        n = len(alt.t_ns)
        assert n == int(DURATION_S * scn.altimeter.rate_hz) == 100
        nav = NavigatorService(scn, opts, rx, session, None, expect=("imu-emulator", ALT))
        imu.backlog = nav.backlog

        def altimeter():
            with EmulatorStartup(session, opts.vehicle, [ALT]) as startup:
                assert startup.wait(stop) is not None
                alt.send_range(0, n // 2)
                t_quiet = time.monotonic()
                while nav.gate.last_imu_t < flight.imu_t[-1] and not stop.is_set():
                    time.sleep(0.01)  # the IMU's whole stream is in: the navigator waits on the altimeter alone
                time.sleep(max(0.0, PEER_QUIET_S + 0.5 - (time.monotonic() - t_quiet)))
                if end == "token":
                    startup.__exit__(None, None, None)  # the token goes now; leaving the block again is a no-op
                else:
                    startup.done({"t_end_ns": int(alt.t_ns[-1]), "count": n, "skipped": 0})
                time.sleep(0.5)  # the end is heard; the data it followed is still on its way
                if end != "lost":
                    alt.send_range(n // 2, n)

        threads = [threading.Thread(target=imu.run, args=(stop,), daemon=True),
                   threading.Thread(target=altimeter, daemon=True)]
        try:
            with caplog.at_level(logging.WARNING, logger="qhil.navigator"):
                for t in threads:
                    t.start()
                nav.run(stop)
        finally:
            stop.set()
            for t in threads:
                t.join(10)
    return nav, [r.getMessage() for r in caplog.records if "carrying on" in r.getMessage()]


@pytest.mark.parametrize("end", ["done", "token"])
def test_the_navigator_waits_for_data_sent_before_a_peers_end(end, caplog):
    nav, said = _run(end, caplog)
    c = nav.counters.snapshot()
    assert nav.nav.counters["altitude_fixes"] == 100, (c, said)
    assert c["altimeter.received"] == 100 and not c.get("altimeter.rejected"), c
    assert said == []
    assert nav.solutions and int(nav.solutions[-1].t_ns[-1]) == int(DURATION_S * 1e9)


def test_a_done_peer_whose_last_data_never_comes_is_carried_on_without(caplog):
    nav, said = _run("lost", caplog)
    c = nav.counters.snapshot()
    assert nav.nav.counters["altitude_fixes"] == 50 and c["altimeter.received"] == 50, c
    assert len(said) == 1 and "altimeter-emulator" in said[0] and "gone" in said[0], said
    assert nav.solutions and int(nav.solutions[-1].t_ns[-1]) == int(DURATION_S * 1e9)
