#!/usr/bin/env bash
# Run `make test` RUNS times in a fresh clone of this repository's HEAD, optionally while a
# background load keeps every core busy, and print each run's result and duration.
#
#   tests/stress.sh [--load] [RUNS]       (make stress LOAD=1 RUNS=5)
#
# The clone installs its own venv on the first run (as CI does), so a missing install step fails
# here too.  Exit status: 0 when every run passed.
set -uo pipefail
load=0
if [ "${1:-}" = "--load" ]; then load=1; shift; fi
runs=${1:-5}
case "$runs" in ''|*[!0-9]*) echo "stress.sh: RUNS must be a whole number, got '$runs'" >&2; exit 2;; esac

top=$(git -C "$(dirname "$0")" rev-parse --show-toplevel)
clone=$(mktemp -d -t autoblend-stress-XXXXXX)
git clone --quiet "$top" "$clone"
hogs=()
cleanup() { [ ${#hogs[@]} -eq 0 ] || kill "${hogs[@]}" 2>/dev/null; }
trap cleanup EXIT
if [ "$load" = 1 ]; then
    # One busy loop per core at normal priority: the tests share the machine with it.
    for _ in $(seq "$(nproc)"); do (while :; do :; done) & hogs+=($!); done
fi

failed=0
for k in $(seq "$runs"); do
    log="$clone/stress-run-$k.log"
    start=$(date +%s)
    (cd "$clone" && make test) >"$log" 2>&1
    rc=$?
    summary=$(grep -E '^=+ .*(passed|failed|error).* =+$' "$log" | tail -n 1)
    printf 'run %d/%d load=%d rc=%d %ds %s\n' "$k" "$runs" "$load" "$rc" "$(( $(date +%s) - start ))" "$summary"
    [ "$rc" -eq 0 ] || { failed=$((failed + 1)); echo "  log: $log"; }
done
echo "stress: $((runs - failed)) of $runs runs passed (clone: $clone)"
[ "$failed" -eq 0 ]
