"""Sweeps (issue 11): the file format, a local run against the direct Monte Carlo call, resuming,
damaged and foreign results files.  Expected values come from :func:`hil.study.montecarlo.run_study` on
each case alone (its own truth, no grouping or de-duplication), never from the sweep's output."""
import dataclasses
import json
import shutil
import tomllib

import numpy as np
import pyarrow.parquet as pq
import pytest

from hil.study import montecarlo as mc
from hil import scenario
from hil.study import sweep, sweep_run

SMALL = """
[sweep]
name = "small"
realisations = 3
seed = 11
[base]
duration_s = 60.0
navigator.mechanisation = "euler"
cold_atom.duty_cycle = 0.3
[grid]
navigator.calibration = ["none", "running", "window"]
[[cases]]
name = "short"
duration_s = 40.0
[[cases]]
name = "long"
"""


def small(tmp_path, text=SMALL, **kw):
    p = tmp_path / "small.sweep.toml"
    p.write_text(text)
    return sweep.load(p, **kw)


@pytest.fixture(scope="module")
def local_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("sweep")
    sw = small(d)
    out = d / "local"
    sweep_run.run(sw, out, workers=2, progress=False)
    return sw, out


def frame(path):
    """A Parquet file's columns as numpy arrays (no pandas needed)."""
    return {k: np.asarray(v) for k, v in pq.read_table(path).to_pydict().items()}


def expected(sw):
    """Per case: the errors (realisations x epochs) of the direct Monte Carlo call on that case alone."""
    out = {}
    for sc in sw.cases:
        flight = mc.Flight(sc.scenario)
        out[sc.name] = mc.run_study(flight, [sc.case], sw.realisations, sw.seed, workers=1)[sc.name].errors
    return out


# -- the file format ------------------------------------------------------------------------------
@pytest.mark.parametrize("text, key", [
    ('[sweep]\nrealisations = 2\n[base]\ncold_atom.dutycycle = 0.4\n', "cold_atom.dutycycle"),
    ('[sweep]\nrealisations = 2\n[base]\nnavigator.calibration = 3\n', "navigator.calibration"),
    ('[sweep]\nrealisations = 2\n[grid]\ncold_atom.duty_cycle = []\n', "cold_atom.duty_cycle"),
    ('[sweep]\nrealisations = 2\n[grid]\ncold_atom.duty_cycle = 0.5\n', "cold_atom.duty_cycle"),
    ('[sweep]\nrealisations = 2\n[grid]\ncold_atom.frequency_hz = [1.0, "fast"]\n', "cold_atom.frequency_hz"),
    ('[sweep]\nrealisations = "many"\n', "realisations"),
    ('[sweep]\nrealisations = 0\n', "realisations"),
    ('[sweep]\nrealisation = 5\n', "realisation"),
    ('[sweeps]\nrealisations = 5\n', "sweeps"),
    ('[[cases]]\nname = "a"\nimu.grade = "consumer"\n', "consumer"),
    ('[[cases]]\nname = "a"\ncold_atom.duty_cycle = 1.5\n', "duty_cycle"),
    ('[[cases]]\nname = "a"\nnavigator.noise_convention = "density"\n', "navigator.noise_convention"),
    ('[[cases]]\nname = "a"\nnavigator.calibrate = true\n', "navigator.calibrate"),
    ('[[cases]]\nname = "a"\n[[cases]]\nname = "a"\n', "'a'"),
    ('[base]\nscenario = "no-such-route"\n', "no-such-route"),
])
def test_a_bad_sweep_file_is_one_line_naming_the_key(tmp_path, text, key):
    with pytest.raises(sweep.SweepError) as exc:
        small(tmp_path, text)
    msg = str(exc.value)
    assert "\n" not in msg and key in msg and "small.sweep.toml" in msg, msg


def test_qhil_sweep_reports_a_bad_file_in_one_line_and_exit_2(tmp_path, capsys):
    from hil.study import cli
    p = tmp_path / "bad.sweep.toml"
    p.write_text('[grid]\ncold_atom.duty_cycle = []\n')
    assert cli.main(["sweep", str(p), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "cold_atom.duty_cycle" in err and "empty" in err
    assert not (tmp_path / "o").exists()
    assert cli.main(["sweep", str(p), "--out", str(tmp_path / "o"), "--scheduler", "tcp://10.1.2.3:8786"]) == 2
    assert "127.0.0.1" in capsys.readouterr().err


def test_grid_and_cases_cross_and_set_every_key(tmp_path):
    sw = small(tmp_path)
    assert [c.name for c in sw.cases] == [f"{n}/navigator.calibration={m}" for n in ("short", "long")
                                          for m in ("none", "running", "window")]
    assert sw.swept == ["duration_s", "navigator.calibration"]
    short_window = sw.cases[2]
    assert short_window.scenario.duration_s == 40.0 and short_window.case.navigator.calibration == "window"
    assert short_window.case.navigator.mechanisation == "euler" and short_window.case.cold_atom.duty_cycle == 0.3
    assert sw.cases[0].case.cold_atom is None  # uncalibrated
    assert sw.cases[3].scenario.duration_s == 60.0


def test_the_shipped_paper_sweep_is_the_papers_cases_and_the_matrix():
    sw = sweep.load("paper-study")
    scn = scenario.load()
    cases = mc.paper_cases(scn, "both", "euler", "density")
    for conv in ("density", "per-sample"):
        for mode in ("none", "running", "window", "both"):
            base = cases[0] if mode == "none" else cases[1]
            nav = dataclasses.replace(base.navigator, noise_convention=conv, calibration=mode)
            name = "uncalibrated" if mode == "none" else "calibrated_perfect"
            cases.append(mc.Case(f"matrix/{conv}/{mode}/{name}", nav, base.cold_atom, f"{conv}, {mode}"))
    assert sw.realisations == 50 and sw.seed == 1 and len(sw.cases) == 26 + 8
    assert [c.name for c in sw.cases[:26]] == [c.name for c in cases]
    for got, want in zip(sw.cases, cases):
        assert (got.case.navigator, got.case.cold_atom, got.case.label) == (want.navigator, want.cold_atom, want.label)
        assert mc.run_key(got.case) == mc.run_key(dataclasses.replace(want, altimeter_noise_m=0.0))
    assert mc.unique_runs([c.case for c in sw.cases[:26]]) == 22  # 1100 flights at 50 realisations
    # issue 12's cases: ekf and its bound on the straight route and on the manoeuvre route, the latter
    # with its own uncalibrated run and the paper's scheme
    est = {c.name: c for c in sw.cases[26:]}
    assert all(n.startswith("estimator/") for n in est)
    man = [c for n, c in est.items() if "/manoeuvre/" in n]
    assert {c.scenario.name for c in man} == {"brighton-edinburgh-calibration"} and len(man) == 6
    for c in est.values():
        assert c.case.navigator.misalignment_sigma_deg == c.scenario.cold_atom.misalignment_deg
    assert {c.case.navigator.calibration for c in est.values()} == {"ekf", "bound", "none", "both"}


# -- a local run ----------------------------------------------------------------------------------
def test_local_sweep_equals_the_direct_monte_carlo_call(local_run):
    sw, out = local_run
    want = expected(sw)
    res = frame(out / "results.parquet")
    curves = frame(out / "curves.parquet")
    assert len(res["case"]) == len(sw.cases) * sw.realisations
    for sc in sw.cases:
        sel = res["case"] == sc.name
        assert list(res["realisation"][sel]) == list(range(sw.realisations))
        assert np.array_equal(res["final_error_m"][sel], want[sc.name][:, -1])
        assert np.array_equal(res["max_error_m"][sel], want[sc.name].max(axis=1))
        assert (res["navigator.calibration"][sel] == sc.case.navigator.calibration).all()
        assert np.array_equal(curves["mean_error_m"][curves["case"] == sc.name], want[sc.name].mean(axis=0))
    cal = res["navigator.calibration"]
    assert (res["windows_applied_gyro"][cal == "none"] == 0).all()
    assert (res["windows_applied_gyro"][cal == "window"] > 50).all()
    summary = (out / "summary.md").read_text()
    assert all(sc.name in summary for sc in sw.cases)
    assert (out / "figures" / "final_error_vs_duration_s.png").stat().st_size > 1000
    assert json.loads((out / "sweep.json").read_text())["digest"] == sw.digest


def test_a_realisation_does_not_depend_on_the_other_cases(tmp_path, local_run):
    sw, out = local_run
    one = small(tmp_path, SMALL.replace('["none", "running", "window"]', '["window"]'), realisations=2)
    r = sweep_run.run(one, tmp_path / "one", workers=1, progress=False)
    full = frame(out / "results.parquet")
    got = frame(tmp_path / "one" / "results.parquet")
    for name in ("short/navigator.calibration=window", "long/navigator.calibration=window"):
        a = full["final_error_m"][(full["case"] == name) & (full["realisation"] < 2)]
        assert len(a) == 2 and np.array_equal(a, got["final_error_m"][got["case"] == name])
    assert r["files"][0] == "results.parquet"


# -- resuming -------------------------------------------------------------------------------------
def _tables(out):
    return (pq.read_table(out / "results.parquet").to_pydict(),
            pq.read_table(out / "curves.parquet").to_pydict())


def test_an_interrupted_sweep_resumes_to_the_same_table(tmp_path, local_run, monkeypatch):
    # One realisation per task here (the fixture's run put each chunk's three in one task), so the
    # sweep can stop with tasks left; the tables must equal the fixture's all the same.
    monkeypatch.setenv("QHIL_SWEEP_TASK_S", "0")
    sw, out = local_run
    with pytest.raises(sweep_run.Interrupted):
        sweep_run.run(sw, tmp_path / "r", workers=2, progress=False, stop_after=2)
    store = sweep_run.Store(tmp_path / "r", sw, sweep_run.plan(sw)[1])
    assert 2 <= len(store.done) < len(sweep_run.plan(sw)[1])
    ran = []
    sweep_run.run(sw, tmp_path / "r", workers=2, progress=False, on_task=ran.append)
    assert len(ran) == len(sweep_run.plan(sw)[1]) - len(store.done)  # only what was missing
    assert _tables(tmp_path / "r") == _tables(out)
    ran.clear()
    sweep_run.run(sw, tmp_path / "r", workers=1, progress=False, on_task=ran.append)  # nothing left
    assert ran == [] and _tables(tmp_path / "r") == _tables(out)


def test_blocks_of_realisations_resume_and_grow_to_the_same_table(tmp_path, local_run, monkeypatch):
    # Short flights put several realisations in one task (sweep_run.TASK_S).  With the target set
    # so that the 60 s chunk (3 runs x 60 s x 200 Hz x STEP_S = 9 ms) holds 2 and the 40 s chunk 3:
    sw, out = local_run
    monkeypatch.setenv("QHIL_SWEEP_TASK_S", "0.015")
    tasks = sweep_run.plan(sw)[1]
    assert sorted(len(t.rs) for t in tasks) == [1, 2, 3]
    with pytest.raises(sweep_run.Interrupted):
        sweep_run.run(sw, tmp_path / "b", workers=2, progress=False, stop_after=1)
    ran = []
    sweep_run.run(sw, tmp_path / "b", workers=2, progress=False, on_task=ran.append)
    assert len(ran) == len(tasks) - 1 and _tables(tmp_path / "b") == _tables(out)
    # more realisations: the blocks stay where they were ([0, 1], then [2, 3] where [2] was a
    # block of its own), so the same directory grows to the table of a fresh 5-realisation run
    more = small(tmp_path, realisations=5)
    sweep_run.run(more, tmp_path / "b", workers=2, progress=False)
    sweep_run.run(more, tmp_path / "fresh", workers=2, progress=False)
    assert _tables(tmp_path / "b") == _tables(tmp_path / "fresh")


def test_a_truncated_results_file_is_a_one_line_error_and_nothing_is_overwritten(tmp_path, local_run):
    sw, out = local_run
    d = tmp_path / "t"
    shutil.copytree(out, d)
    part = sorted((d / "parts").glob("part-*.parquet"))[0]
    part.write_bytes(part.read_bytes()[:-100])
    before = {p: p.read_bytes() for p in d.rglob("*") if p.is_file()}
    with pytest.raises(sweep.SweepError) as exc:
        sweep_run.run(sw, d, workers=1, progress=False)
    assert "\n" not in str(exc.value) and part.name in str(exc.value) and "truncated" in str(exc.value)
    assert before == {p: p.read_bytes() for p in d.rglob("*") if p.is_file()}
    res = d / "results.parquet"
    res.write_bytes(res.read_bytes()[:50])
    with pytest.raises(sweep.SweepError, match="results.parquet"):
        sweep_run.Store(d, sw, sweep_run.plan(sw)[1])


def test_results_of_another_sweep_are_refused(tmp_path, local_run):
    sw, out = local_run
    other = small(tmp_path, SMALL.replace("seed = 11", "seed = 12"))
    with pytest.raises(sweep.SweepError, match="another sweep"):
        sweep_run.run(other, out, workers=1, progress=False)
    d = tmp_path / "foreign"
    (d / "parts").mkdir(parents=True)
    shutil.copy(sorted((out / "parts").glob("*.parquet"))[0], d / "parts" / "part-000000.parquet")
    (d / "sweep.json").write_text(json.dumps({"format": sweep_run.FORMAT, "digest": other.digest}))
    with pytest.raises(sweep.SweepError, match="another sweep") as exc:
        sweep_run.run(other, d, workers=1, progress=False)
    assert "\n" not in str(exc.value)


def test_sweep_file_round_trips_through_tomllib():
    text = sweep.path_of("paper-study").read_text()
    assert tomllib.loads(text)["sweep"]["name"] == "paper-study"


def test_qhil_sweep_killed_with_sigkill_resumes_with_the_same_command(tmp_path, monkeypatch):
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path
    root = Path(__file__).resolve().parents[1]
    monkeypatch.setenv("QHIL_SWEEP_TASK_S", "0")  # one realisation per task (40), for the command too
    src = tmp_path / "kill.sweep.toml"
    src.write_text('[sweep]\nrealisations = 40\nseed = 4\n[base]\nduration_s = 120.0\n'
                   '[grid]\nnavigator.calibration = ["none", "both"]\n')
    sw = sweep.load(src)
    cmd = [sys.executable, "-m", "hil.study.cli", "sweep", str(src), "--out", str(tmp_path / "k"), "--workers", "2",
           "--no-progress"]
    env = {**os.environ, "QHIL_SWEEP_FLUSH_S": "0", "PYTHONPATH": str(root)}
    p = subprocess.Popen(cmd, cwd=root, env=env, start_new_session=True,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while not list((tmp_path / "k" / "parts").glob("part-*.parquet")) and time.monotonic() < deadline:
            assert p.poll() is None
            time.sleep(0.05)
    finally:
        os.killpg(p.pid, signal.SIGKILL)  # the command and its worker processes, mid-sweep
        p.wait(timeout=30)
    assert not (tmp_path / "k" / "results.parquet").exists()
    done = sweep_run.Store(tmp_path / "k", sw, sweep_run.plan(sw)[1]).done
    assert 1 <= len(done) < 40
    ran = []
    sweep_run.run(sw, tmp_path / "k", workers=2, progress=False, on_task=ran.append)
    assert len(ran) == 40 - len(done)
    sweep_run.run(sw, tmp_path / "whole", workers=2, progress=False)
    assert _tables(tmp_path / "k") == _tables(tmp_path / "whole")


def test_an_unreachable_scheduler_fails_at_once_and_leaves_the_directory_as_it_was(tmp_path, capsys):
    """``qhil sweep F --scheduler tcp://127.0.0.1:PORT`` with nothing listening on PORT: the refused
    connection is one line and exit code 2, said by the sweep's own check before any Dask client is made
    (Dask's says "Timed out trying to connect", after its 30 s connect timeout: before, the sweep waited
    for it), and no output directory or ``sweep.json`` is left behind; an existing directory keeps exactly
    what it held."""
    import socket
    from hil.study import cli
    sw_file = tmp_path / "small.sweep.toml"
    sw_file.write_text(SMALL)
    with socket.socket() as s:  # a port that was free a moment ago: nothing listens on it
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    for out in (tmp_path / "new", tmp_path / "old"):
        if out.name == "old":
            out.mkdir()
            (out / "notes.txt").write_text("kept")
        rc = cli.main(["sweep", str(sw_file), "--out", str(out), "--scheduler", f"tcp://127.0.0.1:{port}",
                       "--no-progress"])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and "connection refused" in err[-1] and f"127.0.0.1:{port}" in err[-1], err
        if out.name == "new":
            assert not out.exists()
        else:
            assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]
