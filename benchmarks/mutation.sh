#!/bin/bash
# Mutation testing (mutmut 3) of the modules that decide what the navigator believes.
#
#   benchmarks/mutation.sh [MODULE ...]      default: every module below; prints the score of each
#   MUTMUT_MAX_CHILDREN=2 (default) parallel mutants; MUTATION_OUT=DIR keeps each module's run there;
#   MUTATION_TEST_TIMEOUT_S=600 (default): a test still running after it fails (pytest-timeout), so a
#   mutant that makes a test wait forever is killed, not left hanging (mutmut limits only CPU time;
#   the thread method, because a test blocked in a lock never sees the signal method's SIGALRM).  Not
#   less: mutmut's stats run traces every call of the module, and the live-against-replay test took
#   over 120 s so traced on a loaded machine; the timeout ends the whole run then, as a failure
#
#   MUTATION_DEBUG=1: mutmut's debug mode (every pytest run's output in the logs)
#   MUTATION_ONLY="PATTERN ...": only the mutants whose names match (fnmatch, as mutmut's own filter), for
#   instance the functions a change touched: 'hil.navigator.xǁNavigatorǁadvance__mutmut_*'.  mutmut numbers
#   mutants per function, so the verdicts of the functions left out keep their numbers from a full run
#   MUTATION_AGAIN=1 (with the MUTATION_OUT of an earlier run): only the second pass again, on the
#   mutants the kept first pass left alive, with the tree as it is now (after new tests were written)
#
# Each module is mutated in its own scratch copy of the tracked tree (nothing here is touched),
# against the test files that guard it (the table below), in two passes: every mutant against those
# files less the slow end-to-end tests in QUICK, then the mutants that pass left alive (survived,
# no test, anything but killed) again against the whole of those files.  A mutant the smaller set
# kills is killed by the larger one, so the verdicts are those of one full run, at a fraction of
# its time.  MUTATION_ONE_PASS=1 runs the full set once instead.  Needs the `mutation` extra:
#   .venv/bin/pip install -e '.[test,mutation]'
# Not part of .ci/run: it runs the module's tests once per mutant (minutes per module).
# hil/kernel.py is numba-compiled (@njit): mutmut does not mutate a function with a decorator other than
# staticmethod or classmethod (its trampolines could not enter a compiled one either).  So its scratch copy
# has the decorators taken out (PLAIN below): mutmut mutates it, and its tests run it as Python, calling
# the still-compiled hil.strapdown and hil.estimator.  Its arithmetic is the same as compiled (float64,
# and int64 time tags far from overflow: the tests pass on the plain copy), so a mutant the plain copy's
# tests kill is a bug the compiled kernel would show too; one numba would refuse to compile (a kill in
# earnest) can only survive here, so the score errs low.  As Python a survivor costs about 40 s of its
# table's tests on one core, so the table leaves out the fault matrix and the strapdown drift flights
# (another 40 s), which reach the kernel only through rules its own tests drive; one pass then.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
py=${PYTHON:-$root/.venv/bin/python}
declare -A TESTS=(
  [services/navigator/input_gate.py]="tests/test_input_gate.py tests/test_input_gate_rules.py tests/test_reorder_buffer.py tests/test_can_auth.py tests/test_faults.py"
  [services/navigator/imu_reorder.py]="tests/test_reorder_buffer.py tests/test_input_gate.py"
  [services/navigator/gate_io.py]="tests/test_gate_io.py tests/test_input_gate.py tests/test_input_gate_rules.py tests/test_protocols_imu_can.py tests/test_can_auth.py"
  [protocols/imu_can.py]="tests/test_protocols_imu_can.py tests/test_protocols_dbc.py"
  [protocols/imu_can_classic.py]="tests/test_protocols_imu_can.py tests/test_protocols_dbc.py tests/test_can_auth.py"
  [hil/navigator.py]="tests/test_navigator.py tests/test_navigator_setup.py tests/test_kernel_rules.py tests/test_kernel_windows.py tests/test_calibration.py tests/test_estimator.py tests/test_layers.py"
  [hil/kernel.py]="tests/test_kernel_rules.py tests/test_kernel_windows.py tests/test_navigator.py tests/test_navigator_setup.py tests/test_calibration.py tests/test_estimator.py tests/test_error_budget.py tests/test_cold_atom.py"
)
# modules whose scratch copy is mutated and tested as plain Python: their numba decorators taken out
declare -A PLAIN=([hil/kernel.py]=1)
# the one line a decorator takes in them (checked: a module with a decorator this leaves is refused)
plain() { sed -E 's/^@njit(\(.*\))?$//' "$1"; }
# Tests of those files left out of a module's run (pytest -k): end-to-end runs that take tens of seconds a
# mutant and reach the module only through paths the unit tests there already drive
FAST="not embedded and not keyed_run and not live_navigator and not bad_key and not hostile and not alarm_shows"
FAST="$FAST and not keyed_recording and not qhil_replay"
declare -A SELECT=(
  [services/navigator/input_gate.py]="$FAST"
  [services/navigator/gate_io.py]="$FAST"
  [protocols/imu_can_classic.py]="$FAST"
)
# The first pass leaves these out too: the live service against replay with every fault (15 s a mutant),
# which reaches every rule of the gate; the mutants the unit tests leave alive meet it in the second pass
QUICK="not live_service_and_replay"
# a module's own first-pass selection instead of QUICK ("" for its whole table: one pass then)
declare -A QUICK_OF=([hil/kernel.py]="")
mods=("$@")
[ ${#mods[@]} -gt 0 ] || mods=(services/navigator/input_gate.py services/navigator/imu_reorder.py services/navigator/gate_io.py
                               protocols/imu_can.py protocols/imu_can_classic.py hil/navigator.py hil/kernel.py)
# results.txt of the first pass (argv[2]) and of the second (argv[3], only its mutants count): the score,
# then every mutant not killed, with its verdict
SUMMARY='
import re, sys, collections, os
def verdicts(path):
    v = {}
    for line in open(path):
        m = re.match(r"\s*(\S+__mutmut_\d+): (.+)", line)
        if m:
            v[m.group(1)] = m.group(2).strip()
    return v
v = verdicts(sys.argv[2])
again = sys.argv[4].split() if len(sys.argv) > 4 else []
if again:
    second = verdicts(sys.argv[3])
    v.update({k: second.get(k, "not checked") for k in again})
c = collections.Counter(v.values())
n = sum(c.values())
k = c.get("killed", 0) + c.get("timeout", 0)
print(f"{sys.argv[1]}: {k}/{n} killed ({100.0 * k / max(n, 1):.1f} %); " + ", ".join(f"{x} {s}" for s, x in sorted(c.items()))
      + (f" ({len(again)} mutants of the first pass run again against every test)" if again else ""))
for name, s in sorted(v.items()):
    if s not in ("killed", "timeout"):
        print(f"   {name}: {s}")
'
# the names of the mutants a results.txt leaves alive (not killed, not timed out)
ALIVE='
import re, sys
for line in open(sys.argv[1]):
    m = re.match(r"\s*(\S+__mutmut_\d+): (.+)", line)
    if m and m.group(2).strip() not in ("killed", "timeout"):
        print(m.group(1))
'
out=${MUTATION_OUT:-$(mktemp -d /tmp/qhil-mutation.XXXXXX)}
for m in "${mods[@]}"; do
  [ -n "${TESTS[$m]:-}" ] || { echo "mutation.sh: no test table entry for $m (known: ${!TESTS[*]})" >&2; exit 2; }
  w=$out/$(echo "$m" | tr / _)
  if [ -n "${MUTATION_AGAIN:-}" ]; then
    [ -f "$w/results.txt" ] || { echo "mutation.sh: MUTATION_AGAIN: no first pass of $m in $w (set MUTATION_OUT)" >&2; exit 2; }
    # the first pass's verdicts name mutants by their number in the module as it was then
    if [ -n "${PLAIN[$m]:-}" ]; then now=$(plain "$root/$m"); else now=$(cat "$root/$m"); fi
    [ "$now" == "$(cat "$w/$m")" ] || { echo "mutation.sh: MUTATION_AGAIN: $m changed since its first pass in $w: run it whole" >&2; exit 2; }
    rm -rf "$w/mutants"  # mutmut would keep its old copy of the tests there
  else
    rm -rf "$w" && mkdir -p "$w"
  fi
  (cd "$root" && git ls-files -z hil services protocols tests recordings pyproject.toml | xargs -0 tar cf - 2>/dev/null) | tar xf - -C "$w"
  if [ -n "${PLAIN[$m]:-}" ]; then
    plain "$root/$m" > "$w/$m"
    ! grep -nE '^\s*@' "$w/$m" || { echo "mutation.sh: $m keeps a decorator mutmut would skip (above)" >&2; exit 2; }
  fi
  # the mutmut configuration of this module (pyproject.toml's copy has no [tool.mutmut]: setup.cfg is read);
  # $1: the -k expression of the run ("" for none)
  config() {
    echo "[mutmut]"
    echo "source_paths="; for d in hil services protocols; do echo "    $d"; done
    echo "only_mutate=$m"
    echo "pytest_add_cli_args="; for a in -q -p no:cacheprovider --timeout=${MUTATION_TEST_TIMEOUT_S:-600} --timeout-method=thread; do echo "    $a"; done
    [ -z "$1" ] || { echo "    -k"; echo "    $1"; }
    echo "pytest_add_cli_args_test_selection="; for t in ${TESTS[$m]}; do echo "    $t"; done
    echo "max_children=${MUTMUT_MAX_CHILDREN:-2}"
    # each mutant's tests in a process forked from a server that has only imported them: with mutmut's
    # default (forked from the process that ran the stats), a test that opens a Zenoh session hangs in
    # the fork (its runtime's threads are not copied) and the mutant is counted as timed out, a kill
    echo "process_isolation=forkserver"
    echo "also_copy="; echo "    recordings"
    [ -z "${MUTATION_DEBUG:-}" ] || echo "debug=true"  # mutmut's own output, and the tests', in run*.log
  }
  full=${SELECT[$m]:-}
  if [ -n "${MUTATION_ONE_PASS:-}" ]; then quick=$full
  elif [ -n "${QUICK_OF[$m]+set}" ]; then quick=${QUICK_OF[$m]}; [ -z "$quick" ] || quick="$quick${full:+ and $full}"
  else quick="$QUICK${full:+ and $full}"; fi
  one_pass=""; [ "$quick" != "$full" ] || [ -n "${MUTATION_AGAIN:-}" ] || one_pass=1
  config "$quick" > "$w/setup.cfg"
  echo "== $m: tests ${TESTS[$m]} (in $w)"
  (cd "$w" && if [ -z "${MUTATION_AGAIN:-}" ]; then
     "$py" -m mutmut run ${MUTATION_ONLY:-} > run.log 2>&1 || true
     "$py" -m mutmut results --all true > results.txt 2>&1 || true
     if [ -n "${MUTATION_ONLY:-}" ]; then  # the verdicts of the mutants asked for alone
       "$py" -c 'import fnmatch, re, sys
pats = sys.argv[2].split()
lines = [l for l in open(sys.argv[1]) if (m := re.match(r"\s*(\S+__mutmut_\d+):", l))
         and any(fnmatch.fnmatch(m.group(1), p) for p in pats)]
open(sys.argv[1], "w").writelines(lines)' results.txt "$MUTATION_ONLY"
     fi
   fi
   if grep -q ": not checked" results.txt; then  # the run stopped (a test failed without a mutant?)
     echo "$m: the first pass stopped before it checked every mutant; see $w/run.log:" >&2
     tail -c 2000 run.log >&2; exit 0
   fi
   again=""
   if [ -z "${MUTATION_ONE_PASS:-}${one_pass:-}" ]; then
     again=$("$py" -c "$ALIVE" results.txt | tr '\n' ' ')
     if [ -n "$again" ]; then
       # a changed test selection makes mutmut forget every verdict: the first pass's are kept in results.txt
       config "$full" > setup.cfg
       "$py" -m mutmut run $again > run-again.log 2>&1 || true
       "$py" -m mutmut results --all true > results-again.txt 2>&1 || true
     fi
   fi
   "$py" -c "$SUMMARY" "$m" results.txt results-again.txt "$again")
done
