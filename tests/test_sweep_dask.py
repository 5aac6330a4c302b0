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

from hil.study import montecarlo as mc
from hil.study import sweep, sweep_run
from procs import kill_group, popen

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
        p = popen([DASK, *args], cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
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
            kill_group(p, 30)  # the worker the test killed, and the others: each with its process group


def test_a_sweep_on_a_scheduler_equals_the_local_run_also_when_a_worker_is_killed(cluster, tmp_path, monkeypatch):
    monkeypatch.setenv("QHIL_SWEEP_TASK_S", "0")  # one realisation per task: the kill lands mid-sweep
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


def test_a_sweep_through_dask_jobqueue_equals_the_local_run(tmp_path, monkeypatch):
    # dask-jobqueue's own machinery (JobQueueCluster, job scripts, scale(jobs=...)) with its local
    # job runner: each "job" is the worker command a SLURM or PBS job script would run, started
    # here as a process.  Loopback only: the interface "lo" for the scheduler and the workers, every
    # dashboard on 127.0.0.1 (a worker's HTTP server listens on all addresses unless told), and
    # every socket the jobs listen on checked.
    import psutil
    from dask_jobqueue.local import LocalCluster as JobQueueLocal
    from distributed import Client
    monkeypatch.setenv("QHIL_SWEEP_TASK_S", "0")
    src = tmp_path / "dask.sweep.toml"
    src.write_text(SWEEP)
    sw = sweep.load(src)
    with JobQueueLocal(cores=1, processes=1, memory="2GiB", interface="lo", python=sys.executable,
                       worker_extra_args=["--dashboard-address", "127.0.0.1:0"], log_directory=str(tmp_path / "jobs"),
                       scheduler_options={"dashboard_address": "127.0.0.1:0"}) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        cluster.scale(jobs=2)
        with Client(cluster.scheduler_address, timeout=60) as c:
            c.wait_for_workers(2, timeout=120)
            assert all(w.startswith("tcp://127.0.0.1:") for w in c.scheduler_info()["workers"])
        jobs = [psutil.Process(int(j.job_id)) for j in cluster.workers.values()]
        listening = [conn.laddr.ip for p in jobs for q in [p, *p.children(recursive=True)]
                     for conn in q.net_connections("tcp") if conn.status == psutil.CONN_LISTEN]
        assert len(jobs) == 2 and listening and set(listening) == {"127.0.0.1"}, listening
        sweep_run.run(sw, tmp_path / "jobqueue", scheduler=cluster.scheduler_address, progress=False)
    sweep_run.run(sw, tmp_path / "local", workers=2, progress=False)
    for f in ("results.parquet", "curves.parquet"):
        assert pq.read_table(tmp_path / "jobqueue" / f).to_pydict() == pq.read_table(tmp_path / "local" / f).to_pydict()


def test_the_readme_slurm_cluster_runs_single_threaded_workers_with_the_shared_venv():
    # The README's SLURMCluster arguments, as the job script dask-jobqueue writes for them (no
    # SLURM needed to write it): 8 worker processes of one thread each per job (the navigation
    # kernel is single-threaded: a second thread per process would only share one core's work),
    # started with the shared venv's interpreter, 16 GiB and 4 h asked of SLURM.
    from dask_jobqueue.slurm import SLURMJob
    script = SLURMJob(scheduler="tcp://127.0.0.1:8786", name="qhil", cores=8, processes=8, memory="16GiB",
                      walltime="04:00:00", python="/shared/qhil/.venv/bin/python").job_script()
    assert "#SBATCH -t 04:00:00" in script and "#SBATCH --mem=16G" in script
    cmd = [line for line in script.splitlines() if "distributed.cli.dask_worker" in line]
    assert len(cmd) == 1 and cmd[0].startswith("/shared/qhil/.venv/bin/python -m distributed.cli.dask_worker")
    assert "--nthreads 1" in cmd[0] and "--nworkers 8" in cmd[0]
