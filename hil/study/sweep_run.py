"""Running a sweep: tasks on Dask (a local cluster or a scheduler), results on disk, resumable.

The work is cut into tasks of a chunk of cases that fly the same truth, for one realisation or,
when the flights are short, a block of them (:func:`plan`, :data:`TASK_S`); for each realisation r
a task calls :func:`hil.study.montecarlo.realisation`, which draws r's classical IMU once per grade and
noise reading and navigates every distinct run once (common random numbers; uncalibrated cases
share one run).  Each result is a pure function of its case, the seed and r, so where, in what
order or in which task it ran cannot change it: a Dask scheduler only decides where.  The truth
of each route (:class:`hil.flight.Flight`) is one Dask task, computed once, copied to every
worker and recomputed by Dask only if every copy is lost.

On disk, in ``DIR``:

    sweep.json          what the directory holds (the sweep's digest; a foreign one is refused)
    parts/part-N.parquet finished tasks, written atomically every few seconds (rows: one case x
                        realisation, with its error curve); a sweep started again runs only the
                        tasks missing here, after checking every file
    results.parquet     one row per case x realisation: the case's parameters, final and largest
                        horizontal error (m), the navigator's counters
    curves.parquet      the mean (and std) horizontal error against time per case
    summary.md, figures/  see :mod:`hil.study.sweep_report`

Memory is bounded by the tasks in flight (a few per worker) and the buffered results of the last
few seconds, not by the sweep's size; only the final assembly of the curves reads them back, a
bounded batch of cases at a time.
"""
from __future__ import annotations

import contextlib
import json
import logging
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hil.study import montecarlo as mc
from hil.flight import Flight
from hil.scenario import AltimeterConfig, ImuConfig, Scenario
from hil.study.sweep import Sweep, SweepError

FORMAT = "qhil-sweep/1"
CHUNK_RUNS = 24
"""Distinct navigation runs per task at most (a task of the paper study: 22 runs, about 20 s)."""
FLUSH_S = 5.0
"""Finished tasks are written to a part file at least this often (s): what a SIGKILL can lose
(the environment variable QHIL_SWEEP_FLUSH_S overrides it; 0 = after every task)."""
TASK_S = 0.5
"""Work per task at least (s, estimated from the steps it navigates, :data:`STEP_S`): a task of
short flights holds several realisations, so that the scheduler's and the driver's work per task
stays small beside it (the environment variable QHIL_SWEEP_TASK_S overrides it; 0 = one
realisation per task).  The estimate depends only on the sweep, so the same command (with more
realisations too) plans the same tasks and resumes."""
STEP_S = 250e-9
"""A navigation step's cost for :data:`TASK_S`'s estimate (s; the calibrated runs' on this 2-core
machine, rounded up)."""
CURVE_BATCH_BYTES = 256 * 2 ** 20
"""Curves read back at once during the final assembly, at most."""
COUNTERS = ("windows_applied_gyro", "windows_applied_accel", "windows_null_gyro", "windows_null_accel",
            "windows_missed", "altitude_fixes")


@dataclass(frozen=True)
class Task:
    """Realisations ``rs`` of the cases ``cases`` (indices into the sweep), flying the truth of ``group``."""
    id: str
    group: int
    cases: tuple[int, ...]
    rs: tuple[int, ...]


def realisations_per_task(scenario: Scenario, runs: int) -> int:
    """How many realisations one task of ``runs`` distinct navigation runs of ``scenario``'s flight
    holds: enough for :data:`TASK_S` of estimated work, at most 64."""
    target = float(os.environ.get("QHIL_SWEEP_TASK_S", TASK_S))
    work = runs * scenario.duration_s * scenario.imu.rate_hz * STEP_S
    if target <= 0.0 or work <= 0.0:
        return 1
    return int(min(64, max(1, np.ceil(target / work))))


def flight_scenario(s: Scenario) -> Scenario:
    """What a case's truth depends on (route, duration, IMU and altimeter rates), as a scenario."""
    return Scenario(name="flight", duration_s=s.duration_s, route=s.route, imu=ImuConfig(rate_hz=s.imu.rate_hz),
                    altimeter=AltimeterConfig(rate_hz=s.altimeter.rate_hz))


def plan(sweep: Sweep, realisations: int | None = None) -> tuple[list[Scenario], list[Task]]:
    """The truths (one flight scenario per distinct route) and the tasks, realisation-major."""
    flights: list[Scenario] = []
    members: list[list[int]] = []
    for i, sc in enumerate(sweep.cases):
        fs = flight_scenario(sc.scenario)
        if fs not in flights:
            flights.append(fs)
            members.append([])
        members[flights.index(fs)].append(i)
    chunks = []  # (group, case indices, realisations per task)
    for g, idx in enumerate(members):
        keys: dict = {}
        for i in idx:
            keys.setdefault(mc.run_key(sweep.cases[i].case), []).append(i)
        ordered = sorted(keys.items(), key=lambda kv: (kv[0][0].imu_grade, kv[0][0].noise_convention))
        for c in range(0, len(ordered), CHUNK_RUNS):
            part = ordered[c:c + CHUNK_RUNS]
            chunks.append((g, tuple(sorted(i for _, ii in part for i in ii)),
                           realisations_per_task(sweep.cases[idx[0]].scenario, len(part))))
    n = sweep.realisations if realisations is None else realisations
    tasks = []
    for r0 in range(n):
        for c, (g, cases, k) in enumerate(chunks):
            if r0 % k == 0:  # blocks of k realisations from 0: the same blocks for any n
                rs = tuple(range(r0, min(r0 + k, n)))
                tasks.append(Task(f"g{g}c{c}r{r0}" + (f"-{rs[-1]}" if k > 1 else ""), g, cases, rs))
    return flights, tasks


def build_flight(fs: Scenario) -> Flight:
    """The truth of one flight scenario (a Dask task: computed once, shared by the workers)."""
    return Flight(fs)


def run_task(flight: Flight, cases: list, seed: int, rs: tuple[int, ...]) -> list:
    """One task: realisations ``rs`` of ``cases`` (:class:`hil.study.montecarlo.Case`), tracks kept for
    r = 0; one list of results (one per case) per realisation."""
    return [mc.realisation(flight, cases, seed, r, track=(r == 0)) for r in rs]


# -- the results on disk ---------------------------------------------------------------------------
def _list_array(arrays, pa_type):
    import pyarrow as pa
    values = [a for a in arrays if a is not None]
    offsets = np.zeros(len(arrays) + 1, np.int32)
    lens = np.array([0 if a is None else len(a) for a in arrays], np.int64)
    offsets[1:] = np.cumsum(lens)
    flat = np.concatenate(values) if values else np.zeros(0)
    mask = pa.array([a is None for a in arrays])
    return pa.ListArray.from_arrays(pa.array(offsets), pa.array(flat, type=pa_type.value_type), mask=mask)


def _rows_table(digest: str, rows: list[dict]):
    import pyarrow as pa
    cols = {
        "task": pa.array([x["task"] for x in rows], pa.string()),
        "case_index": pa.array([x["case_index"] for x in rows], pa.int32()),
        "case": pa.array([x["case"] for x in rows], pa.string()),
        "realisation": pa.array([x["realisation"] for x in rows], pa.int32()),
        "final_error_m": pa.array([x["final"] for x in rows], pa.float64()),
        "max_error_m": pa.array([x["max"] for x in rows], pa.float64()),
    }
    for k in COUNTERS:
        cols[k] = pa.array([x["counters"][k] for x in rows], pa.int64())
    cols["curve"] = _list_array([x["curve"] for x in rows], pa.list_(pa.float64()))
    cols["t_ns"] = _list_array([x["t_ns"] for x in rows], pa.list_(pa.int64()))
    cols["track_lat"] = _list_array([x["track_lat"] for x in rows], pa.list_(pa.float64()))
    cols["track_lon"] = _list_array([x["track_lon"] for x in rows], pa.list_(pa.float64()))
    return pa.table(cols, metadata={"qhil_sweep": digest, "format": FORMAT})


def _atomic_parquet(table, path: Path) -> None:
    import pyarrow.parquet as pq
    tmp = path.with_name(path.name + ".tmp")
    pq.write_table(table, tmp)
    with open(tmp, "rb") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _read_checked(path: Path, digest: str, columns=None):
    """A results file of this sweep, or a one-line SweepError (corrupt, truncated or foreign)."""
    import pyarrow.parquet as pq
    try:
        table = pq.read_table(path, columns=columns)
    except Exception as exc:  # noqa: BLE001 (pyarrow raises several kinds for a damaged file)
        raise SweepError(f"{path}: corrupt or truncated results file ({str(exc).splitlines()[0]}); "
                         "delete it to run its realisations again") from None
    meta = table.schema.metadata or {}
    if meta.get(b"qhil_sweep", b"").decode() != digest:
        raise SweepError(f"{path}: a results file of another sweep (or not of qhil); nothing was overwritten: "
                         "use another --out or remove it")
    return table


class Store:
    """The sweep's directory: checks what is there, records finished tasks, assembles the outputs."""

    def __init__(self, out: Path, sweep: Sweep, tasks: list[Task]):
        self.out, self.sweep, self.digest = Path(out), sweep, sweep.digest
        self.parts = self.out / "parts"
        self.tasks = {t.id: t for t in tasks}
        self.done: set[str] = set()
        self._buffer: list[dict] = []
        self._last_flush = time.monotonic()
        manifest = self.out / "sweep.json"
        existing = sorted(self.parts.glob("part-*.parquet")) if self.parts.is_dir() else []
        if manifest.exists():
            try:
                doc = json.loads(manifest.read_text())
                ok = doc.get("format") == FORMAT
            except (ValueError, OSError, AttributeError):
                ok = False
            if not ok:
                raise SweepError(f"{manifest}: not a qhil sweep manifest (corrupt or foreign); nothing was overwritten")
            if doc.get("digest") != self.digest:
                raise SweepError(f"{self.out} holds the results of another sweep ({doc.get('name')!r}, "
                                 f"{doc.get('source')}); nothing was overwritten: use another --out or remove it")
        elif existing or (self.out / "results.parquet").exists():
            raise SweepError(f"{self.out} has results files but no sweep.json: not a directory of this sweep; "
                             "nothing was overwritten")
        for name in ("results.parquet", "curves.parquet"):
            if (self.out / name).exists():
                _read_checked(self.out / name, self.digest, columns=[])
        self._next = 0
        for p in existing:
            table = _read_checked(p, self.digest, columns=["task", "case_index"])
            tids = table.column("task").to_pylist()
            counts: dict = {}
            for tid in tids:
                counts[tid] = counts.get(tid, 0) + 1
            for tid, n in counts.items():
                t = self.tasks.get(tid)
                if t is not None and n != len(t.cases) * len(t.rs):
                    raise SweepError(f"{p}: task {tid} has {n} rows, expected {len(t.cases) * len(t.rs)}: corrupt "
                                     "results file; delete it to run its realisations again")
                self.done.add(tid)
            self._next = max(self._next, int(p.stem.split("-")[1]) + 1)
        self.existing = existing
        for tmp in (self.parts.glob("part-*.parquet.tmp") if self.parts.is_dir() else ()):
            tmp.unlink()  # a part being written when the sweep was killed: its tasks are not in `done`

    def begin(self) -> None:
        """Claim the directory for this sweep (``sweep.json``), once its tasks are about to run: a sweep that
        never started (its scheduler unreachable) leaves the directory as it found it."""
        manifest = self.out / "sweep.json"
        if not manifest.exists():
            self.out.mkdir(parents=True, exist_ok=True)
            manifest.write_text(json.dumps({"format": FORMAT, "digest": self.digest, "name": self.sweep.name,
                                            "source": self.sweep.source, "cases": len(self.sweep.cases)}, indent=1))

    def add(self, task: Task, results: list) -> None:
        """Record a finished task's results (per realisation, one :class:`hil.study.montecarlo.RunResult`
        per case)."""
        for r, per_case in zip(task.rs, results):
            for i, res in zip(task.cases, per_case):
                self._buffer.append({
                    "task": task.id, "case_index": i, "case": self.sweep.cases[i].name, "realisation": r,
                    "final": float(res.error[-1]), "max": float(res.error.max()), "counters": res.counters,
                    "curve": res.error, "t_ns": res.t_ns if r == 0 else None,
                    "track_lat": res.track_lat, "track_lon": res.track_lon})
        self.done.add(task.id)
        if time.monotonic() - self._last_flush >= float(os.environ.get("QHIL_SWEEP_FLUSH_S", FLUSH_S)):
            self.flush()

    def flush(self) -> None:
        """Write the buffered results as one new part file (atomically)."""
        self._last_flush = time.monotonic()
        if not self._buffer:
            return
        self.parts.mkdir(parents=True, exist_ok=True)
        path = self.parts / f"part-{self._next:06d}.parquet"
        _atomic_parquet(_rows_table(self.digest, self._buffer), path)
        self._next += 1
        self._buffer = []

    def part_files(self) -> list[Path]:
        return sorted(self.parts.glob("part-*.parquet")) if self.parts.is_dir() else []


# -- execution ------------------------------------------------------------------------------------
REACH_TIMEOUT_S = 5.0
"""Seconds a scheduler's address is given to accept a TCP connection before the sweep says it is unreachable
(a refused connection is reported at once; Dask's own connect timeout, 30 s here, follows for the handshake)."""


def check_reachable(scheduler: str, timeout_s: float = REACH_TIMEOUT_S) -> None:
    """Raise :class:`hil.study.sweep.SweepError` in one line when nothing accepts a TCP connection at ``scheduler``
    (tcp://HOST:PORT or tls://HOST:PORT) within ``timeout_s``: refused at once, or no answer."""
    import socket
    from urllib.parse import urlparse
    u = urlparse(scheduler)
    try:
        socket.create_connection((u.hostname, u.port), timeout=timeout_s).close()
    except ConnectionRefusedError:
        raise SweepError(f"--scheduler {scheduler}: connection refused (no Dask scheduler listening there); "
                         "nothing was started") from None
    except TimeoutError:
        raise SweepError(f"--scheduler {scheduler}: no answer within {timeout_s:g} s; nothing was started") from None
    except OSError as exc:
        raise SweepError(f"--scheduler {scheduler}: {exc.strerror or exc}; nothing was started") from None


@contextlib.contextmanager
def client_for(scheduler: str | None, workers: int | None):
    """A Dask client: on ``scheduler`` (tcp://HOST:PORT, checked reachable first: :func:`check_reachable`), or on
    a local cluster of ``workers`` single-threaded processes (default: every core) bound to 127.0.0.1,
    dashboard off."""
    from distributed import Client, LocalCluster
    if scheduler:
        check_reachable(scheduler)
        with Client(scheduler, timeout=30, set_as_default=False) as client:
            yield client
        return
    n = workers or os.cpu_count() or 1
    with LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address="127.0.0.1:0", silence_logs=logging.ERROR) as cluster, \
            Client(cluster, set_as_default=False) as client:
        yield client


class Interrupted(Exception):
    """Raised by :func:`run` after ``stop_after`` tasks (tests of resuming)."""


def run(sweep: Sweep, out: str | Path, scheduler: str | None = None, workers: int | None = None,
        progress: bool = True, stop_after: int | None = None, log=None, on_task=None) -> dict:
    """Run what is missing of ``sweep`` into ``out``, then write the tables, summary and figures.

    Returns the assembled outputs (:func:`assemble`).  ``stop_after`` tasks: stop there and raise
    :class:`Interrupted` (what finished is on disk).  ``on_task(n)`` is called after the n-th
    finished task of this run is recorded.
    """
    from tqdm import tqdm
    out = Path(out)
    flights, tasks = plan(sweep)
    store = Store(out, sweep, tasks)
    todo = [t for t in tasks if t.id not in store.done]
    n_cases, reals = len(sweep.cases), sweep.realisations
    per_case = np.zeros(n_cases, np.int64)
    for t in tasks:
        if t.id in store.done:
            per_case[list(t.cases)] += len(t.rs)
    if log and len(todo) < len(tasks):
        log(f"qhil sweep: {len(tasks) - len(todo)} of {len(tasks)} tasks already in {out / 'parts'}, "
            f"running the {len(todo)} missing")
    bar = tqdm(total=n_cases * reals, initial=int(per_case.sum()), unit="run", desc="case x realisation",
               file=sys.stderr, disable=not progress, dynamic_ncols=True, smoothing=0.1)
    bar.set_postfix_str(_postfix(per_case, reals))
    try:
        if todo:
            with client_for(scheduler, workers) as client:
                store.begin()
                _execute(client, sweep, flights, todo, store, bar, per_case, stop_after, on_task)
    except _Stop:
        raise Interrupted(f"stopped after {stop_after} tasks") from None
    finally:
        store.flush()
        bar.close()
    return assemble(sweep, out, store)


def _postfix(per_case, reals) -> str:
    """The progress bar's words: cases with every realisation done, realisations done in every case."""
    return (f"cases complete {int((per_case >= reals).sum())}/{len(per_case)}, "
            f"realisations complete {int(per_case.min()) if len(per_case) else 0}/{reals}")


class _Stop(Exception):
    pass


def _execute(client, sweep, flights, todo, store, bar, per_case, stop_after, on_task):
    from distributed import as_completed
    tag = sweep.digest[:16]
    nthreads = sum(client.nthreads().values()) or 1
    limit = max(2 * nthreads, 4)
    flight_futures = {}
    for g in sorted({t.group for t in todo}):
        flight_futures[g] = client.submit(build_flight, flights[g], key=f"qhil-flight-{tag}-{g}", pure=False)
        exc = flight_futures[g].exception()  # waits for the truth without fetching it
        if exc is not None:
            raise exc
        with contextlib.suppress(Exception):
            client.replicate([flight_futures[g]])  # a copy on every worker: one that dies loses nothing
    pending = {}
    it = iter(todo)
    ac = as_completed(loop=client.loop)

    def submit_next():
        t = next(it, None)
        if t is None:
            return
        cases = [sweep.cases[i].case for i in t.cases]
        fut = client.submit(run_task, flight_futures[t.group], cases, sweep.seed, t.rs,
                            key=f"qhil-{tag}-{t.id}", pure=False)
        pending[fut.key] = t
        ac.add(fut)

    for _ in range(limit):
        submit_next()
    done = 0
    reals = sweep.realisations
    for fut in ac:
        t = pending.pop(fut.key)
        results = fut.result()
        fut.release()
        store.add(t, results)
        per_case[list(t.cases)] += len(t.rs)
        bar.update(len(t.cases) * len(t.rs))
        bar.set_postfix_str(_postfix(per_case, reals), refresh=False)
        done += 1
        if on_task is not None:
            on_task(done)
        if stop_after is not None and done >= stop_after:
            for f in list(ac.futures):
                f.cancel()
            raise _Stop()
        submit_next()


# -- assembly ------------------------------------------------------------------------------------
def _list_column(table, name):
    col = table.column(name).combine_chunks()
    return col.offsets.to_numpy(), col.values.to_numpy(), col.is_null().to_numpy(zero_copy_only=False)


def read_rows(store: Store, realisations: int) -> dict:
    """Scalars of every (case, realisation) row on disk (duplicates dropped): columns as arrays."""
    import pyarrow as pa
    tables = []
    for p in store.part_files():
        t = _read_checked(p, store.digest, columns=["task", "case_index", "realisation", "final_error_m",
                                                    "max_error_m", *COUNTERS])
        tables.append(t)
    t = pa.concat_tables(tables) if tables else None
    if t is None:
        return {}
    ci = t.column("case_index").to_numpy()
    r = t.column("realisation").to_numpy()
    keep = r < realisations
    order = np.lexsort((r, ci))
    order = order[keep[order]]
    key = ci[order].astype(np.int64) * (1 << 32) + r[order]
    first = np.concatenate([[True], key[1:] != key[:-1]]) if len(key) else np.zeros(0, bool)
    order = order[first]
    return {name: t.column(name).to_numpy()[order] for name in t.column_names if name != "task"}


def read_curves(store: Store, cases: list[int], realisations: int, tracks: bool = False) -> dict:
    """Error curves (realisation-major (R, n) arrays), epochs and realisation 0's track and counters
    for the cases ``cases``: {case_index: dict(errors, t_ns, track_lat, track_lon)}."""
    want = set(cases)
    got: dict = {i: {} for i in cases}
    extra: dict = {i: {} for i in cases}
    cols = ["case_index", "realisation", "curve", "t_ns"] + (["track_lat", "track_lon"] if tracks else [])
    for p in store.part_files():
        t = _read_checked(p, store.digest, columns=cols)
        ci = t.column("case_index").to_numpy()
        rr = t.column("realisation").to_numpy()
        rows = [k for k in range(len(ci)) if ci[k] in want and rr[k] < realisations]
        if not rows:
            continue
        off, vals, _ = _list_column(t, "curve")
        toff, tvals, tnull = _list_column(t, "t_ns")
        tr = {n: _list_column(t, n) for n in cols[4:]}
        for k in rows:
            i, r = int(ci[k]), int(rr[k])
            got[i].setdefault(r, vals[off[k]:off[k + 1]])
            if r == 0 and not tnull[k]:
                extra[i]["t_ns"] = tvals[toff[k]:toff[k + 1]]
                for n, (o, v, null) in tr.items():
                    if not null[k]:
                        extra[i][n] = v[o[k]:o[k + 1]]
    out = {}
    for i in cases:
        if len(got[i]) != realisations:
            raise SweepError(f"{store.out}: case {i} has {len(got[i])} of {realisations} realisations on disk")
        out[i] = {"errors": np.vstack([got[i][r] for r in range(realisations)]), **extra[i]}
    return out


def assemble(sweep: Sweep, out: Path, store: Store | None = None) -> dict:
    """Write results.parquet, curves.parquet, summary.md and the figures from the part files.

    Returns {"rows": per-row scalars, "curves": {case_index: (t_s, mean, std)}, "files": [...]}.
    """
    import pyarrow as pa

    from hil.study import sweep as sweep_mod
    from hil.study import sweep_report
    out = Path(out)
    if store is None:
        store = Store(out, sweep, plan(sweep)[1])
    reals = sweep.realisations
    rows = read_rows(store, reals)
    n = len(sweep.cases)
    if len(rows.get("case_index", [])) != n * reals:
        raise SweepError(f"{out}: {len(rows.get('case_index', []))} of {n * reals} results on disk; "
                         "run the same command again to finish the sweep")
    ci = rows["case_index"]
    cols = {"case": pa.array([sweep.cases[i].name for i in ci], pa.string()),
            "case_index": pa.array(ci, pa.int32()),
            "label": pa.array([sweep.cases[i].label for i in ci], pa.string()),
            "realisation": pa.array(rows["realisation"], pa.int32()),
            "seed": pa.array(np.full(len(ci), sweep.seed), pa.int64())}
    for key in sweep.swept:
        values = [sweep_mod.value_of(sweep.cases[i], key) for i in range(n)]
        cols[key] = pa.array([values[i] for i in ci])
    for name in ("final_error_m", "max_error_m", *COUNTERS):
        cols[name] = pa.array(rows[name])
    meta = {"qhil_sweep": store.digest, "format": FORMAT, "sweep": sweep.name}
    _atomic_parquet(pa.table(cols, metadata=meta), out / "results.parquet")
    # curves, a bounded batch of cases at a time
    first = read_curves(store, [0], reals)[0]["errors"]
    batch = max(1, int(CURVE_BATCH_BYTES // max(1, first.shape[1] * 8 * reals)))
    curves = {}
    for b in range(0, n, batch):
        for i, d in read_curves(store, list(range(b, min(n, b + batch))), reals).items():
            curves[i] = (d["t_ns"] * 1e-9, d["errors"].mean(axis=0), d["errors"].std(axis=0))
    lens = [len(curves[i][0]) for i in range(n)]
    idx = np.repeat(np.arange(n), lens)
    ctable = pa.table({"case": pa.array([sweep.cases[i].name for i in idx], pa.string()),
                       "case_index": pa.array(idx, pa.int32()),
                       "t_s": pa.array(np.concatenate([curves[i][0] for i in range(n)])),
                       "mean_error_m": pa.array(np.concatenate([curves[i][1] for i in range(n)])),
                       "std_error_m": pa.array(np.concatenate([curves[i][2] for i in range(n)])),
                       "realisations": pa.array(np.full(len(idx), reals), pa.int32())},
                      metadata=meta)
    _atomic_parquet(ctable, out / "curves.parquet")
    files = ["results.parquet", "curves.parquet"]
    files += sweep_report.write(out, sweep, rows, curves)
    return {"rows": rows, "curves": curves, "files": files, "store": store}
