#!/usr/bin/env bash
# A cpu-long run stopped with SIGINT, resumed, killed with SIGKILL, resumed for a piece
# (--stop-after-hours), then its metrics.csv checked for one continuous curve.
#   bash scripts/interrupt_resume.sh [OUT]      (T1, T2: seconds before each signal; H3: hours)
set -u
cd "$(dirname "$0")/.."
PY=${PYTHON:-python}
OUT=${1:-runs/long_demo}
rm -rf "$OUT"
$PY -m semloco.rl.train --preset cpu-long --out "$OUT" --no-progress & pid=$!
sleep "${T1:-90}"; kill -INT $pid; wait $pid; echo "run 1 (SIGINT) exit $?"
$PY -m semloco.rl.train --resume "$OUT/latest.pt" --no-progress & pid=$!
sleep "${T2:-90}"; kill -KILL $pid; wait $pid; echo "run 2 (SIGKILL) exit $?"
echo "rows written before the second resume: $(($(wc -l < "$OUT/metrics.csv") - 1))"
$PY -m semloco.rl.train --resume "$OUT/latest.pt" --no-progress --stop-after-hours "${H3:-0.02}"
echo "run 3 exit $?"
$PY - "$OUT/metrics.csv" <<'P'
import csv, sys
rows = list(csv.DictReader(open(sys.argv[1])))
it = [int(r["iteration"]) for r in rows]
st = [int(r["env_steps_total"]) for r in rows]
ok = it == list(range(1, len(it) + 1)) and all(b > a for a, b in zip(st, st[1:]))
print(f"{len(rows)} rows, iterations 1..{it[-1]}, env steps to {st[-1]}: {'continuous' if ok else 'NOT continuous'}")
sys.exit(0 if ok else 1)
P
