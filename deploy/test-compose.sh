#!/usr/bin/env bash
# The whole container path, end to end, the documented way (docs/deploy.md), through
# deploy/compose.sh with whichever compose is here (v2 `docker compose` or v1
# docker-compose): build both images; start two workers before their router (they wait
# for it), then the router; a short distributed run with `run --rm learner`; the same run
# in one process; the learned weights compared bit for bit; the same distributed run
# again with one worker killed (`docker kill`) mid-run, which must finish with the same
# weights; then roles and TLS (compose.secure.yaml, fresh secrets) and the recorder;
# `down` at the end, also on failure. As root it takes the root user's path of
# deploy/compose.sh (services as uid 1000, folders and secrets handed to it).
#
#   deploy/test-compose.sh
#
# Environment (all optional):
#   SKILLBUS_TEST_TASK       task (default tasks/paper_5_1.toml)
#   SKILLBUS_TEST_UPDATES    updates of each run (default 3; the kill comes after update 1)
#   SKILLBUS_TEST_SECURE     0: skip the roles + TLS part (default 1)
#   SKILLBUS_TEST_KILL       0: skip the killed-worker part (default 1)
#   SKILLBUS_TEST_PORT       host port of the router (default 17447, beside a local 7447)
#   SKILLBUS_NO_BUILD=1      use the images as they are
#   SKILLBUS_BASE_IMAGE, SKILLBUS_EXTRA_CA, SKILLBUS_BUILD_NETWORK, COMPOSE: as for
#                            deploy/compose.sh (the base image defaults to
#                            skillbus-base:bookworm when only that one is here)
# Writes runs/test-compose-<time>/ (the runs, logs, the secrets of the TLS part).
set -euo pipefail
cd "$(dirname "$0")/.."
root=$(pwd)

task=${SKILLBUS_TEST_TASK:-tasks/paper_5_1.toml}
updates=${SKILLBUS_TEST_UPDATES:-3}
docker info >/dev/null 2>&1 || { echo "test-compose.sh: no Docker daemon (docker info fails)" >&2; exit 1; }

stamp=$(date -u +%Y%m%d-%H%M%S)
out=$root/runs/test-compose-$stamp
project=skillbus-test-$stamp
mkdir -p "$out/runs" "$out/data"
export SKILLBUS_RUNS=$out/runs SKILLBUS_DATA=$out/data
export SKILLBUS_PORT=${SKILLBUS_TEST_PORT:-17447} SKILLBUS_TASK=$task
export COMPOSE_PROJECT_NAME=$project
unset COMPOSE_PROFILES SKILLBUS_SECRETS SKILLBUS_LEARN_ARGS
log=$out/test-compose.log
: > "$log"

say() { echo "test-compose: $*" | tee -a "$log"; }
now() { date +%s.%N; }
since() { awk -v a="$1" -v b="$(now)" 'BEGIN { printf "%.1f", b - a }'; }
# deploy/compose.sh, its output in the log; its own lines (what it chose, did, counted) shown.
c() {
  local rc=0 tmp
  tmp=$(mktemp "$out/compose.XXXXXX")
  deploy/compose.sh "$@" > "$tmp" 2>&1 || rc=$?
  cat "$tmp" >> "$log"
  grep '^compose.sh: ' "$tmp" | grep -v '^compose.sh: using ' | sed 's/^/  /' | tee -a "$log" || true
  rm -f "$tmp"
  return $rc
}
down() {
  trap - EXIT
  deploy/compose.sh --secure down --remove-orphans -t 5 >> "$log" 2>&1 || true
}
trap down EXIT

which=$(deploy/compose.sh config -q 2>&1 >/dev/null) || { echo "$which" >&2; exit 1; }
say "compose: ${which#compose.sh: using }"
[ "$(id -u)" = 0 ] && say "running as root: the services run as ${SKILLBUS_UID:-1000}"

# ---- images
if [ "${SKILLBUS_NO_BUILD:-0}" != 1 ]; then
  t=$(now)
  c build || { say "FAIL: deploy/compose.sh build (see $log)"; exit 1; }
  say "built both images in $(since "$t") s"
fi
for image in skillbus-worker:latest skillbus:latest; do
  say "$image: $(docker image inspect -f '{{.Size}}' $image | awk '{printf "%.0f MB", $1/1e6}')"
done
untagged=$( (docker images -q --filter dangling=true --filter label=skillbus.build-stage; docker images -q --filter dangling=true --filter label=skillbus.image) | wc -l | xargs)
say "untagged build images left: $untagged"
[ "$untagged" = 0 ] || { say "FAIL: the build left an untagged image"; exit 1; }
# A build CA: in no final image, neither trusted nor in the history.
if [ -n "${SKILLBUS_EXTRA_CA:-}" ]; then
  ca=$SKILLBUS_EXTRA_CA; [ -f "$ca" ] && ca=$(cat "$ca")
  probe=$(printf '%s\n' "$ca" | sed -n '2p')   # the first base64 line of its first certificate
  for image in skillbus-worker:latest skillbus:latest; do
    found=$(docker run --rm --entrypoint sh "$image" -c \
      'grep -rlsF --include=*.pem --include=*.crt -e "$1" /etc /opt /usr/lib/ssl /usr/share/ca-certificates /usr/local/share' - "$probe" | wc -l || true)
    inhistory=$(docker history --no-trunc "$image" | grep -c -- "-----BEGIN CERTIFICATE" || true)
    say "$image: the build CA in $found trusted bundles, in $inhistory history entries"
    [ "$found" = 0 ] && [ "$inhistory" = 0 ] || { say "FAIL: the build CA is in $image"; exit 1; }
  done
fi

# The project's containers of a service, running or not.
containers() {
  docker ps -aq --filter "label=com.docker.compose.project=$project" --filter "label=com.docker.compose.service=$1"
}
restarts() { containers worker | xargs -r docker inspect -f '{{.RestartCount}}' | awk '{ n += $1 } END { print n + 0 }'; }
running() { docker ps -q --filter "label=com.docker.compose.project=$project" | wc -l | xargs; }

# The learned weights of two runs, equal bit for bit (in the image: no numpy needed here).
same_weights() {
  c run --rm --no-deps -T --entrypoint python learner -c '
import sys, numpy as np
a, b = (np.load(f"runs/{name}/result.npz")["weights"] for name in sys.argv[1:3])
same = a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
print(f"weights of {sys.argv[1]} and {sys.argv[2]}, {a.shape} {a.dtype}: " + ("bit-identical" if same else f"DIFFER, max |a-b| = {np.max(np.abs(a - b))}"))
sys.exit(0 if same else 1)' "$1" "$2" || return 1
  grep "^weights of $1 and $2" "$log" | tail -1 | sed 's/^/test-compose: /'
}

# run.json's bus section: workers that took part, roll-outs, re-dispatched.
bus_of() {
  c run --rm --no-deps -T --entrypoint python learner -c \
    'import json, sys; bus = json.load(open(f"runs/{sys.argv[1]}/run.json"))["bus"]; print("bus:", len(bus["workers"]), bus["rollouts"], bus["redispatched"], bus["workers_alive"])' "$1" > /dev/null
  grep '^bus: ' "$log" | tail -1 | cut -d' ' -f2-
}

# Two workers before their router, then the router (and the recorder, secure part).
start() {  # compose.sh options...
  c "$@" up -d --no-build --no-deps --scale worker=2 worker
  sleep 5
  local early
  early=$(containers worker | xargs docker inspect -f '{{.State.Status}}/{{.RestartCount}}' | sort | uniq -c | xargs)
  say "2 workers started before the router, 5 s later: $early (status/restarts)"
  local services=(router worker)
  [ "${COMPOSE_PROFILES:-}" = recorder ] && services+=(recorder)
  c "$@" up -d --no-build --scale worker=2 "${services[@]}"
}

# One run, the documented way: `run --rm learner`; then down, with each worker's roll-outs.
run_distributed() {  # name, compose.sh options...
  local name=$1; shift
  local t rc=0
  t=$(now)
  start "$@"
  SKILLBUS_LEARN_ARGS="--seed 0 --updates $updates --out runs/$name" c "$@" run --rm -T learner || rc=$?
  say "$name: run --rm learner returned $rc after $(since "$t") s (worker restarts: $(restarts))"
  [ "$rc" = 0 ] || { say "FAIL: the learner's exit code is $rc (see $log)"; exit 1; }
  [ -f "$out/runs/$name/result.npz" ] || { say "FAIL: no runs/$name/result.npz"; exit 1; }
  local bus
  bus=$(bus_of "$name")
  say "$name: run.json: ${bus%% *} workers took part, $(echo "$bus" | cut -d' ' -f2) roll-outs"
  [ "${bus%% *}" = 2 ] || { say "FAIL: the roll-outs did not run on the 2 workers"; exit 1; }
  [ "$(restarts)" = 0 ] || { say "FAIL: workers restarted"; exit 1; }
}

stop_all() {  # compose.sh options...
  c "$@" down --remove-orphans -t 5
  [ "$(running)" = 0 ] || { say "FAIL: $(running) containers still running after down"; exit 1; }
}

# ---- plain TCP on 127.0.0.1
run_distributed distributed
# Published on the loopback only.
bind=$(containers router | xargs docker inspect -f '{{range $p, $b := .HostConfig.PortBindings}}{{range $b}}{{.HostIp}}:{{.HostPort}}{{end}}{{end}}')
say "router published on $bind"
case "$bind" in 127.0.0.1:*) ;; *) say "FAIL: the plain router is published beyond 127.0.0.1"; exit 1 ;; esac
caps=$(containers worker | head -1 | xargs docker inspect -f '{{.HostConfig.CapDrop}} {{.HostConfig.SecurityOpt}} {{.Config.User}}')
say "worker container: cap_drop, security_opt, user: $caps"
stop_all
t=$(now)
c run --rm --no-deps -T learner learn "$task" --seed 0 --updates "$updates" --no-progress \
  --out runs/inprocess || { say "FAIL: the in-process run (see $log)"; exit 1; }
say "in-process run in $(since "$t") s"
same_weights distributed inprocess || { say "FAIL: distributed and in-process weights differ"; exit 1; }

# ---- a worker killed mid-run: the run goes on with the other one
if [ "${SKILLBUS_TEST_KILL:-1}" = 1 ]; then
  t=$(now)
  c up -d --no-build --scale worker=2 router worker
  SKILLBUS_LEARN_ARGS="--seed 0 --updates $updates --out runs/killed" c run --rm -T learner &
  learner=$!
  # The fact to wait for: update 1 in the curve (header, row 0 = imitation, row 1).
  curve=$out/runs/killed/curve.csv
  for _ in $(seq 600); do
    [ -f "$curve" ] && [ "$(wc -l < "$curve")" -ge 3 ] && break
    kill -0 "$learner" 2>/dev/null || break
    sleep 0.2
  done
  [ -f "$curve" ] && [ "$(wc -l < "$curve")" -ge 3 ] || { say "FAIL: no update 1 in runs/killed/curve.csv"; exit 1; }
  victim=$(containers worker | head -1)
  docker kill "$victim" > /dev/null
  say "killed: docker kill $(docker inspect -f '{{.Name}}' "$victim" | sed 's|^/||') after update 1 of $updates"
  rc=0; wait "$learner" || rc=$?
  say "killed: run --rm learner returned $rc after $(since "$t") s"
  [ "$rc" = 0 ] || { say "FAIL: the run did not survive a killed worker (exit $rc, see $log)"; exit 1; }
  bus=$(bus_of killed)
  read -r took rollouts redispatched alive <<< "$bus"
  say "killed: run.json: $took workers took part, $alive alive at the end, $rollouts roll-outs, $redispatched re-dispatched"
  state=$(docker inspect -f '{{.State.Status}} {{.State.ExitCode}} restarts {{.RestartCount}}' "$victim")
  say "killed: the killed worker stays down ($state: docker kill is a manual stop for the restart policy)"
  [ "$alive" = 1 ] || { say "FAIL: expected 1 worker alive at the end"; exit 1; }
  same_weights killed inprocess || { say "FAIL: the killed-worker run's weights differ from in-process"; exit 1; }
  stop_all
fi

# ---- roles + TLS, with the recorder
if [ "${SKILLBUS_TEST_SECURE:-1}" = 1 ]; then
  deploy/make-secrets.sh "$out/secrets" | tee -a "$log"
  export SKILLBUS_SECRETS=$out/secrets
  export COMPOSE_PROFILES=recorder   # docker compose v2; docker-compose 1.29 reads it too
  run_distributed secure --secure
  grep -q "recorder serving" "$log" || c --secure logs recorder > /dev/null
  grep -q "recorder serving" "$log" || { say "FAIL: the recorder did not serve"; exit 1; }
  say "recorder served as the recorder identity"
  stop_all --secure
  same_weights secure inprocess || { say "FAIL: roles + TLS and in-process weights differ"; exit 1; }
  unset COMPOSE_PROFILES
fi
say "PASS ($out)"
