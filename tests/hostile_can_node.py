"""A hostile node on the IMU's CAN bus (issue 14's attacker): it forges the next sample's FD frame from
the last genuine one and sends it at once, ahead of the genuine frame for that sample.

Used in-process on a python-can virtual bus (``tests/test_can_auth.py``) and as a process of its own on
a real vcan0 in the QEMU guest (``tests/test_vm_forgery.py``):

    python tests/hostile_can_node.py --channel vcan0 --mode open|keyed --first K0 --last K1 \
        --out sent.json [--ready FILE]

It answers the newest genuine FD frame it has received, of sample k in [K0, K1) (frames that came in a
burst before it are remembered, not answered), at once:

- mode ``open``: the frame for sample k + 1 forged (:func:`forged_for`: next sequence, time tag one
  period on, the increments with a tilt added, a valid CRC-32), profile byte 0 as on an unauthenticated
  bus.  A navigator without the key cannot tell it from the genuine one, takes whichever comes first, and
  rejects the other as a duplicate.
- mode ``keyed``, by k % 3: 0, the forged frame with the genuine frame's profile byte and MAC copied (it
  has no key to make its own), rejected ``mac``; 1, the forged frame without authenticator,
  ``unauthenticated``; 2, the genuine frame of sample k - 41 again, verbatim, ``stale``.  A forged frame
  and the genuine one for sample k + 1 collide whichever comes first; the repeat does not (it is the
  genuine frame itself, and k - 41 = 0 mod 3 is a sequence no forged frame claims: those are k + 1 for
  k = 0 or 1 mod 3).

Answering the newest frame only keeps each forged frame within a frame or two of the genuine one on the
bus, well inside the gate's memory of claims (``CLAIM_WINDOW`` sequence numbers), whatever the load.
As a process it runs until SIGINT or SIGTERM, then writes what it sent, by reason, as JSON to ``--out``.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
import zlib

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from protocols import imu_can as ic  # noqa: E402

TILT_COUNTS = int(2e-6 / ic.LSB_DTHETA_RAD)  # 2 urad per 5 ms sample about body x: a 0.4 mrad/s roll rate
STALE_LAG = 41
"""Mode ``keyed``: the verbatim repeat is of the genuine frame this many samples back."""


def forged_for(genuine_prev: bytes, copy_mac: bool) -> bytes:
    """The forger's frame for the next sample, prepared from the last genuine one: next sequence, time tag
    one period (5 ms) on, the same increments with a tilt added about body x, a valid CRC-32; ``copy_mac``:
    with the genuine frame's profile byte and MAC copied (bytes 36..47, protocols/IMU_CAN_ICD.md section 6)."""
    c = ic.decode_fd_counts(genuine_prev)
    f = ic.encode_fd_counts(ic.ImuCounts((c.seq + 1) & 0xFFFF, c.t_ns + 5_000_000,
                                         (c.dtheta[0] + TILT_COUNTS, c.dtheta[1], c.dtheta[2]), c.dv, c.status))
    if copy_mac:
        body = f[:36] + genuine_prev[36:48] + f[48:60]
        f = body + zlib.crc32(body).to_bytes(4, "little")
    return f


class HostileNode(threading.Thread):
    """The node (module docstring) on an open python-can ``bus`` (FD), answering samples [first, last)."""

    def __init__(self, bus, first: int, last: int, mode: str = "keyed", base_id: int = ic.DEFAULT_BASE_ID) -> None:
        if mode not in ("open", "keyed"):
            raise ValueError(f"mode must be open or keyed, not {mode!r}")
        super().__init__(name="hostile-node", daemon=True)
        self.bus, self.first, self.last, self.mode = bus, first, last, mode
        self.fd_id = ic.ImuCanIds.from_base(base_id).fd
        self.stop = threading.Event()
        self.sent = {"forged": 0} if mode == "open" else {"mac": 0, "unauthenticated": 0, "stale": 0}
        self.seen: dict[int, bytes] = {}

    def _answer(self, k: int, data: bytes) -> tuple[bytes, str]:
        if self.mode == "open":
            return forged_for(data, copy_mac=False), "forged"
        if k % 3 == 2:
            return self.seen[k - STALE_LAG], "stale"
        return forged_for(data, copy_mac=k % 3 == 0), ("mac" if k % 3 == 0 else "unauthenticated")

    def run(self) -> None:
        import can
        while not self.stop.is_set():
            msg = self.bus.recv(0.05)
            k = None
            while msg is not None:  # every frame waiting, the newest last
                if msg.arbitration_id == self.fd_id and len(msg.data) == ic.FD_LENGTH:
                    data = bytes(msg.data)
                    k = ic.decode_fd_counts(data).seq  # genuine frames pass their CRC: no faults in these runs
                    self.seen[k] = data
                msg = self.bus.recv(0)
            if k is None or not self.first <= k < self.last:
                continue
            out, why = self._answer(k, data)
            self.bus.send(can.Message(arbitration_id=self.fd_id, data=out, is_fd=True, bitrate_switch=True,
                                      is_extended_id=False))
            self.sent[why] += 1

    def close(self) -> None:
        self.stop.set()
        self.join(5)
        self.bus.shutdown()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--channel", default="vcan0", help="SocketCAN interface (a real or virtual CAN device)")
    p.add_argument("--mode", choices=("open", "keyed"), required=True)
    p.add_argument("--first", type=int, required=True, help="first genuine sample answered")
    p.add_argument("--last", type=int, required=True, help="answers samples below this one")
    p.add_argument("--out", required=True, help="JSON file of the frames sent by reason, written at exit")
    p.add_argument("--ready", default=None, help="file created once the node listens")
    a = p.parse_args(argv)
    import can
    stop = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.set())
    node = HostileNode(can.Bus(interface="socketcan", channel=a.channel, fd=True), a.first, a.last, a.mode)
    node.start()
    if a.ready:
        open(a.ready, "w").close()
    stop.wait()
    node.close()
    with open(a.out, "w") as f:
        json.dump(node.sent, f)
    print(f"hostile-can-node: sent {node.sent}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
