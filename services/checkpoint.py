"""The navigator's checkpoint: its core state on disk, written atomically, so a killed navigator resumes.

What is saved (everything the solution depends on, nothing it can recompute):

- the core (:class:`hil.navigator.Navigator`): ``nav`` (strapdown state, see
  :mod:`hil.strapdown`), ``clock`` (int64 ns), ``cal`` (bias estimates rad/s,
  m/s^2, their variances, counters), ``calp`` (checked against the
  configuration), the inputs queued but not yet integrated (IMU rows
  ns + dtheta rad / dv m/s, cold-atom window rows, altimeter fixes ns, m), and
  the raw increments integrated since the last window (for a window that
  arrives late, :meth:`hil.navigator.Navigator.history`);
- the service's bookkeeping (:class:`services.navigator.NavigatorService`):
  last IMU sequence number and time (ns) and increment row, windows half
  received, the last two windows and fixes (horizon prediction), the next
  status time (ns), flags, counters, the error model's covariance and time (s);
- the run: the epoch (wall-clock ns of scenario time 0) and speed factor, so a
  restarted navigator re-publishes the same epoch and the emulators' pacing is
  untouched; how many restarts so far; the wall time (ns) it was written.

Not saved: the solution history and the log of accepted inputs (they grow
without bound); a resumed navigator's ``navigator.npz`` starts at the restart.

File format: ``MAGIC`` (8 bytes), SHA-256 (32 bytes) of the payload, payload =
an ``.npz`` archive (no pickles); scalars travel as one JSON string ``meta``.
A write goes to ``FILE.tmp``, is flushed and fsync'd, then ``os.replace``'d
onto ``FILE`` (and the directory fsync'd), so a reader or a restart sees
either the previous checkpoint or the new one, never a torn one, whenever the
writer is killed.

A file that exists but fails its magic, digest or layout, or that belongs to
another scenario/configuration/vehicle, raises :class:`CheckpointError`: the
navigator refuses to start (one line, exit 2) rather than silently fly from
the wrong state; delete the file to start a fresh run.  A checkpoint of a run
that finished (every emulator done) starts a fresh run with a warning.
"""
from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
import time
from pathlib import Path

import numpy as np

from hil import kernel as kn

MAGIC = b"QHCKPT01"
VERSION = 2
DEFAULT_PERIOD_S = 1.0
"""Seconds of wall time between checkpoints (``--checkpoint-period``): the most a SIGKILL loses."""


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used; the message says why and what to do."""


def fingerprint(service) -> dict:
    """What must match between the run that wrote a checkpoint and the one loading it."""
    ini = service.initial
    return {"scenario": service.scenario.name, "vehicle": service.options.vehicle,
            "config": dataclasses.asdict(service.nav.config), "expect": list(service.expect),
            "initial": [ini.t_ns, ini.lat, ini.lon, ini.h, *map(float, ini.vel_ned), *map(float, ini.euler)]}


def capture(service, epoch: dict, restarts: int, finished: bool = False) -> tuple[dict, dict]:
    """(arrays, meta) describing ``service`` now; ``epoch``: the published start document."""
    nav = service.nav
    p = nav._pending
    keys = sorted(p.windows)
    hist_t, hist = nav.history()
    arrays = {
        "nav": nav.nav, "clock": nav.clock, "cal": nav.cal, "calp": nav.calp,
        "imu_t": np.asarray(p.imu_t, np.int64),
        "imu": np.asarray(p.imu, float).reshape(-1, 6),
        "win_t": np.asarray(keys, np.int64).reshape(-1, 2),
        "win": np.array([p.windows[k] for k in keys], float).reshape(-1, kn.WIN_SIZE),
        "alt": np.asarray(p.alt, float).reshape(-1, 2),
        "alt_t": np.asarray([a[0] for a in p.alt], np.int64),
        "hist_t": hist_t, "hist": hist,
        "err_p": service.errors.p,
        "last_row": np.asarray(service.last_imu_row(), float),
    }
    meta = {
        "version": VERSION, "fingerprint": fingerprint(service), "written_wall_ns": time.time_ns(),
        "t_ns": nav.t_ns, "epoch": epoch, "restarts": restarts, "finished": finished,
        "last_seq": service._last_seq, "last_imu_t": service._last_imu_t,
        "half_windows": [[w[0], w[1], sorted(s)] for w, s in service._windows.items()],
        "last_windows": [list(w) for w in service._last_windows], "ca_seen_t": service._ca_seen_t,
        "alt_last": list(service._alt_last), "next_status_ns": service._next_status_ns,
        "flags": int(service.flags), "counters": service.counters.snapshot(), "err_t_s": service.errors.t_s,
        "history_cut_ns": nav.history_cut_ns,
    }
    return arrays, meta


def encode(arrays: dict, meta: dict) -> bytes:
    """The file's bytes: magic, digest, npz payload."""
    buf = io.BytesIO()
    np.savez(buf, meta=np.array(json.dumps(meta)), **arrays)
    payload = buf.getvalue()
    return MAGIC + hashlib.sha256(payload).digest() + payload


def write_atomic(path: str | os.PathLike, data: bytes) -> None:
    """Replace ``path`` by ``data`` atomically: temp file, fsync, ``os.replace``, fsync of the directory."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view):]
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)
    try:
        dfd = os.open(path.parent, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)


def read(path: str | os.PathLike) -> tuple[dict, dict]:
    """(arrays, meta) from a checkpoint file; :class:`CheckpointError` if it is not a sound one."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise CheckpointError(f"--checkpoint {path}: cannot read: {exc.strerror}") from None
    if len(data) < 40 or data[:8] != MAGIC:
        raise CheckpointError(f"--checkpoint {path}: not a qhil checkpoint (bad magic); delete it to start afresh")
    payload = data[40:]
    if hashlib.sha256(payload).digest() != data[8:40]:
        raise CheckpointError(f"--checkpoint {path}: corrupt (digest mismatch); delete it to start afresh")
    try:
        with np.load(io.BytesIO(payload), allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        meta = json.loads(str(arrays.pop("meta")))
    except Exception as exc:  # a sound digest over a bad layout: written by something else
        raise CheckpointError(f"--checkpoint {path}: unreadable layout: {exc}") from None
    if meta.get("version") != VERSION:
        raise CheckpointError(f"--checkpoint {path}: version {meta.get('version')!r}, expected {VERSION}")
    return arrays, meta


def restore(service, arrays: dict, meta: dict, path="checkpoint") -> None:
    """Put a checkpoint's state into a freshly built ``service`` (same scenario and options).

    The horizon's predictions (last two windows and fixes) are kept; the
    service drops them if the first live IMU sample shows a gap (inputs
    published while it was down never arrive, so the cycle is re-learnt).
    """
    want = fingerprint(service)
    got = meta["fingerprint"]
    if json.loads(json.dumps(want)) != got:
        diff = sorted(k for k in want if json.loads(json.dumps(want[k])) != got.get(k))
        raise CheckpointError(f"--checkpoint {path}: written by another run (differs in {', '.join(diff)}); "
                              "delete it or give another file")
    nav = service.nav
    try:
        for name in ("nav", "clock", "cal"):
            a = getattr(nav, name)
            if arrays[name].shape != a.shape:
                raise CheckpointError(f"--checkpoint {path}: {name} has shape {arrays[name].shape}, expected {a.shape}")
            a[:] = arrays[name]
        if not np.array_equal(arrays["calp"], nav.calp):
            raise CheckpointError(f"--checkpoint {path}: calibration parameters differ from this configuration")
        p = nav._pending
        p.imu_t = [int(t) for t in arrays["imu_t"]]
        p.imu = [row.copy() for row in arrays["imu"]]
        p.windows = {(int(t0), int(t1)): row.copy() for (t0, t1), row in zip(arrays["win_t"], arrays["win"])}
        p.alt = [(int(t), float(h)) for t, h in zip(arrays["alt_t"], arrays["alt"][:, 1])]
        nav.restore_history(arrays["hist_t"], arrays["hist"], int(meta["history_cut_ns"]))
        service.errors.p[:] = arrays["err_p"]
        service.errors.t_s = float(meta["err_t_s"])
    except CheckpointError:
        raise
    except KeyError as exc:
        raise CheckpointError(f"--checkpoint {path}: missing {exc}") from None
    except ValueError as exc:
        raise CheckpointError(f"--checkpoint {path}: {exc}") from None
    service._last_seq = meta["last_seq"]
    service._last_imu_t = int(meta["last_imu_t"])
    service._restored_row = arrays["last_row"].copy()
    service._windows = {(int(a), int(b)): set(s) for a, b, s in meta["half_windows"]}
    service._last_windows = [(int(a), int(b)) for a, b in meta["last_windows"]]
    service._ca_seen_t = int(meta["ca_seen_t"])
    service._alt_last = [int(t) for t in meta["alt_last"]]
    service._next_status_ns = int(meta["next_status_ns"])
    service.flags = int(meta["flags"])
    for k, v in meta["counters"].items():
        service.counters.c[k] = int(v)

