"""In what order one Zenoh session's subscribers see puts on two keys made one after the other.

Run: ``.venv/bin/python benchmarks/zenoh_delivery_order.py [PAIRS]`` (default 1000).  One in-process
session (the embedded run's: it listens nowhere), one callback subscriber per key, and PAIRS times a
put on ``qhil-order/a`` then one on ``qhil-order/b`` from this thread.  Prints how many callbacks ran on
the publishing thread, how many pairs arrived b before a, and whether each key's own samples kept
their order.  Why it matters: an emulator publishes its last data, then its done message, then
removes its liveliness token, on three keys; the navigator and the recorder must not take the later
ones as proof that the earlier arrived (``services.bus.common.PeerWatch``).
"""
from __future__ import annotations

import sys
import threading
import time

from services.bus.connections import open_zenoh


def main(pairs: int = 1000) -> None:
    seen: list[tuple[str, int, int]] = []
    lock = threading.Lock()

    def cb(sample):
        with lock:
            seen.append((str(sample.key_expr), int(bytes(sample.payload.to_bytes())), threading.get_ident()))

    with open_zenoh(None, True) as session:
        subs = [session.declare_subscriber(k, cb) for k in ("qhil-order/a", "qhil-order/b")]
        me = threading.get_ident()
        for i in range(pairs):
            session.put("qhil-order/a", str(i).encode())
            session.put("qhil-order/b", str(i).encode())
        deadline = time.monotonic() + 10.0
        while len(seen) < 2 * pairs and time.monotonic() < deadline:
            time.sleep(0.01)
        for s in subs:
            s.undeclare()
    where = {}
    for pos, (key, i, _) in enumerate(seen):
        where[(key, i)] = pos
    b_first = sum(1 for i in range(pairs) if where.get(("qhil-order/b", i), -1) < where.get(("qhil-order/a", i), -1))
    in_order = all([i for k, i, _ in seen if k == key] == sorted(i for k, i, _ in seen if k == key)
                   for key in ("qhil-order/a", "qhil-order/b"))
    print(f"{len(seen)} of {2 * pairs} samples arrived; {sum(t == me for _, _, t in seen)} callbacks on the "
          f"publishing thread; {b_first} of {pairs} pairs arrived b before a; each key in its own order: {in_order}")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 1000)
