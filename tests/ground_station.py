"""A ground station for tests: a pymavlink ``udpin:127.0.0.1`` receiver in a thread of its own (test helper).

:func:`free_udp_port` picks a loopback port nobody holds; :class:`GroundStation` listens on one,
keeps every message of the types asked for, in receipt order, and can wait until enough of one
type arrived (a sender's last datagrams may still be in flight when it exits).
"""
from __future__ import annotations

import os
import socket
import threading
import time


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that is free now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class GroundStation:
    """Receives MAVLink 2 on ``udpin:127.0.0.1:<port>`` (an 8 MiB receive buffer, so a fast run loses
    nothing to the socket) and keeps the messages whose type is in ``types`` in :attr:`got`.  Use as a
    context manager; :meth:`wait_for` before leaving it."""

    def __init__(self, types) -> None:
        os.environ.setdefault("MAVLINK20", "1")
        from pymavlink import mavutil
        self.types = frozenset(types)
        self.port = free_udp_port()
        self.got: list = []
        self._conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{self.port}", dialect="common")
        self._conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._receive, daemon=True)

    def _receive(self) -> None:
        while not self._stop.is_set():
            m = self._conn.recv_match(blocking=True, timeout=0.1)
            if m is not None and m.get_type() in self.types:
                self.got.append(m)

    def wait_for(self, msg_type: str, count: int, timeout_s: float = 10.0) -> None:
        """Wait (at most ``timeout_s``) until ``count`` messages of ``msg_type`` are in."""
        deadline = time.monotonic() + timeout_s
        while sum(m.get_type() == msg_type for m in self.got) < count and time.monotonic() < deadline:
            time.sleep(0.1)

    def __enter__(self) -> "GroundStation":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(2)
        self._conn.close()
