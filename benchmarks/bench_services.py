"""Service benchmarks: latency IMU-on-bus -> MAVLink position, losses, CPU per service, top speed factor.

Figures, not assertions.  Three modes (``.venv/bin/python benchmarks/bench_services.py MODE ...``):

``realtime [--speed 1] [--duration 300]``
    The embedded default (every service a thread of this process, python-can
    ``virtual`` bus, in-process Zenoh) paced at ``--speed``, MAVLink out to a
    separate receiver process (``tests/mavlink_receiver.py``) on
    ``udpin:127.0.0.1:<free port>``.  The navigator's trace
    (``services/bus/trace.py``, ``QHIL_TRACE_DIR``) gives the CLOCK_MONOTONIC instant
    each IMU sample's frame was read off the bus; the receiver stamps each
    GLOBAL_POSITION_INT on arrival.  Printed (ms of wall time):

    - *pipeline latency*: per solution, from the bus arrival of the newest IMU
      sample it includes (time tag == the solution's time) to the receiver's
      arrival of its GLOBAL_POSITION_INT;
    - *per-sample latency*: per IMU sample, to the first position that includes
      it (adds the wait for the next 10 Hz output epoch, up to 100 ms x 1/speed);
    - *navigator latency*: bus arrival to MAVLink handed to the socket;
    - each also after start-up alone (solutions at t >= 1 s): until the navigator
      has seen two cold-atom windows it does not know the sensor's cycle, and its
      horizon holds each solution until the next window's measurement (at 1x up
      to 450 ms in the default 2 Hz, 50 % duty scenario); from then on, in the
      default RUNNING calibration, the horizon is just before the next window's
      end, and a solution waits only for IMU data (in the WINDOW modes a solution
      inside a window still waits for that window's measurement, by design);
    - IMU samples sent / received / lost, positions sent / received;
    - CPU per service: seconds of CPU per thread group (from
      ``/proc/self/task/*/stat``) and % of one core over the paced run.

``sweep [--speeds 25,50,100,200,400] [--duration 600]``
    The embedded default at each speed factor: achieved factor over the paced
    part (scenario span / wall span of the navigator's solutions), IMU loss,
    and the navigator's lag (wall time by which the last solution trails its
    due time).  "Sustained" = no loss, achieved >= 97 % of the target, a
    final lag under 1 s and a navigator latency p99 under 100 ms of wall time
    (a navigator that keeps up on average but lets bursts queue for seconds
    does not count).

``guest [--speed 1] [--duration 60]``
    Boots the stock Debian kernel in QEMU (``tests/vm_harness.py``) and runs
    ``qhil run --can socketcan:vcan0`` (services as processes on a real
    vcan0) with the trace on and the receiver in the guest; the same figures,
    plus CPU per process from a 1 Hz ``/proc`` sampler in the guest.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))
RECEIVER = ROOT / "tests" / "mavlink_receiver.py"
TICK = os.sysconf("SC_CLK_TCK")


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _pct(x: np.ndarray) -> str:
    if not len(x):
        return "n/a"
    return f"p50 {np.percentile(x, 50):7.2f}  p99 {np.percentile(x, 99):7.2f}  max {x.max():7.2f}  (n={len(x)})"


# -- analysis (shared by every mode) ----------------------------------------------------------------
def load_trace(directory: Path) -> dict:
    files = sorted(directory.glob("navigator-trace-*.npz"))
    if not files:
        raise SystemExit(f"no navigator trace in {directory}")
    return dict(np.load(files[-1]))


STARTUP_NS = 1_000_000_000
"""Solutions before this data time (ns) are start-up: the navigator is still learning the cold-atom cycle."""


def latencies(trace: dict, received: list[dict] | None) -> dict:
    """Latency arrays in ms (see the module docstring); ``*_steady``: solutions after start-up."""
    imu_t, imu_rx, sol_t, sol_tx = trace["imu_t_ns"], trace["imu_rx_ns"], trace["sol_t_ns"], trace["sol_tx_ns"]
    order = np.argsort(imu_t)
    imu_t, imu_rx = imu_t[order], imu_rx[order]
    out = {}
    k = np.searchsorted(imu_t, sol_t)
    ok = (k < len(imu_t)) & (imu_t[np.minimum(k, len(imu_t) - 1)] == sol_t)
    steady = sol_t >= STARTUP_NS
    out["navigator"] = (sol_tx[ok] - imu_rx[k[ok]]) * 1e-6
    out["navigator_steady"] = (sol_tx[ok & steady] - imu_rx[k[ok & steady]]) * 1e-6
    if received is not None:
        gpi = [m for m in received if m["type"] == "GLOBAL_POSITION_INT"]
        rx_by_ms = {}
        for m in gpi:
            rx_by_ms.setdefault(m["time_boot_ms"], m["rx_mono_ns"])
        sol_ms = sol_t // 1_000_000
        have = np.array([int(ms) in rx_by_ms for ms in sol_ms], bool)
        sol_rx = np.array([rx_by_ms.get(int(ms), 0) for ms in sol_ms], np.int64)
        sel = ok & have
        out["pipeline"] = (sol_rx[sel] - imu_rx[k[sel]]) * 1e-6
        out["pipeline_steady"] = (sol_rx[sel & steady] - imu_rx[k[sel & steady]]) * 1e-6
        # per IMU sample: the first received solution at or after its time tag
        j = np.searchsorted(sol_t[have], imu_t)
        inside = j < have.sum()
        out["per_sample"] = (sol_rx[have][j[inside]] - imu_rx[inside]) * 1e-6
        out["positions_received"] = len(rx_by_ms)
        out["positions_sent"] = len(sol_t)
    return out


def print_latencies(lat: dict) -> None:
    print(f"  navigator latency  (IMU frame read -> MAVLink sent)     ms: {_pct(lat['navigator'])}")
    print(f"    after start-up (t >= 1 s)                            ms: {_pct(lat['navigator_steady'])}")
    if "pipeline" in lat:
        print(f"  pipeline latency   (newest IMU frame -> position recv)  ms: {_pct(lat['pipeline'])}")
        print(f"    after start-up (t >= 1 s)                            ms: {_pct(lat['pipeline_steady'])}")
        print(f"  per-sample latency (any IMU frame -> first position)    ms: {_pct(lat['per_sample'])}")
        print(f"  positions sent {lat['positions_sent']}, received {lat['positions_received']}")


# -- CPU per thread (embedded) --------------------------------------------------------------------
class ThreadCpu:
    """Samples utime+stime of every thread of this process; groups by Python thread name or OS comm."""

    def __init__(self, period_s: float = 0.5):
        self.period_s = period_s
        self.ticks: dict[int, int] = {}
        self.names: dict[int, str] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="bench-cpu-sampler", daemon=True)

    def _sample(self) -> None:
        py = {t.native_id: t.name for t in threading.enumerate() if t.native_id is not None}
        for tid_s in os.listdir("/proc/self/task"):
            tid = int(tid_s)
            try:
                with open(f"/proc/self/task/{tid}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
                with open(f"/proc/self/task/{tid}/comm") as f:
                    comm = f.read().strip()
            except OSError:
                continue
            self.ticks[tid] = int(fields[11]) + int(fields[12])
            if tid not in self.names or tid in py:
                self.names[tid] = py.get(tid, comm)

    def _loop(self):
        while not self._stop.wait(self.period_s):
            self._sample()

    def start(self):
        self._sample()
        self._base = dict(self.ticks)
        self._thread.start()

    def stop(self) -> dict[str, float]:
        self._stop.set()
        self._thread.join()
        self._sample()
        groups: dict[str, float] = {}
        for tid, t in self.ticks.items():
            name = self.names.get(tid, "?")
            if name == "MainThread":
                name = "navigator (main loop)"
            elif name == "can-reader":
                name = "navigator (CAN reader)"
            elif name not in ("imu-emulator", "cold-atom-emulator", "altimeter-emulator", "bench-cpu-sampler"):
                name = "zenoh/python-can runtime threads"
            groups[name] = groups.get(name, 0.0) + (t - self._base.get(tid, 0)) / TICK
        return groups


# -- embedded runs ---------------------------------------------------------------------------------
def embedded(speed: float, duration_s: float, receiver: bool, seed: int = 1) -> dict:
    """One embedded run at ``speed`` with the trace on; returns counters, trace, received messages, CPU."""
    from hil import scenario
    from hil.study.montecarlo import Flight
    from services.cli import pipeline
    from services.bus.common import RunOptions
    scn = scenario.load(None)
    options = RunOptions(speed=speed, duration_s=duration_s, seed=seed)
    flight = Flight(scn, duration_s)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        os.environ["QHIL_TRACE_DIR"] = str(tmp)
        port = _free_udp_port()
        rx = None
        if receiver:
            ready = tmp / "ready"
            rx = subprocess.Popen([sys.executable, str(RECEIVER), "--url", f"udpin:127.0.0.1:{port}",
                                   "--out", str(tmp / "rx.jsonl"), "--ready", str(ready)])
            while not ready.exists():
                time.sleep(0.05)
        cpu = ThreadCpu()
        cpu.start()
        t0 = time.monotonic()
        try:
            result = pipeline.run_embedded(scn, options, f"udpout:127.0.0.1:{port}", "fd", 10.0, None, None, flight)
        finally:
            wall = time.monotonic() - t0
            groups = cpu.stop()
            os.environ.pop("QHIL_TRACE_DIR", None)
        received = None
        if rx is not None:
            time.sleep(0.5)
            rx.send_signal(signal.SIGINT)
            rx.wait(60)
            from mavlink_receiver import read
            received = read(tmp / "rx.jsonl")
        trace = load_trace(tmp)
    return {"counters": result.counters, "trace": trace, "received": received, "cpu": groups, "wall_s": wall,
            "expected_imu": len(flight.imu_t)}


def paced_figures(trace: dict, speed: float) -> tuple[float, float]:
    """(achieved speed factor over the solutions' span, final lag in wall s behind the due time)."""
    t, tx = trace["sol_t_ns"], trace["sol_tx_ns"]
    achieved = (t[-1] - t[0]) / max(tx[-1] - tx[0], 1)
    # due time of the last solution if the first one was on time (the first comes ~one epoch after the start)
    lag = ((tx[-1] - tx[0]) - (t[-1] - t[0]) / speed) * 1e-9
    return float(achieved), float(lag)


def cmd_realtime(a) -> None:
    print(f"embedded default, {a.duration:g} s of scenario at {a.speed:g}x, MAVLink to a receiver process")
    r = embedded(a.speed, a.duration, receiver=True)
    c = r["counters"]
    print(f"  wall {r['wall_s']:.1f} s; IMU samples sent {r['expected_imu']}, received {c['imu.received']}, "
          f"lost {c['imu.lost']} (sequence gaps), rejected {c['imu.rejected']}")
    print_latencies(latencies(r["trace"], r["received"]))
    achieved, lag = paced_figures(r["trace"], a.speed)
    print(f"  achieved speed {achieved:.4f}x, final lag {lag * 1e3:.1f} ms")
    paced = (r["trace"]["sol_tx_ns"][-1] - r["trace"]["sol_tx_ns"][0]) * 1e-9
    print(f"  CPU per service over {r['wall_s']:.0f} s wall (paced part {paced:.0f} s):")
    for name, s in sorted(r["cpu"].items(), key=lambda kv: -kv[1]):
        print(f"    {name:34s} {s:7.2f} s  {100 * s / r['wall_s']:5.1f} % of a core")


def cmd_sweep(a) -> None:
    print(f"embedded default, {a.duration:g} s of scenario per speed; MAVLink udpout to a receiver process")
    print(f"  {'speed':>6} {'wall s':>7} {'achieved':>9} {'lag ms':>8} {'IMU recv':>9} {'lost':>5} "
          f"{'pos recv':>9} {'nav lat p99 ms':>15}  sustained")
    for speed in a.speeds:
        r = embedded(speed, a.duration, receiver=True)
        c = r["counters"]
        achieved, lag = paced_figures(r["trace"], speed)
        lat = latencies(r["trace"], r["received"])
        lost = c["imu.lost"] + (r["expected_imu"] - c["imu.received"])
        ok = lost == 0 and achieved >= 0.97 * speed and lag < 1.0 and np.percentile(lat["navigator"], 99) < 100
        print(f"  {speed:6g} {r['wall_s']:7.1f} {achieved:9.1f} {lag * 1e3:8.1f} {c['imu.received']:9d} {lost:5d} "
              f"{lat['positions_received']:9d} {np.percentile(lat['navigator'], 99):15.1f}  {'yes' if ok else 'NO'}",
              flush=True)


# -- the QEMU guest --------------------------------------------------------------------------------
def proc_sampler(out: str) -> None:
    """Guest side: every 1 s, utime+stime of each ``services.cli.app`` / receiver process; written at SIGINT/SIGTERM."""
    stop = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.set())
    last: dict[int, tuple[str, float]] = {}
    while not stop.wait(1.0):
        for pid in os.listdir("/proc"):
            if not pid.isdigit():
                continue
            try:
                cmd = open(f"/proc/{pid}/cmdline", "rb").read().split(b"\0")
                fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            args = [x.decode() for x in cmd if x]
            if "services.cli.app" in args:
                name = args[args.index("services.cli.app") + 1]
            elif any(x.endswith("mavlink_receiver.py") for x in args):
                name = "mavlink-receiver"
            else:
                continue
            last[int(pid)] = (name, (int(fields[11]) + int(fields[12])) / TICK)
    Path(out).write_text(json.dumps({str(k): v for k, v in last.items()}))


def cmd_guest(a) -> None:
    import vm_harness as vm
    reason = vm.missing()
    if reason:
        raise SystemExit(f"cannot boot a guest: {reason}")
    base = Path(tempfile.mkdtemp(prefix="qhil-bench-guest-"))
    stage = base / "stage"
    vm.prepare_host_caches(stage)
    out = base / "guest"
    out.mkdir()
    extra = (f"export QHIL_TRACE_DIR={out}/trace\n"
             f"{vm.PYTHON} {Path(__file__).resolve()} proc-sampler {out}/cpu.json & SAMPLER=$!")
    body = vm.pipeline_body(out, a.speed, a.duration, extra=extra) + "kill -INT $SAMPLER; wait $SAMPLER\n"
    script = vm.write_script(out, body, stage)
    print(f"QEMU guest (stock {vm.newest_kernel().name}, no KVM), services as processes on vcan0, "
          f"{a.duration:g} s of scenario at {a.speed:g}x; files in {out}")
    r = vm.boot(script, base, timeout_s=a.duration / a.speed + 600)
    print(f"  guest ran {r.wall_s:.0f} s wall (boot, staging, start-up, run, summary)")
    run_log = (out / "run.log").read_text() if (out / "run.log").exists() else r.stdout[-2000:]
    if not (out / "run.rc").exists() or (out / "run.rc").read_text().strip() != "0":
        raise SystemExit(f"guest run failed:\n{(out / 'guest.log').read_text()}\n{run_log}")
    nav = np.load(out / "run" / "navigator.npz")
    c = json.loads(str(nav["counters"]))
    print(f"  IMU samples expected {int(a.duration * 200)}, received {c['imu.received']}, lost {c['imu.lost']}, "
          f"rejected {c['imu.rejected']}")
    from mavlink_receiver import read
    trace = load_trace(out / "trace")
    print_latencies(latencies(trace, read(out / "mavlink.jsonl")))
    achieved, lag = paced_figures(trace, a.speed)
    print(f"  achieved speed {achieved:.4f}x, final lag {lag * 1e3:.1f} ms")
    if (out / "cpu.json").exists():
        cpu = json.loads((out / "cpu.json").read_text())
        print(f"  CPU per process (guest, emulated CPU), over ~{a.duration / a.speed:.0f} s paced:")
        for pid, (name, s) in sorted(cpu.items(), key=lambda kv: -kv[1][1]):
            print(f"    {name:20s} pid {pid:>5}  {s:7.1f} s")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="mode", required=True)
    r = sub.add_parser("realtime")
    r.add_argument("--speed", type=float, default=1.0)
    r.add_argument("--duration", type=float, default=300.0)
    s = sub.add_parser("sweep")
    s.add_argument("--speeds", type=lambda v: [float(x) for x in v.split(",")], default=[25, 50, 100, 200, 400])
    s.add_argument("--duration", type=float, default=600.0)
    g = sub.add_parser("guest")
    g.add_argument("--speed", type=float, default=1.0)
    g.add_argument("--duration", type=float, default=60.0)
    ps = sub.add_parser("proc-sampler")
    ps.add_argument("out")
    a = p.parse_args(argv)
    if a.mode == "proc-sampler":
        proc_sampler(a.out)
        return
    {"realtime": cmd_realtime, "sweep": cmd_sweep, "guest": cmd_guest}[a.mode](a)


if __name__ == "__main__":
    main()
