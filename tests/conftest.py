"""Shared fixtures: the Brighton-Edinburgh flight's truth is computed once per test session.

Every subprocess a test starts inherits ``PYTHONFAULTHANDLER=1`` (a crash in native code leaves its
Python stack on stderr), and the guest tests (marker ``vm``) get the guest boot's limit as their timeout.
Before any test runs, the navigation core's numba kernels are compiled (or loaded) once
(:func:`pytest_configure`).
"""
import os
import subprocess
import sys
from pathlib import Path

import pytest

from hil import scenario
from hil.study import montecarlo


os.environ.setdefault("PYTHONFAULTHANDLER", "1")

WARM_TIMEOUT_S = 1800
"""Seconds the kernels' compilation before the session may take (about 70 s on a quiet 2-core machine from
a fresh clone; several times that with the cores loaded)."""


def pytest_configure(config):
    """Compile (or load from numba's cache) every kernel of the truth and the navigator once, in a process of
    its own, before the first test (in the xdist controller, before its workers start; not in a worker).
    On a fresh clone the first ``qhil run`` otherwise compiles ``hil.kernel.run_block`` inside a test, in
    each worker at once: with both cores loaded by another process that took over the 120 s that
    ``tests/test_bad_input.py`` gives a 2 s run (loaded host-suite run 1 of 10, stop 37).  A failure here is
    reported and the tests then show it themselves."""
    if hasattr(config, "workerinput") or config.option.collectonly or config.option.help:
        return
    root = Path(__file__).resolve().parents[1]
    try:
        r = subprocess.run([sys.executable, "-c", "from hil.warm import warm; warm()"], cwd=root,
                           capture_output=True, text=True, timeout=WARM_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        print(f"conftest: compiling the kernels took over {WARM_TIMEOUT_S} s; the tests compile them", file=sys.stderr)
        return
    if r.returncode != 0:
        print(f"conftest: compiling the kernels failed (exit {r.returncode}): {r.stderr[-2000:]}", file=sys.stderr)


def pytest_collection_modifyitems(config, items):
    """The guest tests share one boot (``guest_checks``) of up to GUEST_TIMEOUT_S: their timeout is that
    plus ten minutes for staging and the host-side comparisons, unless a test names its own."""
    from vm_harness import GUEST_TIMEOUT_S
    for item in items:
        if item.get_closest_marker("vm") is not None and item.get_closest_marker("timeout") is None:
            item.add_marker(pytest.mark.timeout(GUEST_TIMEOUT_S + 600))


@pytest.fixture(scope="session")
def paper_scenario():
    return scenario.load("brighton-edinburgh")


@pytest.fixture(scope="session")
def paper_flight(paper_scenario):
    """The full ~6052 s flight: trajectory, true 200 Hz increments, altimeter fixes."""
    return montecarlo.Flight(paper_scenario)


@pytest.fixture(scope="session")
def short_flight(paper_scenario):
    """The first 300 s of the same flight."""
    return montecarlo.Flight(paper_scenario, 300.0)


@pytest.fixture(scope="session")
def guest_checks(request, tmp_path_factory):
    """One QEMU guest boot (``tests/vm_harness.py``) for every guest check this session runs: can-utils'
    canplayer (``test_vm_canplayer.py``, first: the shortest), the fault run (``test_vm_faults.py``), the
    process-mode run with a hostile node on vcan0 (``test_vm_vcan.py``'s equality with the embedded run,
    ``test_vm_forgery.py`` and ``test_vm_run_options.py``, all on the same run), a fleet of two aircraft on
    one vcan0 (``test_vm_fleet.py``) and the services on three hosts (``test_vm_hosts.py``), one after the
    other in the same guest, so the boot and the staging are paid once."""
    import vm_harness
    files = {"canplayer": ("test_vm_canplayer.py",), "faults": ("test_vm_faults.py",),
             "fleet": ("test_vm_fleet.py",), "hosts": ("test_vm_hosts.py",),
             "forgery": ("test_vm_vcan.py", "test_vm_forgery.py", "test_vm_run_options.py")}
    wanted = [name for name, fs in files.items()
              if any(f in item.nodeid for f in fs for item in request.session.items)]
    return vm_harness.run_checks(tmp_path_factory.mktemp("guest"), wanted)
