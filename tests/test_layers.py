"""The layers point one way, protocols <- hil <- services, the rooms inside them too, and no module imports
itself back.

Rooms (each folder's ``__init__.py`` says what lives there and what it may import): in ``services/``,
``bus`` <- ``navigator``, ``emulators`` <- ``recording`` <- ``view`` <- ``cli`` (:data:`ROOMS`); in ``hil/``,
the core (``hil/*.py``) <- ``study`` (the core imports nothing of the study).  Every module of
``services/`` sits in a room: the package's own folder holds no module but ``__init__.py``.

Every ``import`` and ``from ... import`` statement of every module under ``protocols/``,
``hil/`` and ``services/`` is read with :mod:`ast` (those inside functions too: a
deferred import is still a dependency), resolved to the project's modules, and the
graph is checked: no edge from a lower layer to a higher one, and no cycle (a strongly
connected component of more than one module, or a module importing itself).

The command-line start is checked here as well: ``qhil --help`` imports neither numba
nor scipy, and no module but the entry point configures logging.
"""
from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("protocols", "hil", "services")
RANK = {"protocols": 0, "hil": 1, "services": 2}
"""A module may import from its own layer or a lower one (a smaller rank) only."""


def project_modules(root: Path = ROOT) -> dict[str, Path]:
    """Dotted module name -> file, for every .py file of the three packages."""
    mods = {}
    for pkg in PACKAGES:
        for path in sorted((root / pkg).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            mods[".".join(parts)] = path
    return mods


def imports_of(name: str, path: Path, modules) -> set[str]:
    """The project modules that module ``name`` (file ``path``) imports, anywhere in its body."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    is_pkg = path.name == "__init__.py"
    out: set[str] = set()

    def add(target: str) -> None:
        # the longest prefix of ``target`` that is a project module
        parts = target.split(".")
        for n in range(len(parts), 0, -1):
            cand = ".".join(parts[:n])
            if cand in modules:
                out.add(cand)
                return

    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                add(alias.name)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if is_pkg else name.split(".")[:-1]
                base = base[:len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            for alias in node.names:  # ``from services.cli import pipeline`` imports services.cli.pipeline
                if f"{mod}.{alias.name}" in modules:
                    out.add(f"{mod}.{alias.name}")
                else:
                    add(mod)
    return out


def import_graph(root: Path = ROOT) -> dict[str, set[str]]:
    mods = project_modules(root)
    return {m: imports_of(m, p, mods) for m, p in mods.items()}


def strongly_connected(graph: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's strongly connected components (iterative), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    on_stack: set[str] = set()
    stack: list[str] = []
    comps: list[list[str]] = []
    counter = 0
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            v, it = work[-1]
            for w in it:
                if w not in graph:
                    continue
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                    break
                if w in on_stack:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        comp.append(w)
                        if w == v:
                            break
                    comps.append(sorted(comp))
    return comps


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The import cycles: components of two or more modules, and modules that import themselves."""
    return [c for c in strongly_connected(graph) if len(c) > 1 or c[0] in graph[c[0]]]


ROOMS = {"services.bus": set(),
         "services.navigator": {"services.bus"},
         "services.emulators": {"services.bus"},
         "services.recording": {"services.bus", "services.navigator", "services.emulators"},
         "services.view": {"services.bus", "services.navigator", "services.recording"},
         "services.cli": {"services.bus", "services.navigator", "services.emulators", "services.recording",
                          "services.view"},
         "hil": set(),
         "hil.study": {"hil"}}
"""Room -> the other rooms of its own layer it may import (any lower layer it may, as :data:`RANK` says)."""


def room_of(module: str) -> str:
    """``services.<room>`` for a services module, ``hil.study`` or ``hil`` for a hil one, the package otherwise."""
    parts = module.split(".")
    if parts[0] == "services" and len(parts) > 1:
        return ".".join(parts[:2])
    if parts[0] == "hil" and len(parts) > 1 and parts[1] == "study":
        return "hil.study"
    return parts[0]


def across_rooms(graph: dict[str, set[str]]) -> list[tuple[str, str]]:
    """Imports between two rooms of one layer that :data:`ROOMS` does not allow (a module of ``services/``
    outside any room counts as a room of its own, which may import nothing of its layer)."""
    bad = []
    for a, deps in graph.items():
        for b in deps:
            ra, rb = room_of(a), room_of(b)
            if ra != rb and ra.split(".")[0] == rb.split(".")[0] and rb not in ROOMS.get(ra, set()):
                bad.append((a, b))
    return sorted(bad)


def upward(graph: dict[str, set[str]]) -> list[tuple[str, str]]:
    """Imports from a lower layer into a higher one."""
    return sorted((a, b) for a, deps in graph.items() for b in deps
                  if RANK[b.split(".")[0]] > RANK[a.split(".")[0]])


# -- the checks on this repository ---------------------------------------------

def test_layers_point_one_way():
    assert upward(import_graph()) == []


def test_no_import_cycles():
    assert cycles(import_graph()) == []


def test_rooms_point_one_way():
    assert across_rooms(import_graph()) == []


def test_every_service_module_is_in_a_room():
    loose = sorted(p.name for p in (ROOT / "services").glob("*.py") if p.name != "__init__.py")
    assert loose == []
    rooms = {p.parent.name for p in (ROOT / "services").glob("*/__init__.py")}
    assert {f"services.{r}" for r in rooms} == {r for r in ROOMS if r.startswith("services.")}


def test_the_graph_is_read():
    """A graph that lost its edges would pass the two checks above: known edges are there."""
    g = import_graph()
    assert "services.bus.connections" in g["services.cli.commands"]  # inside a function
    assert "protocols.imu_can" in g["services.emulators.sensors"]  # ``from protocols import imu_can``
    assert "hil.rotation" in g["hil.cold_atom"]  # ``from hil.rotation import small_angle_dcm``


# -- the checks can fail --------------------------------------------------------

def _tree(tmp_path: Path, files: dict[str, str]) -> Path:
    for pkg in PACKAGES:
        (tmp_path / pkg).mkdir()
        (tmp_path / pkg / "__init__.py").write_text("")
    for rel, text in files.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(text)
    return tmp_path


def test_an_upward_import_in_a_function_is_found(tmp_path):
    root = _tree(tmp_path, {"hil/core.py": "def f():\n    from services import tool\n",
                            "services/tool.py": "import hil.core\n",
                            "protocols/codec.py": "from hil.core import f\n"})
    assert upward(import_graph(root)) == [("hil.core", "services.tool"), ("protocols.codec", "hil.core")]


def test_a_cycle_through_a_deferred_import_is_found(tmp_path):
    root = _tree(tmp_path, {"services/a.py": "from services.b import X\n",
                            "services/b.py": "X = 1\ndef f():\n    from . import c\n",
                            "services/c.py": "import services.a as a\n",
                            "services/d.py": "from services import a\n"})
    g = import_graph(root)
    assert g["services.b"] == {"services.c"}  # a relative import, resolved
    assert cycles(g) == [["services.a", "services.b", "services.c"]]


def test_an_import_against_the_rooms_is_found(tmp_path):
    root = _tree(tmp_path, {"services/bus/__init__.py": "", "services/cli/__init__.py": "",
                            "hil/study/__init__.py": "",
                            "services/bus/common.py": "def f():\n    from services.cli import app\n",
                            "services/cli/app.py": "from services.bus import common\n",
                            "hil/earth.py": "from hil.study import report\n",
                            "hil/study/report.py": "from hil import earth\n"})
    assert across_rooms(import_graph(root)) == [("hil.earth", "hil.study.report"),
                                                ("services.bus.common", "services.cli.app")]


def test_a_module_importing_itself_is_a_cycle(tmp_path):
    root = _tree(tmp_path, {"hil/x.py": "def f():\n    import hil.x\n"})
    assert cycles(import_graph(root)) == [["hil.x"]]


# -- start-up and logging -------------------------------------------------------

def test_help_imports_neither_numba_nor_scipy():
    code = "import sys; from services.cli.app import main; sys.exit(main(['--help']))"
    p = subprocess.run([sys.executable, "-X", "importtime", "-c", code], capture_output=True, text=True,
                       cwd=ROOT, timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "reproduce" in p.stdout and "replay" in p.stdout
    imported = {line.split("|")[-1].strip() for line in p.stderr.splitlines() if line.startswith("import time:")}
    assert "services.cli.app" in imported  # the log is read
    heavy = sorted(m for m in imported if m.split(".")[0] in ("numba", "scipy"))
    assert heavy == []


CONFIGURE = ("basicConfig", "dictConfig", "fileConfig", "addHandler", "setLevel")


def logging_configured_in(pkg: str) -> dict[str, set[str]]:
    """File -> the logging configuration calls it makes (``basicConfig``, ``addHandler``, ...)."""
    found: dict[str, set[str]] = {}
    for path in sorted((ROOT / pkg).rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Attribute) and node.attr in CONFIGURE:
                found.setdefault(path.relative_to(ROOT).as_posix(), set()).add(node.attr)
    return found


@pytest.mark.parametrize("pkg", PACKAGES)
def test_only_the_entry_point_configures_logging(pkg):
    expected = {"services/cli/app.py": {"basicConfig"}} if pkg == "services" else {}
    assert logging_configured_in(pkg) == expected


def test_service_warnings_carry_level_and_source():
    """The entry point's format, as a fresh interpreter that runs it prints a logger's warning."""
    code = ("import logging, sys; from services.cli import app as cli; cli.configure_logging(); "
            "logging.getLogger('qhil.navigator').warning('IMU gap of %d samples', 3)")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert p.returncode == 0, p.stderr
    assert p.stderr.strip() == "qhil.navigator WARNING: IMU gap of 3 samples"
