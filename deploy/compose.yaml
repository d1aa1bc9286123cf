# The rollout service in containers: a Zenoh router, N workers, one learner.
#
#   docker compose -f deploy/compose.yaml up --scale worker=8
#
# Multicast scouting does not cross Docker networks: every service connects to the
# router by an explicit tcp endpoint. Workers on other machines join with
#   skillbus worker --connect tcp/<this host>:7447
# Run folders land in ./runs on the host.
name: skillbus

services:
  router:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes:
      - ./zenoh/router.json5:/etc/zenoh/router.json5:ro
    ports:
      - "7447:7447"

  worker:
    build: { context: .., dockerfile: deploy/Dockerfile }
    image: skillbus:latest
    command: ["worker", "-n", "1", "--connect", "tcp/router:7447"]
    depends_on: [router]
    restart: unless-stopped

  learner:
    image: skillbus:latest
    command: ["learn", "tasks/paper_5_1.toml", "--distributed", "--connect", "tcp/router:7447",
              "--out", "/runs/paper_5_1", "--no-progress"]
    volumes:
      - ../runs:/runs
    depends_on: [router, worker]
