"""A sweep on a real Dask scheduler with two worker processes, all on 127.0.0.1, started here:
bit-identical to the local run, and to the direct Monte Carlo call, also when one worker is
SIGKILLed mid-sweep."""
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from hil import montecarlo as mc
from hil import sweep, sweep_run

ROOT = Path(__file__).resolve().parents[1]
DASK = shutil.which("dask", path=str(Path(sys.executable).parent)) or shutil.which("dask")
SWEEP = """
[sweep]
name = "dask"
realisations = 6
seed = 3
[base]
duration_s = 120.0
navigator.mechanisation = "euler"
[grid]
navigator.calibration = ["none", "running", "both"]
cold_atom.duty_cycle = [0.3, 0.5]
"""

pytestmark = pytest.mark.skipif(DASK is None, reason="the dask command line is not installed")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def cluster(tmp_path):
    """``dask scheduler`` and two ``dask worker`` processes (no nanny, one thread each) on 127.0.0.1."""
    port = _free_port()
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    procs = []

    def start(*args):
        log = open(tmp_path / f"dask-{len(procs)}.log", "w")
        p = subprocess.Popen([DASK, *args], cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
        procs.append(p)
        return p

    address = f"tcp://127.0.0.1:{port}"
    start("scheduler", "--host", "127.0.0.1", "--port", str(port), "--dashboard-address", "127.0.0.1:0", "--no-show")
    workers = [start("worker", address, "--host", "127.0.0.1", "--nthreads", "1", "--no-nanny",
                     "--dashboard-address", "127.0.0.1:0", "--name", f"w{i}") for i in range(2)]
    from distributed import Client
    try:
        with Client(address, timeout=60) as c:
            c.wait_for_workers(2, timeout=90)
            info = c.scheduler_info()
        assert all(w.startswith("tcp://127.0.0.1:") for w in info["workers"])
        yield address, workers
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.kill()
            p.wait(timeout=30)


def test_a_sweep_on_a_scheduler_equals_the_local_run_also_when_a_worker_is_killed(cluster, tmp_path):
    address, workers = cluster
    src = tmp_path / "dask.sweep.toml"
    src.write_text(SWEEP)
    sw = sweep.load(src)
    n_tasks = len(sweep_run.plan(sw)[1])
    sweep_run.run(sw, tmp_path / "scheduler", scheduler=address, progress=False)
    sweep_run.run(sw, tmp_path / "local", workers=2, progress=False)

    killed = []

    def kill_one(n):
        if n == 1 and not killed:
            workers[0].send_signal(signal.SIGKILL)
            workers[0].wait(timeout=30)
            killed.append(time.monotonic())

    ran = []
    sweep_run.run(sw, tmp_path / "killed", scheduler=address, progress=False,
                  on_task=lambda n: (ran.append(n), kill_one(n)))
    assert killed and workers[0].returncode == -signal.SIGKILL
    assert len(ran) == n_tasks  # every task once: none lost, none counted twice

    tables = {}
    for name in ("scheduler", "local", "killed"):
        tables[name] = [pq.read_table(tmp_path / name / f).to_pydict() for f in ("results.parquet", "curves.parquet")]
    assert tables["scheduler"] == tables["local"]
    assert tables["killed"] == tables["local"]

    # and the numbers are the direct Monte Carlo call's, case by case
    res = tables["local"][0]
    final = np.asarray(res["final_error_m"])
    case = np.asarray(res["case"])
    for sc in sw.cases[::2]:
        want = mc.run_study(mc.Flight(sc.scenario), [sc.case], sw.realisations, sw.seed, workers=1)[sc.name].errors
        assert np.array_equal(final[case == sc.name], want[:, -1])
