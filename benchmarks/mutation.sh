#!/bin/bash
# Mutation testing (mutmut 3) of the modules that decide what the navigator believes.
#
#   benchmarks/mutation.sh [MODULE ...]      default: every module below; prints the score of each
#   MUTMUT_MAX_CHILDREN=2 (default) parallel mutants; MUTATION_OUT=DIR keeps each module's run there;
#   MUTATION_TEST_TIMEOUT_S=120 (default): a test still running after it fails (pytest-timeout), so a
#   mutant that makes a test wait forever is killed, not left hanging (mutmut limits only CPU time;
#   the thread method, because a test blocked in a lock never sees the signal method's SIGALRM)
#
# Each module is mutated in its own scratch copy of the tracked tree (nothing here is touched),
# against the test files that guard it (the table below).  Needs the `mutation` extra:
#   .venv/bin/pip install -e '.[test,mutation]'
# Not part of .ci/run: it runs the module's tests once per mutant (minutes per module).
# hil/kernel.py is numba-compiled (@njit): mutmut's trampolines cannot enter a compiled function,
# so it is not in the table; tests/test_kernel_rules.py holds hand-made mutants of its rules instead.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
py=${PYTHON:-$root/.venv/bin/python}
declare -A TESTS=(
  [services/input_gate.py]="tests/test_input_gate.py tests/test_reorder_buffer.py"
  [services/imu_reorder.py]="tests/test_reorder_buffer.py tests/test_input_gate.py"
  [services/gate_io.py]="tests/test_input_gate.py tests/test_protocols_imu_can.py tests/test_can_auth.py"
  [protocols/imu_can.py]="tests/test_protocols_imu_can.py tests/test_protocols_dbc.py"
  [protocols/imu_can_classic.py]="tests/test_protocols_imu_can.py tests/test_protocols_dbc.py tests/test_can_auth.py"
)
# Tests of those files left out of a module's run (pytest -k): end-to-end runs that take tens of seconds a
# mutant and reach the module only through paths the unit tests there already drive
FAST="not embedded and not keyed_run and not live_navigator and not bad_key and not hostile and not alarm_shows"
FAST="$FAST and not keyed_recording and not qhil_replay"
declare -A SELECT=(
  [services/gate_io.py]="$FAST"
  [protocols/imu_can_classic.py]="$FAST"
)
mods=("$@")
[ ${#mods[@]} -gt 0 ] || mods=(services/input_gate.py services/imu_reorder.py services/gate_io.py
                               protocols/imu_can.py protocols/imu_can_classic.py)
SUMMARY='
import re, sys, collections
c = collections.Counter()
for line in open("results.txt"):
    m = re.match(r"\s*(\S+__mutmut_\d+): (.+)", line)
    if m:
        c[m.group(2).strip()] += 1
n = sum(c.values())
k = c.get("killed", 0) + c.get("timeout", 0)
print(f"{sys.argv[1]}: {k}/{n} killed ({100.0 * k / max(n, 1):.1f} %); " + ", ".join(f"{v} {s}" for s, v in sorted(c.items())))
'
out=${MUTATION_OUT:-$(mktemp -d /tmp/qhil-mutation.XXXXXX)}
for m in "${mods[@]}"; do
  [ -n "${TESTS[$m]:-}" ] || { echo "mutation.sh: no test table entry for $m (known: ${!TESTS[*]})" >&2; exit 2; }
  w=$out/$(echo "$m" | tr / _)
  rm -rf "$w" && mkdir -p "$w"
  (cd "$root" && git ls-files -z hil services protocols tests recordings pyproject.toml | xargs -0 tar cf - 2>/dev/null) | tar xf - -C "$w"
  # the mutmut configuration of this module (pyproject.toml's copy has no [tool.mutmut]: setup.cfg is read)
  {
    echo "[mutmut]"
    echo "source_paths="; for d in hil services protocols; do echo "    $d"; done
    echo "only_mutate=$m"
    echo "pytest_add_cli_args="; for a in -q -p no:cacheprovider --timeout=${MUTATION_TEST_TIMEOUT_S:-120} --timeout-method=thread; do echo "    $a"; done
    [ -z "${SELECT[$m]:-}" ] || { echo "    -k"; echo "    ${SELECT[$m]}"; }
    echo "pytest_add_cli_args_test_selection="; for t in ${TESTS[$m]}; do echo "    $t"; done
    echo "max_children=${MUTMUT_MAX_CHILDREN:-2}"
    echo "also_copy="; echo "    recordings"
  } > "$w/setup.cfg"
  echo "== $m: tests ${TESTS[$m]} (in $w)"
  (cd "$w" && "$py" -m mutmut run > run.log 2>&1 || true
   "$py" -m mutmut results --all true > results.txt 2>&1 || true
   "$py" -c "$SUMMARY" "$m"
   grep "__mutmut_" results.txt | grep -v -e ": killed" -e ": not checked" | sed 's/^/   /' || true
   grep -q ": not checked" results.txt && echo "   (mutants not checked: the run stopped early; see $w/run.log)" || true)
done
