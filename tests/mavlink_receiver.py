"""A standalone MAVLink receiver: listens on a pymavlink connection and writes what it got as JSON lines.

Used by the QEMU/vcan0 test and the benchmarks as the *consumer* process of
the navigator's MAVLink stream (a separate process, as a ground station would be).

    python tests/mavlink_receiver.py --url udpin:127.0.0.1:14561 --out rx.jsonl \
        [--ready FILE] [--idle-exit SECONDS] [--signing-key FILE] [--rcvbuf BYTES]

Each line is one message: ``{"rx_mono_ns": <CLOCK_MONOTONIC ns at receipt>,
"type": "GLOBAL_POSITION_INT", "src_system": 1, "src_component": 191, ...fields as pymavlink's
to_dict()}``, a HEARTBEAT's own ``type`` field as ``mav_type`` (units as
on the wire: lat/lon degE7, alt mm, vx/vy/vz cm/s, hdg cdeg).  Messages are kept
in memory and written once at exit (SIGINT, SIGTERM, or ``--idle-exit`` seconds
after the last message; after SIGUSR1, "drain": once the socket has been quiet
for 2 s, so everything queued has been read), so a slow filesystem never delays reception.
``--ready`` is created once the socket is bound.  With ``--signing-key`` the
receiver checks MAVLink 2 signatures (unsigned and forged packets are dropped),
each line gets ``"signed": true|false``, and ``OUT.signing.json`` holds
pymavlink's signing counters.  ``--rcvbuf`` asks the kernel for a larger UDP
receive buffer (SO_RCVBUFFORCE where permitted, else SO_RCVBUF, which the
kernel caps at net.core.rmem_max), so a receiver descheduled for a moment on a
busy machine loses nothing.  Exit code 0.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import sys
import threading
import time

KEEP = ("GLOBAL_POSITION_INT", "ATTITUDE_QUATERNION", "ATTITUDE", "ESTIMATOR_STATUS", "HEARTBEAT", "SYS_STATUS",
        "GPS_INPUT")


DRAIN_IDLE_S = 2.0  # after SIGUSR1: exit once this long has passed with no packet


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--url", required=True, help="pymavlink connection, e.g. udpin:127.0.0.1:14561")
    p.add_argument("--out", required=True, help="JSON-lines file written at exit")
    p.add_argument("--ready", default=None, help="file created once listening")
    p.add_argument("--idle-exit", type=float, default=0.0, help="exit this many s after the last message (0: never)")
    p.add_argument("--signing-key", default=None, help="file with the 32-byte MAVLink 2 signing key to verify with")
    p.add_argument("--rcvbuf", type=int, default=0, help="UDP receive buffer to ask for, bytes (0: the kernel's default)")
    a = p.parse_args(argv)
    if not a.url.split(":")[1].startswith("127."):
        p.error("--url must be on 127.0.0.1")
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil
    stop = threading.Event()
    drain_from: list[float] = []  # CLOCK_MONOTONIC s of the SIGUSR1 that asked for a drain
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.set())
    signal.signal(signal.SIGUSR1, lambda *_: drain_from.append(time.monotonic()))
    conn = mavutil.mavlink_connection(a.url, dialect="common")
    if a.rcvbuf:
        try:  # SO_RCVBUFFORCE is 33 on Linux; Python's socket module does not name it
            conn.port.setsockopt(socket.SOL_SOCKET, getattr(socket, "SO_RCVBUFFORCE", 33), a.rcvbuf)
        except OSError:  # without CAP_NET_ADMIN: as much as net.core.rmem_max allows
            conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, a.rcvbuf)
    if a.signing_key:
        sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
        from protocols.mavlink_mapping import configure_signing, parse_signing_key
        with open(a.signing_key, "rb") as f:
            configure_signing(conn, parse_signing_key(f.read()), sign_outgoing=False)
    if a.ready:
        open(a.ready, "w").close()
    got: list[tuple[int, object]] = []
    last = None
    while not stop.is_set():
        msg = conn.recv_match(blocking=True, timeout=0.2)
        if msg is None:
            if a.idle_exit and last is not None and time.monotonic() - last > a.idle_exit:
                break
            if drain_from and time.monotonic() - max(last or 0.0, drain_from[0]) > DRAIN_IDLE_S:
                break
            continue
        now = time.monotonic_ns()
        last = now * 1e-9
        if msg.get_type() in KEEP:
            got.append((now, msg))
    conn.close()
    tmp = a.out + ".tmp"
    with open(tmp, "w") as f:
        for now, msg in got:
            d = msg.to_dict()
            d["rx_mono_ns"] = now
            if "type" in d:  # HEARTBEAT's own field (MAV_TYPE), not to be lost under the message type
                d["mav_type"] = d.pop("type")
            d["type"] = d.pop("mavpackettype")
            d["src_system"], d["src_component"] = msg.get_srcSystem(), msg.get_srcComponent()
            if a.signing_key:
                d["signed"] = bool(msg.get_signed())
            f.write(json.dumps(d) + "\n")
    os.replace(tmp, a.out)
    if a.signing_key:
        sg = conn.mav.signing
        with open(a.out + ".signing.json", "w") as f:
            json.dump({k: getattr(sg, k) for k in ("sig_count", "goodsig_count", "badsig_count",
                                                  "unsigned_count", "reject_count")}, f)
    print(f"mavlink-receiver: {len(got)} messages to {a.out}", file=sys.stderr)
    return 0


def read(path) -> list[dict]:
    """The messages a receiver wrote, in receipt order."""
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


if __name__ == "__main__":
    sys.exit(main())
