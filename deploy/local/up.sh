#!/usr/bin/env bash
# Start skillbus on this machine: a router, the demo recorder, N workers and a learner
# that imitates the demonstrations the recorder holds for the task's skill.
#
#   deploy/local/up.sh [TASK] [learn options...]
#   deploy/local/up.sh tasks/paper_5_1.toml --algorithm pi2 --seed 3
#
# Environment:
#   SKILLBUS_ENDPOINT   router endpoint (default tcp/127.0.0.1:7447)
#   SKILLBUS_WORKERS    worker processes (default: one per core)
#   SKILLBUS_RUN        run folder (default runs/<task>_<time>)
#   SKILLBUS_DB         demonstration database (default data/demos.sqlite)
#   SKILLBUS_SIMULATE_DEMOS=1   first store the task's simulated demonstrations in a
#                       fresh database inside the run folder (what `make demo` does)
#   SKILLBUS_ALGORITHMS  several learners one after the other, e.g. "conditioning ilc"
#                       (what `make demo` does): each writes <run>/<algorithm>, and a
#                       summary of all of them ends the output
#   SKILLBUS_ROBUST     with SKILLBUS_ALGORITHMS: a task with an [uncertainty] table (e.g.
#                       tasks/paper_5_1_robust.toml), learned with ILC over its ensemble as
#                       <run>/ilc-robust; then every run's skill is rolled out on held-out arms
#                       of that table (skillbus transfer) and the summary shows their worst error
#   SKILLBUS_TRANSFER_ARMS  held-out arms drawn for that (default 20, besides the corners)
#
# The services' logs go into the run folder (router.log, recorder.log, workers.log); the learner's
# progress shows here. The router and the recorder are waited for through their ready files
# (--ready-file, in .skillbus/), which they write once they serve. Ctrl-C, the learner
# finishing, or deploy/local/down.sh (from another shell) stops everything started here: no
# process is left behind.
set -euo pipefail
cd "$(dirname "$0")/../.."
root=$(pwd)
skillbus=${SKILLBUS:-$root/.venv/bin/skillbus}
[ -x "$skillbus" ] || skillbus=$(command -v skillbus) || { echo "up.sh: no skillbus command; run 'make install' first" >&2; exit 1; }

task=${1:-tasks/paper_5_1.toml}
[ $# -gt 0 ] && shift
endpoint=${SKILLBUS_ENDPOINT:-tcp/127.0.0.1:7447}
workers=${SKILLBUS_WORKERS:-$(nproc)}
name=$(basename "$task" .toml)
run=${SKILLBUS_RUN:-runs/${name}_$(date -u +%Y%m%d-%H%M%S)}
state=$root/.skillbus
mkdir -p "$run" "$state"
pids=$state/local.pids
: > "$pids"
router_ready=$state/router.ready
recorder_ready=$state/recorder.ready
rm -f "$router_ready" "$recorder_ready"

stop() {
  trap - EXIT INT TERM
  "$root/deploy/local/down.sh" >/dev/null 2>&1 || true
}
trap stop EXIT INT TERM

# Each service in its own process group, so that down.sh stops it with its children.
setsid "$skillbus" router --listen "$endpoint" --ready-file "$router_ready" > "$run/router.log" 2>&1 &
echo $! >> "$pids"
for _ in $(seq 100); do
  [ -f "$router_ready" ] && break
  if ! kill -0 "$(head -1 "$pids")" 2>/dev/null; then
    echo "up.sh: the router did not start (is $endpoint in use?):" >&2; cat "$run/router.log" >&2; exit 1
  fi
  sleep 0.1
done
echo "router on $endpoint (log $run/router.log)"

db=${SKILLBUS_DB:-data/demos.sqlite}
[ "${SKILLBUS_SIMULATE_DEMOS:-0}" = 1 ] && db=$run/demos.sqlite
setsid "$skillbus" recorder --db "$db" --connect "$endpoint" --ready-file "$recorder_ready" \
  > "$run/recorder.log" 2>&1 &
echo $! >> "$pids"
for _ in $(seq 100); do
  [ -f "$recorder_ready" ] && break
  sleep 0.1
done
echo "recorder on $db (log $run/recorder.log)"
if [ "${SKILLBUS_SIMULATE_DEMOS:-0}" = 1 ]; then
  "$skillbus" demos simulate --task "$task" --connect "$endpoint"
fi

setsid "$skillbus" worker -n "$workers" --connect "$endpoint" > "$run/workers.log" 2>&1 &
echo $! >> "$pids"
echo "$workers worker process(es) (log $run/workers.log)"

if [ -z "${SKILLBUS_ALGORITHMS:-}" ]; then
  echo "learner: $task -> $run"
  "$skillbus" learn "$task" --distributed --demos recorder --connect "$endpoint" --out "$run" "$@"
else
  outs=()
  for algorithm in $SKILLBUS_ALGORITHMS; do
    echo "learner: $task --algorithm $algorithm -> $run/$algorithm"
    "$skillbus" learn "$task" --distributed --demos recorder --connect "$endpoint" --out "$run/$algorithm" \
      --algorithm "$algorithm" "$@"
    outs+=("$run/$algorithm")
  done
  if [ -n "${SKILLBUS_ROBUST:-}" ]; then
    echo "learner: $SKILLBUS_ROBUST --algorithm ilc (over its ensemble of arms) -> $run/ilc-robust"
    "$skillbus" learn "$SKILLBUS_ROBUST" --distributed --demos recorder --connect "$endpoint" \
      --out "$run/ilc-robust" --algorithm ilc "$@"
    outs+=("$run/ilc-robust")
    for out in "${outs[@]}"; do
      echo "transfer: $out on ${SKILLBUS_TRANSFER_ARMS:-20} held-out arms and the corners of $SKILLBUS_ROBUST"
      "$skillbus" transfer "$out" --arms-from "$SKILLBUS_ROBUST" --arms "${SKILLBUS_TRANSFER_ARMS:-20}" > /dev/null
    done
  fi
  echo
  "$skillbus" summary "${outs[@]}"
  echo "runs in $run (open one with: $skillbus view $run/<algorithm>)"
fi
