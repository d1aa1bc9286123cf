#!/usr/bin/env bash
# Compose for skillbus, with either compose: `docker compose` (v2, the CLI plugin) or
# `docker-compose` (v1, Debian 12's package). Says which it found, then runs it with
# deploy/compose.yaml (and --secure: deploy/compose.secure.yaml) and the settings below.
#
#   deploy/compose.sh build                                 # both images
#   deploy/compose.sh up -d --scale worker=4 router worker  # router and workers serve
#   deploy/compose.sh run --rm learner                      # one run, the learner's exit code
#   deploy/compose.sh down                                  # each worker's roll-outs, then down
#   deploy/compose.sh --secure up -d ...                    # the same with roles and TLS
#   deploy/compose.sh ps | logs worker | ...                # anything else: passed to compose
#
# What it sets before calling compose:
#   - the compose command: $COMPOSE if given (checked), else `docker compose` if that
#     plugin is there, else docker-compose; a clear message when neither works
#   - SKILLBUS_UID/GID: yours; as root 1000 (the images' user; root in the containers is
#     refused), and runs/, data/ and (--secure) the secrets are handed to that uid
#   - runs/ and data/ (SKILLBUS_RUNS, SKILLBUS_DATA) created, so that Docker does not
#     create them as root for the bind mounts
#   - build: SKILLBUS_BASE_IMAGE (default python:3.11-slim, or skillbus-base:bookworm from
#     deploy/base-image.sh when only that is here; checked before the build), and
#     SKILLBUS_EXTRA_CA as a file name or PEM text (a CA for the build's pip only);
#     afterwards the package layers' build cache, an untagged image of the classic
#     builder, is tagged skillbus-build:packages (and the one it replaces removed), and
#     untagged images of the final stages (older builds, the classic builder's worker
#     stage built for --target full) are removed
#   - down: first stops the workers and prints the roll-outs each one served (its last
#     log line), then takes the project down, the recorder's profile included
#
# Environment: the SKILLBUS_* variables of deploy/compose.yaml and compose.secure.yaml;
# COMPOSE to choose the command ("docker compose" or docker-compose).
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
root=$(dirname "$here")
say() { echo "compose.sh: $*" >&2; }

files=(-f "$here/compose.yaml")
secure=0
if [ "${1:-}" = --secure ]; then
  secure=1
  files+=(-f "$here/compose.secure.yaml")
  shift
fi
[ $# -gt 0 ] || { sed -n '2,/^set -e/p' "$0" | sed -e '$d' -e 's/^# \{0,1\}//' >&2; exit 2; }

# ---- which compose
compose_works() { $1 version >/dev/null 2>&1; }
if [ -n "${COMPOSE:-}" ]; then
  if ! compose_works "$COMPOSE"; then
    if [ "$COMPOSE" = "docker compose" ] && command -v docker-compose >/dev/null; then
      say "COMPOSE='docker compose', but this Docker has no compose v2 plugin (plain docker answers" \
          "\"unknown shorthand flag: 'f' in -f\"); docker-compose (v1) is here: COMPOSE=docker-compose, or leave COMPOSE unset"
    elif [ "$COMPOSE" = docker-compose ] && compose_works "docker compose"; then
      say "COMPOSE=docker-compose does not run; \`docker compose\` (v2) does: COMPOSE='docker compose', or leave COMPOSE unset"
    else
      say "COMPOSE='$COMPOSE' does not run ($COMPOSE version failed)"
    fi
    exit 1
  fi
elif compose_works "docker compose"; then
  COMPOSE="docker compose"
elif compose_works docker-compose; then
  COMPOSE=docker-compose
else
  say "found neither \`docker compose\` (v2, the compose plugin of Docker) nor docker-compose (v1:" \
      "apt-get install docker-compose)"
  exit 1
fi
version=$($COMPOSE version --short 2>/dev/null || $COMPOSE version | head -1)
say "using $COMPOSE ($version)"

# ---- who the services run as, and the folders they write
export SKILLBUS_RUNS=${SKILLBUS_RUNS:-$root/runs} SKILLBUS_DATA=${SKILLBUS_DATA:-$root/data}
secrets_dir=${SKILLBUS_SECRETS:-$here/secrets}
if [ "$(id -u)" = 0 ]; then
  export SKILLBUS_UID=${SKILLBUS_UID:-1000} SKILLBUS_GID=${SKILLBUS_GID:-1000}
  if [ "$SKILLBUS_UID" = 0 ]; then
    say "SKILLBUS_UID=0 would run every service as root; leave it unset (1000, the images' user) or give" \
        "an unused uid"
    exit 1
  fi
else
  export SKILLBUS_UID=${SKILLBUS_UID:-$(id -u)} SKILLBUS_GID=${SKILLBUS_GID:-$(id -g)}
fi
owner=$SKILLBUS_UID:$SKILLBUS_GID
prepare_folders() {
  mkdir -p "$SKILLBUS_RUNS" "$SKILLBUS_DATA"
  [ "$(id -u)" = 0 ] || return 0
  # The folders themselves (new run folders, a new database) and the recorder's database;
  # run folders already there keep their owner.
  local changed=()
  for path in "$SKILLBUS_RUNS" "$SKILLBUS_DATA" "$SKILLBUS_DATA"/demos.sqlite*; do
    [ -e "$path" ] || continue
    [ "$(stat -c %u:%g "$path")" = "$owner" ] || { chown "$owner" "$path"; changed+=("$path"); }
  done
  if [ "$secure" = 1 ] && [ -d "$secrets_dir" ] && [ -n "$(find "$secrets_dir" \! -user "$SKILLBUS_UID" -print -quit)" ]; then
    chown -R "$owner" "$secrets_dir"
    changed+=("$secrets_dir (mode kept: readable by uid $SKILLBUS_UID only)")
  fi
  [ ${#changed[@]} = 0 ] || say "as root: services run as $owner; handed to $owner: ${changed[*]}"
}

# ---- build
base_image() {
  if [ -z "${SKILLBUS_BASE_IMAGE:-}" ]; then
    SKILLBUS_BASE_IMAGE=python:3.11-slim
    if ! docker image inspect python:3.11-slim >/dev/null 2>&1 \
       && docker image inspect skillbus-base:bookworm >/dev/null 2>&1; then
      SKILLBUS_BASE_IMAGE=skillbus-base:bookworm
    fi
  fi
  export SKILLBUS_BASE_IMAGE
  say "base image: $SKILLBUS_BASE_IMAGE (SKILLBUS_BASE_IMAGE)"
  if ! docker image inspect "$SKILLBUS_BASE_IMAGE" >/dev/null 2>&1 && ! docker pull "$SKILLBUS_BASE_IMAGE" >&2; then
    say "cannot pull $SKILLBUS_BASE_IMAGE. Without an image registry: sudo deploy/base-image.sh, then" \
        "SKILLBUS_BASE_IMAGE=skillbus-base:bookworm"
    exit 1
  fi
  if [ -n "${SKILLBUS_EXTRA_CA:-}" ]; then
    if [ -f "$SKILLBUS_EXTRA_CA" ]; then
      say "build CA: $SKILLBUS_EXTRA_CA (the build's pip only)"
      SKILLBUS_EXTRA_CA=$(cat "$SKILLBUS_EXTRA_CA")
    fi
    export SKILLBUS_EXTRA_CA
  fi
}
# The classic builder keeps the builder stages' last image (label skillbus.build-stage)
# untagged: the package layers' cache, 1.7 GB. Named, it is visible and reused; others (a
# requirements change replaced them) are removed. Which one this build used: the same
# build of that stage again, all cached (a second). BuildKit leaves no such image.
tag_build_cache() {
  [ -n "$(docker images -q --filter dangling=true --filter label=skillbus.build-stage=packages)" ] || return 0
  local args=(--build-arg "BASE_IMAGE=$SKILLBUS_BASE_IMAGE" --build-arg "EXTRA_CA=${SKILLBUS_EXTRA_CA:-}")
  [ -n "${SKILLBUS_BUILD_NETWORK:-}" ] && args+=(--network "$SKILLBUS_BUILD_NETWORK")
  local used
  used=$(docker build -q -f "$here/Dockerfile" --target worker-deps "${args[@]}" "$root") || return 0
  docker tag "$used" skillbus-build:packages
  say "build cache (the package layers) tagged skillbus-build:packages; \`docker rmi skillbus-build:packages\` frees it (the next build then runs pip again)"
  local id
  for id in $(docker images -q --filter dangling=true --filter label=skillbus.build-stage=packages); do
    docker rmi "$id" >/dev/null 2>&1 || true
  done
}
prune_final_stages() {
  local ids
  ids=$(docker images -q --filter dangling=true --filter label=skillbus.image)
  [ -n "$ids" ] || return 0
  docker rmi $ids >/dev/null 2>&1 || true
  say "removed $(echo "$ids" | wc -l) untagged image(s) of the final stages (older builds)"
}

# ---- down: the roll-outs each worker served, from its last log line
worker_rollouts() {
  local ids
  ids=$($COMPOSE "${files[@]}" ps -q worker 2>/dev/null || true)
  [ -n "$ids" ] || return 0
  $COMPOSE "${files[@]}" stop -t 10 worker >/dev/null 2>&1 || true
  for id in $ids; do
    docker logs "$id" 2>&1 | sed -n "s/.*worker \([^ ]*\) stopped after \([0-9]*\) roll-outs.*/\1 \2/p" |
      while read -r worker n; do
        say "$(docker inspect -f '{{.Name}}' "$id" | sed 's|^/||'): worker $worker served $n roll-outs"
      done
  done
}

case "$1" in
  build)
    base_image
    t=$(date +%s)
    buildlog=$(mktemp)
    trap 'rm -f "$buildlog"' EXIT
    # v1's classic builder keeps the container of a failed step unless told otherwise.
    rm_failed=(); [ "$COMPOSE" = docker-compose ] && rm_failed=(--force-rm)
    if ! $COMPOSE "${files[@]}" build "${rm_failed[@]}" "${@:2}" 2>&1 | tee "$buildlog"; then
      if grep -q CERTIFICATE_VERIFY_FAILED "$buildlog"; then
        say "pip in the build does not trust the network's TLS certificates (a proxy that re-signs TLS?):" \
            "give its CA for the build, SKILLBUS_EXTRA_CA=/path/to/ca.pem"
      fi
      say "the build failed"
      exit 1
    fi
    say "built in $(( $(date +%s) - t )) s"
    tag_build_cache
    prune_final_stages
    for image in skillbus-worker:latest skillbus:latest; do
      if docker image inspect "$image" >/dev/null 2>&1; then
        say "$image: $(docker image inspect -f '{{.Size}}' "$image" | awk '{printf "%.0f MB", $1/1e6}')"
      fi
    done
    ;;
  up|run|create|start|restart)
    prepare_folders
    exec $COMPOSE "${files[@]}" "$@"
    ;;
  down)
    worker_rollouts
    exec $COMPOSE "${files[@]}" --profile recorder "$@"
    ;;
  *)
    exec $COMPOSE "${files[@]}" "$@"
    ;;
esac
