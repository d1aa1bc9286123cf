# skillbus in containers on one host: a Zenoh router, N rollout workers, one learner, and
# (profile "recorder") the demonstration recorder. docs/deploy.md has the details.
#
#   deploy/compose.sh build                                 # both images
#   deploy/compose.sh up -d --scale worker=4 router worker  # router and workers keep serving
#   deploy/compose.sh run --rm learner                      # one run; its exit code
#   deploy/compose.sh down                                  # prints each worker's roll-outs
#
# deploy/compose.sh runs `docker compose` (v2) or `docker-compose` (v1, Debian 12's), says
# which, and sets what follows (SKILLBUS_UID for a root user, runs/ and data/). Without
# it, the same with either command (docker-compose here for v1):
#
#   mkdir -p runs data
#   export SKILLBUS_UID=$(id -u) SKILLBUS_GID=$(id -g)   # not as root: see SKILLBUS_UID
#   docker-compose -f deploy/compose.yaml build
#   docker-compose -f deploy/compose.yaml up -d --scale worker=4 router worker
#   docker-compose -f deploy/compose.yaml run --rm learner
#   docker-compose -f deploy/compose.yaml down
#
# The run is `run --rm learner`: it ends with the learner and returns its exit code, and
# a worker that dies meanwhile (killed, crashed, its host gone) only costs its roll-outs,
# which the learner sends again to the others. Not `up --exit-code-from learner`: that
# stops the whole project when any container exits, a killed worker included.
#
# Start order does not matter: every client retries its connection to the router for
# 120 s (--connect-timeout), and waits for the router's healthcheck besides.
#
# Environment (all optional):
#   SKILLBUS_BASE_IMAGE  the images' base (build arg BASE_IMAGE; default python:3.11-slim;
#                        without a registry: skillbus-base:bookworm, deploy/base-image.sh)
#   SKILLBUS_EXTRA_CA    PEM text of a CA pip must trust during the build (a proxy that
#                        re-signs TLS): build-only, in no final image
#   SKILLBUS_BUILD_NETWORK  network of the build's pip (default: the daemon's default;
#                        host for a daemon without a bridge)
#   SKILLBUS_TASK        task file inside the image (default tasks/paper_5_1.toml)
#   SKILLBUS_LEARN_ARGS  more `skillbus learn` options, e.g. "--seed 3 --updates 20" or
#                        "--out runs/NAME"; the default run folder is new for every run:
#                        runs/<task>_<algorithm>_s<seed>_<UTC time>
#   SKILLBUS_UID, SKILLBUS_GID   user every service runs as (default 1000, the image's
#                        user skillbus): give yours, so that the run folders and the
#                        database are yours, and the secrets of compose.secure.yaml, which
#                        only their owner may read, can be read. As root, do not give 0:
#                        keep 1000 (or another unused uid) and hand runs/, data/ and the
#                        secrets to it (deploy/compose.sh does)
#   SKILLBUS_WORKER_PROCS  worker processes per worker container (default 1)
#   SKILLBUS_RUNS, SKILLBUS_DATA   host folders mounted as /skillbus/runs and
#                        /skillbus/data (default the checkout's runs/ and data/)
#   SKILLBUS_BIND, SKILLBUS_PORT   where the router is published on the host (default
#                        127.0.0.1:7447: this machine only). Plain TCP without
#                        authentication: publish it beyond this machine only with
#                        compose.secure.yaml (user/password, roles, TLS).
#
# Every service runs without capabilities (cap_drop: ALL, no-new-privileges): none binds
# a port below 1024 or touches a file it does not own.
# Multicast scouting does not cross Docker networks: every client names the router.
# Workers on other machines: see compose.secure.yaml. Plain Compose Specification, for
# `docker compose` (v2) and docker-compose 1.29 (Debian 12's; deploy/test-compose.sh ran
# with it): no top-level name:, so the project is named after this folder or -p NAME.

x-build-args: &build-args
  BASE_IMAGE: ${SKILLBUS_BASE_IMAGE:-python:3.11-slim}
  EXTRA_CA: ${SKILLBUS_EXTRA_CA:-}
x-build-worker: &build-worker
  context: ..
  dockerfile: deploy/Dockerfile
  target: worker
  network: ${SKILLBUS_BUILD_NETWORK:-default}
  args: *build-args
x-build-full: &build-full
  context: ..
  dockerfile: deploy/Dockerfile
  target: full
  network: ${SKILLBUS_BUILD_NETWORK:-default}
  args: *build-args
x-user: &user "${SKILLBUS_UID:-1000}:${SKILLBUS_GID:-1000}"

services:
  router:
    image: skillbus-worker:latest
    build: *build-worker
    command: ["router", "--listen", "tcp/0.0.0.0:7447"]
    user: *user
    ports:
      - "${SKILLBUS_BIND:-127.0.0.1}:${SKILLBUS_PORT:-7447}:7447"
    healthcheck:
      # Listening: a TCP connection is accepted (works for the TLS router as well).
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 7447), 2).close()"]
      interval: 3s
      timeout: 3s
      retries: 20
      start_period: 2s
    init: true
    cap_drop: [ALL]
    security_opt: ["no-new-privileges:true"]
    read_only: true            # as in deploy/k8s: only /tmp and the volumes are writable
    tmpfs: [/tmp]
    restart: unless-stopped

  worker:
    image: skillbus-worker:latest
    build: *build-worker
    command: ["worker", "-n", "${SKILLBUS_WORKER_PROCS:-1}", "--connect", "tcp/router:7447",
              "--connect-timeout", "120"]
    user: *user
    depends_on:
      router: { condition: service_healthy }
    init: true
    cap_drop: [ALL]
    security_opt: ["no-new-privileges:true"]
    read_only: true
    tmpfs: [/tmp]
    restart: unless-stopped

  learner:
    image: skillbus:latest
    build: *build-full
    command: >-
      learn ${SKILLBUS_TASK:-tasks/paper_5_1.toml} --distributed --no-progress
      --connect tcp/router:7447 --connect-timeout 120 ${SKILLBUS_LEARN_ARGS:-}
    user: *user
    volumes:
      - ${SKILLBUS_RUNS:-../runs}:/skillbus/runs
    depends_on:
      router: { condition: service_healthy }
    init: true
    cap_drop: [ALL]
    security_opt: ["no-new-privileges:true"]
    read_only: true
    tmpfs: [/tmp]
    # A run is a job: it is not started again when it ends (see --resume for a crash).
    restart: "no"

  recorder:
    image: skillbus:latest
    build: *build-full
    profiles: ["recorder"]
    command: ["recorder", "--db", "data/demos.sqlite", "--connect", "tcp/router:7447",
              "--connect-timeout", "120"]
    user: *user
    volumes:
      - ${SKILLBUS_DATA:-../data}:/skillbus/data   # data/demos.sqlite, as deploy/local/up.sh
    depends_on:
      router: { condition: service_healthy }
    init: true
    cap_drop: [ALL]
    security_opt: ["no-new-privileges:true"]
    read_only: true
    tmpfs: [/tmp]
    restart: unless-stopped
