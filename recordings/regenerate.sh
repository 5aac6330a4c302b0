#!/bin/sh
# Regenerate every golden recording (see README.md here).  The data are
# deterministic (scenario + seed); only the receipt times (MCAP log_time) and
# the wall-clock metadata differ from one regeneration to the next.
set -e
cd "$(dirname "$0")/.."
QHIL="${QHIL:-.venv/bin/qhil}"
OUT="${OUT:-out/golden}"
"$QHIL" run --duration 120 --seed 1 --out "$OUT/nominal" --overwrite --record recordings/nominal.mcap
"$QHIL" run --duration 60 --seed 1 --imu-drop-every 97 --imu-corrupt-every 89 \
    --out "$OUT/imu-faults" --overwrite --record recordings/imu-faults.mcap
"$QHIL" run --scenario recordings/scenarios/turn-out-of-range.toml --seed 3 \
    --out "$OUT/turn-out-of-range" --overwrite --record recordings/turn-out-of-range.mcap
"$QHIL" run --scenario recordings/scenarios/calibration.toml --seed 11 --framing classic \
    --out "$OUT/calibration" --overwrite --record recordings/calibration.mcap
"$QHIL" run --scenario recordings/scenarios/estimator.toml --seed 5 \
    --out "$OUT/estimator" --overwrite --record recordings/estimator.mcap
for f in recordings/*.mcap; do "$QHIL" replay "$f" --check; done
