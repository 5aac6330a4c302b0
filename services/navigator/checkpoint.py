"""The navigator's checkpoint: its core state on disk, written atomically, so a killed navigator resumes.

What is saved (everything the solution depends on, nothing it can recompute):

- the core (:meth:`hil.navigator.Navigator.state`, arrays ``core.*``):
  strapdown state, clock (int64 ns), bias estimates (rad/s, m/s^2) and their
  variances, the calibration parameters (checked against the configuration),
  the inputs queued but not yet integrated, and the raw increments kept for a
  window that arrives late;
- the input gate (:meth:`services.navigator.input_gate.InputGate.state`, JSON ``gate``):
  the last accepted IMU sample (sequence, time ns, increments), samples held
  for reordering, bridged gaps and IMU health, windows half received, the
  streams' last windows and fixes (horizon prediction), counters by reason;
- the service's outputs: the next status time (ns), flags, the error model's
  covariance and time (s), the vertical accuracy model's fixes (ns) and bias variance;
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
from services.bus.defaults import CHECKPOINT_PERIOD_S


MAGIC = b"QHCKPT01"
VERSION = 4
"""4: the fingerprint holds the seed (a checkpoint of seed 1 does not resume a run with --seed 5)."""
STATE_MAX_ABS = (299_792_458.0 * ((1 << 48) - 1) * 1e-9) ** 2
"""Physics: no state value of a run may exceed (speed of light x the 48-bit time tag's 78.19 h)^2 (about 7e27,
in m^2 for a variance, loosely above any position or velocity): larger, or NaN/inf, is not a state."""
DEFAULT_PERIOD_S = CHECKPOINT_PERIOD_S
"""Seconds of wall time between checkpoints (``--checkpoint-period``): the most a SIGKILL loses."""


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used; the message says why and what to do."""


def fingerprint(service) -> dict:
    """What must match between the run that wrote a checkpoint and the one loading it."""
    ini = service.initial
    return {"scenario": service.scenario.name, "vehicle": service.options.vehicle, "seed": service.options.seed,
            "config": dataclasses.asdict(service.nav.config), "expect": list(service.expect),
            "initial": [ini.t_ns, ini.lat, ini.lon, ini.h, *map(float, ini.vel_ned), *map(float, ini.euler)]}


def capture(service, epoch: dict, restarts: int, finished: bool = False) -> tuple[dict, dict]:
    """(arrays, meta) describing ``service`` now; ``epoch``: the published start document."""
    arrays = {f"core.{k}": v for k, v in service.nav.state().items()}
    arrays["err_p"] = service.errors.p
    meta = {
        "version": VERSION, "fingerprint": fingerprint(service), "written_wall_ns": time.time_ns(),
        "t_ns": service.nav.t_ns, "epoch": epoch, "restarts": restarts, "finished": finished,
        "gate": service.gate.state(), "next_status_ns": service._next_status_ns, "flags": int(service.flags),
        "err_t_s": service.errors.t_s, "vertical": service.vertical.state(),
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
        why = "it holds objects, not arrays" if "allow_pickle" in str(exc) else str(exc).split(". ")[0]
        raise CheckpointError(f"--checkpoint {path}: unreadable layout ({why}): not written by this qhil; "
                              "delete it to start afresh") from None
    if not isinstance(meta, dict):
        raise CheckpointError(f"--checkpoint {path}: unreadable layout: 'meta' is a {type(meta).__name__}, "
                              "not a table; delete it to start afresh")
    if meta.get("version") != VERSION:
        raise CheckpointError(f"--checkpoint {path}: version {meta.get('version')!r}, expected {VERSION}")
    for k, a in arrays.items():
        if a.dtype.kind == "f" and a.size and not (np.isfinite(a).all() and np.abs(a).max() <= STATE_MAX_ABS):
            raise CheckpointError(f"--checkpoint {path}: {k} holds NaN, inf or a value beyond {STATE_MAX_ABS:.1e} "
                                  "(not a navigator state); delete it to start afresh")
        if a.dtype.kind not in "fiub":
            raise CheckpointError(f"--checkpoint {path}: {k} is of type {a.dtype}, not numbers; delete it")
    return arrays, meta


def precheck(path, scenario: str, vehicle: str, seed: int) -> None:
    """Before anything starts: a checkpoint at ``path`` (if any) is sound (:func:`read`) and of this
    scenario, vehicle and seed; :class:`CheckpointError` otherwise.  :func:`restore` checks the rest."""
    if path is None or not Path(path).exists():
        return
    _, meta = read(path)
    got = meta.get("fingerprint")
    if not isinstance(got, dict):
        raise CheckpointError(f"--checkpoint {path}: no fingerprint table; not written by this qhil, delete it")
    if meta.get("finished"):
        return  # a finished run's checkpoint starts a fresh run (with a warning)
    diff = [k for k, v in (("scenario", scenario), ("vehicle", vehicle), ("seed", seed)) if got.get(k) != v]
    if diff:
        raise CheckpointError(f"--checkpoint {path}: written by another run (differs in {', '.join(diff)}); "
                              "delete it or give another file")


def _seed_vertical(service) -> None:
    """The vertical accuracy model of a checkpoint that has none (hil/error_budget.py): the channel as the
    restored core holds it, at the last fix it applied (the fix before taken a nominal period earlier),
    and the fixes it holds queued."""
    clock = service.nav.clock
    stated = service.scenario.altimeter.accuracy_m  # the accuracy the scenario's altimeter states with a fix
    if clock[kn.HAVE_ALT]:
        last_s, period_s = clock[kn.LAST_ALT_NS] * 1e-9, 1.0 / service.scenario.altimeter.rate_hz
        service.vertical.fix(last_s - period_s, stated)
        service.vertical.fix(last_s, stated)
    for t in service.nav.state()["alt_t"]:  # queued, not yet applied
        service.vertical.fix(int(t) * 1e-9, stated)


def restore(service, arrays: dict, meta: dict, path="checkpoint") -> None:
    """Put a checkpoint's state into a freshly built ``service`` (same scenario and options).

    The horizon's predictions (last two windows and fixes) are kept; the
    service drops them if the first live IMU sample shows a gap (inputs
    published while it was down never arrive, so the cycle is re-learnt).
    """
    want = fingerprint(service)
    got = meta.get("fingerprint")
    if not isinstance(got, dict):
        raise CheckpointError(f"--checkpoint {path}: no fingerprint table; not written by this qhil, delete it")
    if json.loads(json.dumps(want)) != got:
        diff = sorted(k for k in want if json.loads(json.dumps(want[k])) != got.get(k))
        raise CheckpointError(f"--checkpoint {path}: written by another run (differs in {', '.join(diff)}); "
                              "delete it or give another file")
    try:
        service.nav.restore({k[len("core."):]: v for k, v in arrays.items() if k.startswith("core.")})
        service.gate.restore(meta["gate"])
        service.errors.p[:] = arrays["err_p"]
        service.errors.t_s = float(meta["err_t_s"])
        if "vertical" in meta:
            service.vertical.restore(meta["vertical"])
        else:  # written before the vertical model: seeded from the restored core
            _seed_vertical(service)
        service._next_status_ns = int(meta["next_status_ns"])
        service.flags = int(meta["flags"])
    except KeyError as exc:
        raise CheckpointError(f"--checkpoint {path}: missing {exc}") from None
    except (ValueError, TypeError, AttributeError, IndexError) as exc:
        raise CheckpointError(f"--checkpoint {path}: {exc}") from None
