# skillbus with user/password authentication, roles (Zenoh access control) and TLS: an
# override of deploy/compose.yaml (docs/deploy.md, docs/security.md).
#
#   deploy/make-secrets.sh             # once: deploy/secrets/ (passwords, CA, router certificate)
#   deploy/compose.sh --secure up -d --scale worker=4 router worker
#   deploy/compose.sh --secure run --rm learner      # the learner of this file: its identity, tls/
#   deploy/compose.sh --secure down
#
# or with compose itself (v2 `docker compose`, or v1 `docker-compose`), as you, not root:
#   export SKILLBUS_UID=$(id -u) SKILLBUS_GID=$(id -g)
#   docker-compose -f deploy/compose.yaml -f deploy/compose.secure.yaml up -d --scale worker=4 router worker
#   docker-compose -f deploy/compose.yaml -f deploy/compose.secure.yaml run --rm learner
# `run --rm learner` with no command runs this file's learner command (its --config and
# tls/ endpoint, SKILLBUS_TASK, SKILLBUS_LEARN_ARGS); a command given after `learner`
# replaces it and must name --config deploy/secrets/client-learner.json5 and
# --connect tls/router:7447 itself.
#
# The router is deploy/zenoh/router-acl.json5 (every identity may do its part of the
# protocol and nothing else) listening on TLS only; learner, workers and recorder join as
# the identities learner, worker and recorder. Secrets are mounted read-only when a
# container starts, never built into an image, and each service gets only its own: the
# router the password file and its key, each client its identity's config and the CA
# certificate. With this file, and only with it, publish the router to other machines:
#   SKILLBUS_BIND=0.0.0.0 deploy/compose.sh --secure up -d ...
# and join from there with deploy/secrets/client-worker.json5 and certs/ca-cert.pem copied
# into a checkout (ROUTER_NAMES="thishost.example.org" deploy/make-secrets.sh puts the
# host's name into the router's certificate):
#   skillbus worker --config deploy/secrets/client-worker.json5 --connect tls/<this host>:7447
#   skillbus status --config deploy/secrets/client-cli.json5 --connect tls/localhost:7447
#
# SKILLBUS_SECRETS: the folder of make-secrets.sh (default deploy/secrets). The files are
# bind-mounted as they are on the host, readable only by their owner: run the services as
# that user (SKILLBUS_UID, SKILLBUS_GID). As root: make them, then hand them to the
# services' uid (chown -R 1000:1000 deploy/secrets; deploy/compose.sh --secure does that).

services:
  router:
    command: ["router", "--config", "deploy/zenoh/router-acl.json5", "--listen",
              "tls/0.0.0.0:7447#listen_private_key_file=deploy/secrets/certs/router-key.pem;listen_certificate_file=deploy/secrets/certs/router-cert.pem"]
    secrets:
      - source: credentials
        target: /skillbus/deploy/zenoh/credentials.txt   # router-acl.json5's dictionary_file
      - source: router-cert
        target: /skillbus/deploy/secrets/certs/router-cert.pem
      - source: router-key
        target: /skillbus/deploy/secrets/certs/router-key.pem

  worker:
    command: ["worker", "-n", "${SKILLBUS_WORKER_PROCS:-1}", "--config", "deploy/secrets/client-worker.json5",
              "--connect", "tls/router:7447", "--connect-timeout", "120"]
    secrets:
      - source: client-worker
        target: /skillbus/deploy/secrets/client-worker.json5
      - source: ca-cert
        target: /skillbus/deploy/secrets/certs/ca-cert.pem

  learner:
    command: >-
      learn ${SKILLBUS_TASK:-tasks/paper_5_1.toml} --distributed --no-progress
      --config deploy/secrets/client-learner.json5
      --connect tls/router:7447 --connect-timeout 120 ${SKILLBUS_LEARN_ARGS:-}
    secrets:
      - source: client-learner
        target: /skillbus/deploy/secrets/client-learner.json5
      - source: ca-cert
        target: /skillbus/deploy/secrets/certs/ca-cert.pem

  recorder:
    command: ["recorder", "--db", "data/demos.sqlite", "--config", "deploy/secrets/client-recorder.json5",
              "--connect", "tls/router:7447", "--connect-timeout", "120"]
    secrets:
      - source: client-recorder
        target: /skillbus/deploy/secrets/client-recorder.json5
      - source: ca-cert
        target: /skillbus/deploy/secrets/certs/ca-cert.pem

secrets:
  credentials:
    file: ${SKILLBUS_SECRETS:-./secrets}/credentials.txt
  router-cert:
    file: ${SKILLBUS_SECRETS:-./secrets}/certs/router-cert.pem
  router-key:
    file: ${SKILLBUS_SECRETS:-./secrets}/certs/router-key.pem
  ca-cert:
    file: ${SKILLBUS_SECRETS:-./secrets}/certs/ca-cert.pem
  client-learner:
    file: ${SKILLBUS_SECRETS:-./secrets}/client-learner.json5
  client-worker:
    file: ${SKILLBUS_SECRETS:-./secrets}/client-worker.json5
  client-recorder:
    file: ${SKILLBUS_SECRETS:-./secrets}/client-recorder.json5
