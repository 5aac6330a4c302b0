"""Fleet benchmark: how many vehicles this machine carries at real time, and the CAN bus load of a fleet.

Figures, not assertions (``.venv/bin/python benchmarks/bench_fleet.py [--vehicles 1,2,4,6,8] [--duration 60]
[--speed 1] [--framing fd]``).

Real time: for each fleet size N, ``qhil run --vehicles N`` embedded (services/cli/pipeline.py ``run_fleet``: every
vehicle's IMU on one python-can virtual bus, its cold-atom sensor and altimeter on one in-process Zenoh session,
one navigator thread a vehicle, each sending MAVLink to a discarding UDP receiver in another process), paced at
``--speed``.  A monitor samples every navigator's *lag* five times a second: the data time due by the wall clock
(since the run's start epoch, times the speed) less the data time the navigator has integrated to, in wall
seconds.  Its horizon holds a solution until the next cold-atom window's measurement may be needed, so even one
vehicle lags by up to a window's cycle; a navigator that cannot keep up lags more and more.  Printed per N: the
largest lag after the first 5 s of the run (any vehicle), its median, the final lag (when the last solution came,
after its due time), IMU samples lost and rejected (every vehicle), the process's CPU in cores, and whether it
carried the fleet: nothing lost or rejected, and the largest lag under ``--max-lag`` (default 1 s).  The
virtual bus queues without bound, so it cannot lose a frame; on a real vcan0 a reader that falls behind loses
them (the guest check of ``tests/test_vm_fleet.py`` runs a fleet as processes there).

Bus load: every vehicle's IMU sends at the scenario's rate; the load of N of them is N times one IMU's
worst-case-stuffing load (``protocols/can_bus_load.py``), for classic CAN at 1 Mbit/s and CAN FD at 1 Mbit/s
nominal with a 5 Mbit/s data phase, with and without the authenticated profile, and how many vehicles fit.
The frames the run's navigators counted (their own and ``other.can.*``) are checked against that rate.
"""
from __future__ import annotations

import argparse
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hil import scenario  # noqa: E402
from hil.flight import Flight  # noqa: E402
from protocols import can_bus_load  # noqa: E402
from services.emulators import fleet  # noqa: E402
from services.bus.common import RunOptions  # noqa: E402
from services.cli.pipeline import run_fleet  # noqa: E402

BUSES = [("classic 1 Mbit/s", "classic", 1e6, None), ("FD 1/5 Mbit/s", "fd", 1e6, 5e6)]
DISCARD = ("import socket,sys\ns=socket.socket(socket.AF_INET,socket.SOCK_DGRAM)\n"
           "s.bind(('127.0.0.1',int(sys.argv[1])))\nprint('ready',flush=True)\nwhile True: s.recv(65536)\n")


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def bus_table(rate_hz: float) -> list[str]:
    lines = [f"CAN bus load of a fleet (worst-case bit stuffing, {rate_hz:g} IMU samples/s a vehicle):",
             f"  {'bus':<18} {'profile':<14} {'one vehicle':>11} {'vehicles that fit':>18} {'load of 2':>10} "
             f"{'load of 8':>10}"]
    for name, framing, nominal, data in BUSES:
        for auth in (False, True):
            one = can_bus_load.bus_load(framing, rate_hz, nominal, data, authenticated=auth)
            lines.append(f"  {name:<18} {'authenticated' if auth else 'plain':<14} {one:11.1%} "
                         f"{int(1.0 // one):18d} {2 * one:10.1%} {8 * one:10.1%}")
    return lines


def run_one(scn, n: int, duration: float, speed: float, framing: str, port: int) -> dict:
    members = fleet.plan(n, "qhil1", 1)
    flight = Flight(scn, duration)
    stop = threading.Event()
    lags: list[tuple[float, float]] = []  # (wall s since epoch, the largest lag of any vehicle, s)
    navs: list = []

    def monitor():
        while not stop.wait(0.2):
            found = [r for r in navs if r.epoch_wall_ns is not None]
            if len(found) < n:
                continue
            now = time.time_ns()
            worst = 0.0
            for nav in found:
                due_s = min((now - nav.epoch_wall_ns) * 1e-9 * speed, duration)
                worst = max(worst, (due_s - nav.nav.t_ns * 1e-9) / speed)
            lags.append(((now - found[0].epoch_wall_ns) * 1e-9, worst))

    mon = threading.Thread(target=monitor, daemon=True)
    mon.start()
    cpu0, t0 = time.process_time(), time.monotonic()
    try:
        results = run_fleet(scn, RunOptions(speed=speed, duration_s=duration), members,
                            f"udpout:127.0.0.1:{port}", framing, flight=flight, started=navs.extend)
    finally:
        stop.set()
        mon.join()
    wall, cpu = time.monotonic() - t0, time.process_time() - cpu0
    end_wall = time.time_ns()
    steady = np.array([lag for t, lag in lags if t >= 5.0])
    final = max((end_wall - nav.epoch_wall_ns) * 1e-9 - duration / speed for nav in navs)
    lost = sum(r.counters["imu.lost"] for r in results)
    rejected = sum(r.counters["imu.rejected"] for r in results)
    frames = results[0].counters["imu.received"] * {"fd": 1, "classic": 6}[framing] + sum(
        v for k, v in results[0].counters.items() if k.startswith("other.can."))
    return {"n": n, "max_lag": float(steady.max()) if len(steady) else float("nan"),
            "median_lag": float(np.median(steady)) if len(steady) else float("nan"), "final_lag": final,
            "lost": lost, "rejected": rejected, "cores": cpu / wall, "wall": wall, "frames": frames}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", default="1,2,4,6,8", help="fleet sizes, comma-separated")
    ap.add_argument("--duration", type=float, default=60.0, help="scenario seconds a run (default 60)")
    ap.add_argument("--speed", type=float, default=1.0, help="speed factor (default 1: real time)")
    ap.add_argument("--framing", choices=("fd", "classic"), default="fd")
    ap.add_argument("--max-lag", type=float, default=1.0, help="wall seconds of lag a carried fleet stays under")
    args = ap.parse_args()
    scn = scenario.load()
    print("\n".join(bus_table(scn.imu.rate_hz)))
    port = free_udp_port()
    rx = subprocess.Popen([sys.executable, "-c", DISCARD, str(port)], stdout=subprocess.PIPE, text=True)
    rx.stdout.readline()
    print(f"\nreal time: {args.duration:g} s of {scn.name} at {args.speed:g}x, {args.framing} framing, embedded "
          f"(one process; {__import__('os').cpu_count()} cores here)")
    print(f"  {'vehicles':>8} {'max lag s':>9} {'median':>7} {'final':>6} {'lost':>5} {'rej':>4} {'cores':>6} "
          f"{'frames/s':>9} {'expected':>9}  carried")
    try:
        for n in [int(x) for x in args.vehicles.split(",")]:
            r = run_one(scn, n, args.duration, args.speed, args.framing, port)
            expected = n * scn.imu.rate_hz * {"fd": 1, "classic": 6}[args.framing]
            ok = r["lost"] == 0 and r["rejected"] == 0 and r["max_lag"] < args.max_lag
            print(f"  {n:8d} {r['max_lag']:9.3f} {r['median_lag']:7.3f} {r['final_lag']:6.2f} {r['lost']:5d} "
                  f"{r['rejected']:4d} {r['cores']:6.2f} {r['frames'] / args.duration:9.0f} {expected:9.0f}  "
                  f"{'yes' if ok else 'no'}", flush=True)
    finally:
        rx.kill()
        rx.wait()


if __name__ == "__main__":
    main()
