"""can-utils take qhil's candump export as is: ``canplayer`` puts it on a real vcan0, a listener gets every frame.

Marker ``vm`` (stock Debian kernel in QEMU, ``tests/vm_harness.py``); skipped with the reason when qemu,
a /boot kernel, busybox or vng is missing, or when can-utils is not installed (``apt-get install
can-utils``: the guest runs the host's ``canplayer``).  It shares the one guest boot of the
``guest_checks`` fixture with ``tests/test_vm_vcan.py`` and ``tests/test_vm_faults.py``.

On the host: ``qhil export-can recordings/imu-faults.mcap in.log --channel vcan0`` (candump ``-L``
text, :data:`vm_harness.CANPLAYER`).  In the guest: a python-can listener on vcan0, then ``canplayer -I
in.log -t -g 2``, with no interface assignment (the file names vcan0 itself).  Expected: the listener's
frames, in order, are exactly the log's ``ID##FDATA`` fields, read from the text file, not from the
recording: what canplayer parsed is what the kernel carried.
"""
from __future__ import annotations

import shutil

import pytest

import vm_harness as vm

REASON = vm.missing() or (None if shutil.which("canplayer") else "can-utils not installed (apt-get install can-utils)")
pytestmark = [pytest.mark.vm, pytest.mark.skipif(REASON is not None, reason=f"no canplayer check: {REASON}")]


def test_canplayer_puts_the_exported_log_on_vcan0_frame_for_frame(guest_checks):
    out = guest_checks["canplayer"]
    unfinished = vm.check_finished(guest_checks, "canplayer")
    assert unfinished is None, unfinished
    assert (out / "canplayer.rc").read_text().strip() == "0", guest_checks["log"][-3000:]
    assert (out / "listener.rc").read_text().strip() == "0", guest_checks["log"][-3000:]
    lines = (out / "in.log").read_text().splitlines()
    sent = []
    for ln in lines:
        stamp, iface, frame = ln.split(" ")
        assert iface == "vcan0" and stamp.startswith("(") and stamp.endswith(")"), ln
        sent.append(frame)
    got = (out / "received.txt").read_text().splitlines()
    assert len(sent) == recorded_can_frames(vm.ROOT / "recordings" / f"{vm.CANPLAYER['recording']}.mcap") > 0
    assert got == sent


def recorded_can_frames(path) -> int:
    """CAN frames in a recording, counted with the ``mcap`` package's own reader (not qhil's)."""
    from mcap.reader import make_reader
    with open(path, "rb") as f:
        return sum(1 for _, ch, _ in make_reader(f).iter_messages() if ch.topic.startswith("/can/"))
