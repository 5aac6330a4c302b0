"""Start-up of the ``qhil`` command line: wall time of ``qhil --help`` and ``qhil COMMAND --help``.

    .venv/bin/python benchmarks/bench_cli_startup.py [--repeat N]

Each command is run N times (default 5) as a fresh process (the console script
``.venv/bin/qhil``, as a user types it); prints the median and the slowest wall
time per command, and whether the heavy modules (numba, scipy, matplotlib,
zenoh, foxglove, pymavlink, can) were imported before the parser answered
(``python -X importtime``).  The target (issue 13): every line within 0.3 s.
Nothing here is a pass/fail test: the figures depend on the machine's load.
"""
from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
QHIL = str(Path(sys.executable).parent / "qhil")
HEAVY = ("numba", "scipy", "matplotlib", "zenoh", "foxglove", "pymavlink", "can", "cryptography", "pyarrow", "dask")


def commands() -> list[str]:
    """Every subcommand's name, as the entry point lists them."""
    sys.path.insert(0, str(ROOT))
    from services.cli.app import build_parser
    sub = next(a for a in build_parser("")._actions if a.dest == "command")
    return sorted(sub.choices)


def wall(argv: list[str], repeat: int) -> list[float]:
    out = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        subprocess.run(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=True)
        out.append(time.perf_counter() - t0)
    return out


def heavy_imports(args: list[str]) -> list[str]:
    """The heavy top-level packages ``qhil ARGS`` imports (from ``-X importtime``'s report on stderr)."""
    code = "import sys; from services.cli.app import main; sys.argv[0] = 'qhil'; sys.exit(main(sys.argv[1:]))"
    r = subprocess.run([sys.executable, "-X", "importtime", "-c", code, *args], cwd=ROOT, capture_output=True,
                       text=True)
    seen = {line.rsplit("|", 1)[-1].strip().split(".")[0] for line in r.stderr.splitlines() if "|" in line}
    return [m for m in HEAVY if m in seen]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeat", type=int, default=5, help="runs per command (default 5)")
    a = p.parse_args(argv)
    print(f"qhil start-up, {a.repeat} runs each ({QHIL})")
    print(f"  {'command':28s} {'median s':>9s} {'max s':>7s}  heavy modules imported")
    for args in [["--help"]] + [[c, "--help"] for c in commands()]:
        t = wall([QHIL, *args], a.repeat)
        heavy = heavy_imports(args)
        print(f"  {' '.join(args):28s} {statistics.median(t):9.3f} {max(t):7.3f}  {', '.join(heavy) or '-'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
