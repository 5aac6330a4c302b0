"""Optional latency instrumentation of the navigator service (off unless ``QHIL_TRACE_DIR`` is set).

When the environment variable ``QHIL_TRACE_DIR`` names a directory, the
navigator records, with ``time.monotonic_ns()`` (CLOCK_MONOTONIC, shared by
every process on a machine):

- ``imu_t_ns`` / ``imu_rx_ns``: each IMU sample's scenario time tag and the
  instant its last CAN frame was read off the bus by the navigator's reader
  thread (the reader drains the socket continuously, so this is the frame's
  arrival to within the thread's wake-up);
- ``sol_t_ns`` / ``sol_tx_ns``: each solution's scenario time and the instant
  its MAVLink messages had been handed to the link (after ``send``).

At the end of its run the navigator writes ``navigator-trace-<pid>.npz`` there.
The cost when on is two ``array.append`` calls per sample; when off, one
``is None`` test.  ``benchmarks/bench_services.py`` turns these into latencies.
"""
from __future__ import annotations

import os
import time
from array import array
from pathlib import Path

import numpy as np

ENV = "QHIL_TRACE_DIR"


class LatencyTrace:
    """Monotonic receive times of IMU samples and send times of solutions (all ns)."""

    def __init__(self, directory: str | os.PathLike):
        self.directory = Path(directory)
        self.imu_t, self.imu_rx = array("q"), array("q")
        self.sol_t, self.sol_tx = array("q"), array("q")

    @classmethod
    def from_env(cls) -> "LatencyTrace | None":
        d = os.environ.get(ENV)
        return cls(d) if d else None

    def imu_received(self, t_ns: int) -> None:
        self.imu_rx.append(time.monotonic_ns())
        self.imu_t.append(t_ns)

    def solution_sent(self, t_ns: int) -> None:
        self.sol_tx.append(time.monotonic_ns())
        self.sol_t.append(t_ns)

    def save(self) -> Path:
        self.directory.mkdir(parents=True, exist_ok=True)
        path = self.directory / f"navigator-trace-{os.getpid()}.npz"
        np.savez(path, imu_t_ns=np.frombuffer(self.imu_t, np.int64), imu_rx_ns=np.frombuffer(self.imu_rx, np.int64),
                 sol_t_ns=np.frombuffer(self.sol_t, np.int64), sol_tx_ns=np.frombuffer(self.sol_tx, np.int64))
        return path
