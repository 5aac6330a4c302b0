"""Encode + decode throughput of one IMU sample in both CAN framings, on one core.

Run: ``.venv/bin/python benchmarks/bench_protocols.py``.  Prints samples per
second for: FD physical units (ImuSample -> 64 bytes -> ImuSample), FD raw
counts, classic physical units (ImuSample -> 6 frames -> ClassicReassembler ->
ImuSample) and classic raw counts.
"""

from __future__ import annotations

import time

from protocols import imu_can as ic, imu_can_classic as icc


def _rate(fn, n: int) -> float:
    fn(1000)
    best = 0.0
    for _ in range(3):
        t0 = time.perf_counter()
        fn(n)
        best = max(best, n / (time.perf_counter() - t0))
    return best


def main(n: int = 200_000) -> None:
    counts = ic.ImuCounts(1234, 5_000_000_000, (3132, -8, 120_000), (26_317, -1_000, 263_200_000), 3)
    sample = counts.to_sample()
    encode_fd, decode_fd = ic.encode_fd, ic.decode_fd
    encode_fd_c, decode_fd_c = ic.encode_fd_counts, ic.decode_fd_counts
    encode_cl, encode_cl_c = icc.encode_classic, icc.encode_classic_counts

    def fd_physical(k: int) -> None:
        for _ in range(k):
            decode_fd(encode_fd(sample))

    def fd_counts(k: int) -> None:
        for _ in range(k):
            decode_fd_c(encode_fd_c(counts))

    def classic(item, encode, feed_name):
        """A classic-framing loop: ``item`` (ImuSample or ImuCounts) encoded and fed back ``k`` times."""
        def run(k: int) -> None:
            r = icc.ClassicReassembler()
            feed = getattr(r, feed_name)
            for i in range(k):
                item.seq = i & 0xFFFF
                for can_id, data in encode(item):
                    feed(can_id, data)
            assert r.accepted == k and r.rejected_total == 0
        return run

    classic_physical = classic(sample, encode_cl, "feed")
    classic_counts = classic(counts, encode_cl_c, "feed_counts")

    for name, fn in (("fd  physical (ImuSample)", fd_physical), ("fd  counts   (ImuCounts)", fd_counts),
                     ("classic physical (ImuSample)", classic_physical),
                     ("classic counts   (ImuCounts)", classic_counts)):
        print(f"{name:30s} {_rate(fn, n):12,.0f} samples/s  (encode + decode, one core)")


if __name__ == "__main__":
    main()
