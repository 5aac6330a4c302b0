"""Recorder throughput and full-flight replay, printed as figures.

1. Recorder throughput: a producer thread sends IMU CAN FD frames on a python-can
   virtual bus as fast as it can, while Zenoh samples (cold-atom, altimeter,
   solutions) are put on an in-process session and MAVLink packets go through a
   tapped connection, all at the pipeline's ratios (per 200 IMU frames: 4
   cold-atom, 10 altimeter, 10 solutions, 40 MAVLink packets).  Figure: messages
   written to the MCAP file per second of wall time, from the first send until
   the file is finished.  Target >= 20,000 messages/s.
2. Full-flight replay: the whole Brighton-Edinburgh flight (about 100 min,
   1.2 million IMU samples) recorded once by the embedded pipeline, then read
   back, decoded and run through the navigator core by ``replay --check``.
   Figure: wall seconds of the check.  Target <= 10 s.

Usage: ``.venv/bin/python benchmarks/bench_recorder.py [--messages N] [--flight FILE.mcap] [--skip-flight]``
(the flight recording is made under out/bench unless --flight names one).
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import can  # noqa: E402

from protocols import imu_can, mavlink_mapping as mm, zenoh_messages as zm  # noqa: E402
from services.bus.common import LOCKSTEP, RunOptions  # noqa: E402
from services.bus.connections import open_can, open_zenoh  # noqa: E402
from services.recording.recorder import Recorder  # noqa: E402


class _TapLink:
    """A pymavlink-like link whose packets go nowhere but to the recorder's tap."""

    def __init__(self):
        from pymavlink.dialects.v20 import common as mavlink
        self.mav = mavlink.MAVLink(self)

    def write(self, buf):
        pass


def bench_throughput(n_imu: int) -> dict:
    channel = f"virtual:bench-{os.getpid()}"
    sol = zm.NavSolution(0, math.radians(51.0), 0.0, 3000.0, (100.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), 5.0, 1.0,
                         (0.0,) * 3, (0.0,) * 3, 1)
    with tempfile.TemporaryDirectory() as d, open_zenoh(None, True) as session, open_can(channel) as tx:
        path = Path(d) / "bench.mcap"
        rec = Recorder(path, session, [("virtual", open_can(channel))], RunOptions(vehicle="bench"), None)
        link = _TapLink()
        rec.start()
        rec.tap_mavlink(link)
        enc = imu_can.ImuEncoder()
        t0 = time.perf_counter()
        sent = 0
        for k in range(n_imu):
            t = (k + 1) * 5_000_000
            counts = imu_can.ImuCounts(k & 0xFFFF, t, (k, -k, 3), (4, 5, 6), int(imu_can.NOMINAL_STATUS))
            tx.send(can.Message(arbitration_id=0x108, data=imu_can.encode_fd_counts(counts), is_fd=True,
                                bitrate_switch=True, is_extended_id=False))
            sent += 1
            if k % 20 == 0:
                s = zm.NavSolution(t, sol.lat_rad, sol.lon_rad, sol.alt_m, sol.vel_ned, sol.quat_nb, 5.0, 1.0,
                                   sol.gyro_bias_est, sol.accel_bias_est, 1)
                session.put("qhil/bench/nav/solution", zm.encode(s))
                session.put("qhil/bench/altimeter", zm.encode(zm.AltimeterSample(k, t, 3000.0, 0.1, True)))
                for m in mm.solution_messages(s):
                    link.mav.send(m)
                sent += 2 + 4
            if k % 100 == 0:
                for sensor in ("gyro", "accel"):
                    session.put(f"qhil/bench/cold_atom/{sensor}", zm.encode(zm.ColdAtomMeasurement(
                        sensor, 0, k, max(t - 250_000_000, 0), t, (1e-6, 0.0, 0.0), (1e-7,) * 3, True)))
                sent += 2
        t_sent = time.perf_counter()
        while rec.received < sent + n_imu // 20 and time.perf_counter() - t_sent < 60:
            time.sleep(0.01)
        counts = rec.stop(drain_s=0.0)
        t1 = time.perf_counter()
        size = path.stat().st_size
    written = sum(counts.values()) - counts.get("/nav/location", 0)
    return {"sent": sent, "written": written, "wall_s": t1 - t0, "rate": written / (t1 - t0),
            "fixes": counts.get("/nav/location", 0),
            "send_s": t_sent - t0, "bytes": size, "max_queue": rec.max_queue}


def bench_flight(path: Path | None) -> dict:
    from hil import scenario
    from services.recording import replayer
    from services.cli.pipeline import run_embedded
    made = None
    if path is None:
        path = Path("out/bench/flight.mcap")
        if not path.exists():
            path.parent.mkdir(parents=True, exist_ok=True)
            t = time.perf_counter()
            run_embedded(scenario.load(), RunOptions(speed=LOCKSTEP), None, "fd", 10.0, str(path))
            made = time.perf_counter() - t
    t0 = time.perf_counter()
    rec = replayer.read_for_check(path)  # what replay --check reads
    t1 = time.perf_counter()
    info = replayer.run_info(rec)
    inputs = replayer.decode_inputs(rec, info)
    t2 = time.perf_counter()
    sol = replayer.navigate(inputs, info)
    t3 = time.perf_counter()
    res = replayer.compare(replayer.recorded_solution_columns(rec, info), sol, inputs=inputs.counters)  # notes aside
    t4 = time.perf_counter()
    return {"path": str(path), "bytes": path.stat().st_size, "record_s": made, "messages": len(rec.cid),
            "imu": int(inputs.counters["imu.received"]), "read_s": t1 - t0, "decode_s": t2 - t1, "nav_s": t3 - t2,
            "compare_s": t4 - t3, "total_s": t4 - t0, "passed": res.passed, "flight_s": int(inputs.imu_t[-1]) * 1e-9}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--messages", type=int, default=100_000, help="IMU frames in the throughput run (default 100000)")
    ap.add_argument("--flight", type=Path, default=None, help="an existing full-flight recording to replay")
    ap.add_argument("--skip-flight", action="store_true")
    args = ap.parse_args()
    r = bench_throughput(args.messages)
    print(f"recorder throughput: {r['written']} of {r['sent']} bus messages written in {r['wall_s']:.2f} s "
          f"= {r['rate']:,.0f} messages/s (target >= 20,000; plus {r['fixes']} LocationFix); senders took "
          f"{r['send_s']:.2f} s; "
          f"file {r['bytes'] / 1e6:.1f} MB; largest queue {r['max_queue']}")
    if not args.skip_flight:
        f = bench_flight(args.flight)
        if f["record_s"] is not None:
            print(f"full flight recorded by the embedded pipeline in {f['record_s']:.1f} s: {f['path']} "
                  f"({f['bytes'] / 1e6:.0f} MB)")
        print(f"full-flight replay check ({f['flight_s'] / 60:.1f} min, {f['imu']} IMU samples, {f['messages']} "
              f"messages read of the checked channels): {f['total_s']:.2f} s (target <= 10 s) = read {f['read_s']:.2f} + decode "
              f"{f['decode_s']:.2f} + navigator {f['nav_s']:.2f} + compare {f['compare_s']:.2f}; "
              f"{'PASS' if f['passed'] else 'FAIL'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
