#!/usr/bin/env bash
# Run the test suite N times the way CI runs it and print a per-test failure table.
#
#   tests/stress.sh N [pytest args...]        e.g. tests/stress.sh 10
#                                                  STRESS_HOGS=2 tests/stress.sh 3
#                                                  tests/stress.sh 20 tests/test_precomp_bus.py
#
# Environment:
#   STRESS_HOGS=K      start K `yes > /dev/null` CPU hogs for the whole stress run (default 0);
#                      they are always stopped on exit, error or Ctrl-C
#   STRESS_WORKERS=W   pytest-xdist workers (default 2, as CI: `pytest -n 2`)
#   STRESS_OUT=DIR     where the runs are kept (default runs/stress; cleared at start)
#
# Each run i keeps, in DIR/<i>/: junit.xml (with every test's captured output), pytest.txt (the
# console output), failures/<test>.txt (message, traceback and captured output of each failed
# test) and tmp/ (the tmp_path of the failed tests only: the `up` service logs in *.logs/, the
# mcap files). The table at the end: test id, failures/N, first failure message; and the wall
# time and result of each run. Exit status 0 only if every run passed.
set -uo pipefail
cd "$(dirname "$0")/.."

if [[ $# -lt 1 || ! "$1" =~ ^[0-9]+$ || "$1" -lt 1 ]]; then
    sed -n '2,20p' "$0" | sed 's/^# \{0,1\}//' >&2
    exit 2
fi
N=$1
shift
HOGS=${STRESS_HOGS:-0}
WORKERS=${STRESS_WORKERS:-2}
OUT=${STRESS_OUT:-runs/stress}
PY=.venv/bin/python
[[ -x $PY ]] || { echo "stress: no $PY; run ./lab setup first" >&2; exit 2; }

hog_pids=()
stop_hogs() {
    local p
    for p in "${hog_pids[@]}"; do
        kill "$p" 2>/dev/null
    done
    for p in "${hog_pids[@]}"; do
        wait "$p" 2>/dev/null
    done
    hog_pids=()
}
trap stop_hogs EXIT
trap 'echo "stress: interrupted" >&2; exit 130' INT TERM

rm -rf "$OUT"
mkdir -p "$OUT"
for ((h = 0; h < HOGS; h++)); do
    yes > /dev/null &
    hog_pids+=($!)
done
((HOGS > 0)) && echo "stress: $HOGS CPU hogs running (pids ${hog_pids[*]})" >&2

fails=0
for ((i = 1; i <= N; i++)); do
    d=$OUT/$i
    mkdir -p "$d"
    t0=$(date +%s.%N)
    "$PY" -m pytest -n "$WORKERS" -q -p no:cacheprovider \
        --junitxml="$d/junit.xml" -o junit_logging=all -o junit_log_passing_tests=false \
        --basetemp="$d/tmp" -o tmp_path_retention_policy=failed \
        "$@" > "$d/pytest.txt" 2>&1
    rc=$?
    t1=$(date +%s.%N)
    wall=$(awk -v a="$t0" -v b="$t1" 'BEGIN { printf "%.2f", b - a }')
    echo "$rc $wall" > "$d/result"
    ((rc != 0)) && fails=$((fails + 1))
    printf 'stress: run %d/%d: exit %d, %.1f s, %s\n' "$i" "$N" "$rc" "$wall" \
        "$(tail -n 1 "$d/pytest.txt")" >&2
    "$PY" tests/stress_report.py collect "$d"
done

stop_hogs
echo
echo "stress: $N runs, $WORKERS workers, $HOGS hogs, pytest args: ${*:-(none)}"
"$PY" tests/stress_report.py table "$OUT" "$N"
((fails == 0))
