"""Encode + decode throughput of one IMU sample in both CAN framings, on one core.

Run: ``.venv/bin/python benchmarks/bench_protocols.py``.  Prints samples per
second for: FD physical units (ImuSample -> 64 bytes -> ImuSample), FD raw
counts, classic physical units (ImuSample -> 6 frames -> ClassicReassembler ->
ImuSample) and classic raw counts.  Then the authenticated profile
(``protocols/IMU_CAN_ICD.md`` section 6): microseconds per frame to sign and to verify
(AES-128-CMAC truncated to 64 bits), beside the unauthenticated encode and decode, and the bus
load with and without it (``--auth-only`` for that part alone).
"""

from __future__ import annotations

import time

import statistics
import sys

from protocols import can_bus_load as bl, imu_can as ic, imu_can_auth as auth, imu_can_classic as icc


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


def _us_per_call(fn, n: int, repeats: int = 7) -> float:
    """Median over ``repeats`` of the mean time of one call (us) over ``n`` calls; the machine may be shared."""
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        times.append((time.perf_counter() - t0) / n * 1e6)
    return statistics.median(times)


def auth_cost(n: int = 20_000) -> dict[str, float]:
    """The authenticated profile's cost per frame (us, median of 7 runs of ``n``) and bus loads (fractions)."""
    key = auth.CanAuthKey(bytes.fromhex("2b7e151628aed2a6abf7158809cf4f3c"))
    counts = ic.ImuCounts(1234, 5_000_000_000, (3132, -8, 120_000), (26_317, -1_000, 263_200_000), 3)
    ids = ic.ImuCanIds.from_base(ic.DEFAULT_BASE_ID)
    plain = ic.encode_fd_counts(counts)
    signed = auth.sign_fd(key, ids.fd, plain)
    frames = icc.encode_classic_counts(counts)
    raw = b"".join(d for _, d in frames)
    _, mac = auth.classic_auth_frame(key, ic.DEFAULT_BASE_ID, frames)
    out = {
        "fd encode (unauthenticated)": _us_per_call(lambda: ic.encode_fd_counts(counts), n),
        "fd decode (unauthenticated)": _us_per_call(lambda: ic.decode_fd_counts(plain), n),
        "fd sign (MAC + CRC again)": _us_per_call(lambda: auth.sign_fd(key, ids.fd, plain), n),
        "fd verify (MAC)": _us_per_call(lambda: auth.verify_fd(key, ids.fd, signed), n),
        "classic sign (authenticator frame)": _us_per_call(
            lambda: auth.classic_auth_frame(key, ic.DEFAULT_BASE_ID, frames), n),
        "classic verify (MAC)": _us_per_call(lambda: auth.verify_classic(key, ic.DEFAULT_BASE_ID, raw, mac), n),
    }
    # what the navigator's CAN reader does per FD frame (services.navigator.gate_io.CanImuDecoder.frame): decode, and
    # with the key also the MAC and the frame's digest for the collision check
    from services.navigator.gate_io import CanImuDecoder
    plain_rx, keyed_rx = CanImuDecoder(None), CanImuDecoder(None, auth_key=key)
    out["fd receive, no key (decoder)"] = _us_per_call(lambda: plain_rx.frame(ids.fd, plain), n)
    out["fd receive, key (decoder: + MAC, digest)"] = _us_per_call(lambda: keyed_rx.frame(ids.fd, signed), n)
    loads = {
        "classic 1 Mbit/s": (bl.bus_load("classic"), bl.bus_load("classic", authenticated=True)),
        "classic 500 kbit/s": (bl.bus_load("classic", nominal_bitrate=5e5),
                               bl.bus_load("classic", nominal_bitrate=5e5, authenticated=True)),
        "fd 1 Mbit/s, 2 Mbit/s data": (bl.bus_load("fd", data_bitrate=2e6),
                                       bl.bus_load("fd", data_bitrate=2e6, authenticated=True)),
    }
    return {"us": out, "load": loads}


def print_auth_cost() -> None:
    r = auth_cost()
    print("authenticated profile (IMU_CAN_ICD.md section 6), us per frame, median of 7 x 20000, one core:")
    for name, us in r["us"].items():
        print(f"  {name:42s} {us:7.2f} us")
    print("bus load at 200 Hz, worst-case stuffing (unauthenticated -> authenticated):")
    for name, (a, b) in r["load"].items():
        print(f"  {name:42s} {100 * a:5.1f} % -> {100 * b:5.1f} %")


if __name__ == "__main__":
    if "--auth-only" not in sys.argv[1:]:
        main()
    print_auth_cost()
