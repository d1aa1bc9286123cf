# skillbus container images (docs/deploy.md). Two targets, from the checkout's root:
#
#   docker build -f deploy/Dockerfile --target full   -t skillbus:latest .
#   docker build -f deploy/Dockerfile --target worker -t skillbus-worker:latest .
#   (or deploy/compose.sh build: both, with compose v2 or v1, the build args below)
#
#   full    every command: the learner, the recorder, the router, workers, demos, export
#   worker  rollout workers and the router: the same without what they never use (the
#           Rerun viewer binary, the learner's CMA-ES, progress bar and ROS bag packages)
#
# Layers, from the least to the most often changed: the base image and the user; the
# Python packages pinned in deploy/requirements.txt, in a venv of their own (rebuilt only
# when that file changes; the full image adds a layer to the worker's); the task files;
# skillbus's own code, installed with --no-deps (seconds). The build context is the
# whitelist of /.dockerignore.
#
# Only the builder stage `deps` reaches the network (pip); the final stages copy what it
# installed and install skillbus itself offline. The builder stages' last image
# (worker-deps, label skillbus.build-stage) is the package layers' build cache: the
# classic builder keeps it untagged, and deploy/compose.sh build tags it
# skillbus-build:packages. The classic builder also builds every stage before the
# target (the worker stage for --target full): an image of a final stage (label
# skillbus.image) left untagged that way, or by a newer build, is removed by it too.
#
# Runs as the unprivileged user skillbus (uid/gid 1000) from /skillbus, where relative
# paths such as tasks/paper_5_1.toml and deploy/zenoh/router-acl.json5 resolve; its
# run folders land in /skillbus/runs, the recorder's database in /skillbus/data. Any
# other uid works too (compose runs every service as SKILLBUS_UID): HOME is /tmp.
#
# Build args:
#   BASE_IMAGE   any Debian-like image with python3.11 and its venv module (compose:
#                SKILLBUS_BASE_IMAGE); on a machine that reaches no image registry
#                deploy/base-image.sh builds skillbus-base:bookworm with debootstrap
#   EXTRA_CA     PEM text of CA certificates that pip must trust, for a network whose
#                proxy re-signs TLS: --build-arg EXTRA_CA="$(cat ca.pem)" (compose:
#                SKILLBUS_EXTRA_CA). Used by the pip step of the builder stage only and
#                removed in that same step: no final image holds or trusts it.
#   WORKER_RERUN no: a worker image without Rerun (see worker-deps)
# Works with the classic builder and with BuildKit.
ARG BASE_IMAGE=python:3.11-slim

FROM ${BASE_IMAGE} AS base
ENV LANG=C.UTF-8 \
    HOME=/tmp \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    VIRTUAL_ENV=/opt/skillbus \
    PATH=/opt/skillbus/bin:$PATH
RUN groupadd --gid 1000 skillbus \
 && useradd --uid 1000 --gid 1000 --no-create-home --home-dir /tmp --shell /usr/sbin/nologin skillbus \
 && mkdir -p /skillbus/runs /skillbus/data \
 && chown skillbus:skillbus /skillbus/runs /skillbus/data

# The pinned packages. Then what no skillbus command reads: pybullet's example assets
# (pybullet_data, 142 MB), the 37 robots of example-robot-data other than the UR5's
# ur_description (390 MB) and the CMake modules it was built with (jrl-cmakemodules,
# 26 MB). The last line checks that the UR5 model is still there. EXTRA_CA goes into a
# CA bundle under /tmp for this step's pip only (PIP_CERT), deleted at its end.
FROM base AS deps
ARG EXTRA_CA=
COPY deploy/requirements.txt /tmp/requirements.txt
RUN if [ -n "$EXTRA_CA" ]; then \
      case "$EXTRA_CA" in *"-----BEGIN CERTIFICATE-----"*) ;; \
        *) echo 'EXTRA_CA is not PEM text: give --build-arg EXTRA_CA="$(cat ca.pem)" (a file name does not reach the build)' >&2; exit 1 ;; esac; \
      { cat /etc/ssl/certs/ca-certificates.crt; printf '%s\n' "$EXTRA_CA"; } > /tmp/build-ca.pem; \
      export PIP_CERT=/tmp/build-ca.pem; \
    fi \
 && python3 -m venv "$VIRTUAL_ENV" \
 && pip install --no-deps -r /tmp/requirements.txt \
 && pip check \
 && pip uninstall -y jrl-cmakemodules \
 && rm -f /tmp/build-ca.pem \
 && site=$(python -c 'import sysconfig; print(sysconfig.get_path("purelib"))') \
 && rm -rf "$site/pybullet_data" /tmp/requirements.txt \
 && find "$site/cmeel.prefix/share/example-robot-data/robots" -mindepth 1 -maxdepth 1 \
      ! -name ur_description -exec rm -rf {} + \
 && python -c 'import pybullet, pathlib, importlib.metadata as m; \
p = pathlib.Path(m.distribution("example-robot-data").locate_file("cmeel.prefix/share/example-robot-data/robots/ur_description/urdf/ur5_robot.urdf")); \
assert p.is_file(), p'

# A worker never spawns a Rerun viewer (--rerun-connect streams to a running one through
# the bindings, which stay), never runs CMA-ES, shows no progress bar, reads no ROS bag.
# --build-arg WORKER_RERUN=no drops Rerun altogether (its bindings and pyarrow, 400 MB):
# then the worker's --rerun-connect is not available. What the worker loses is first
# copied to /learner-only (every file in those packages' RECORD files, the viewer binary), for
# the full image: so the full image is the worker's package layer plus that, and neither
# final stage needs the network.
FROM deps AS worker-deps
LABEL skillbus.build-stage=packages
ARG WORKER_RERUN=yes
RUN set -e; \
    drop="cma tqdm rosbags apsw lz4 backports-zstd ruamel-yaml"; \
    if [ "$WORKER_RERUN" = no ]; then drop="$drop rerun-sdk pyarrow pillow psutil attrs typing-extensions"; fi; \
    site=$(python -c 'import sysconfig; print(sysconfig.get_path("purelib"))'); \
    python -c 'import sys, importlib.metadata as m; \
files = {str(d.locate_file(f).resolve()) for n in sys.argv[1:] for d in [m.distribution(n)] for f in d.files}; \
print("\n".join(sorted(f.lstrip("/") for f in files if __import__("os").path.isfile(f))))' $drop > /tmp/learner-only.txt; \
    printf '%s\n' "${site#/}/rerun_cli" "${VIRTUAL_ENV#/}/bin/rerun" >> /tmp/learner-only.txt; \
    mkdir /learner-only; \
    tar -C / -cf - -T /tmp/learner-only.txt | tar -C /learner-only -xf -; \
    rm /tmp/learner-only.txt; \
    pip uninstall -y $drop; \
    rm -rf "$site/rerun_cli" "$VIRTUAL_ENV/bin/rerun"

FROM base AS worker
COPY --from=worker-deps /opt/skillbus /opt/skillbus
LABEL skillbus.image=worker
WORKDIR /skillbus
COPY deploy/zenoh/ ./deploy/zenoh/
COPY tasks ./tasks
COPY pyproject.toml README.md ./
COPY shared ./shared
COPY services ./services
RUN pip install --no-deps --no-build-isolation . \
 && rm -rf build ./*.egg-info \
 && skillbus worker --help > /dev/null
USER skillbus
ENTRYPOINT ["skillbus"]
CMD ["worker", "--help"]

# The worker image's packages (the very same layer: pulled once for both images), then
# what only the full image has: the learner-only packages and the Rerun viewer binary.
# The check: every pinned package is there at its version (the set that passed deps'
# pip check, less jrl-cmakemodules, which deps removes after that check).
FROM base AS full
COPY --from=worker-deps /opt/skillbus /opt/skillbus
COPY --from=worker-deps /learner-only/ /
LABEL skillbus.image=full
COPY deploy/requirements.txt /tmp/requirements.txt
RUN python -c 'import sys, importlib.metadata as m; \
pins = [line.strip().split("==") for line in open(sys.argv[1]) if "==" in line and not line.startswith("#")]; \
bad = [f"{n}=={v}" for n, v in pins if n != "jrl-cmakemodules" and m.version(n) != v]; \
assert not bad, f"not installed as pinned: {bad}"' /tmp/requirements.txt \
 && python -c 'import cma, tqdm, rosbags, apsw, lz4, ruamel.yaml, rerun' \
 && test -x "$VIRTUAL_ENV/bin/rerun" \
 && rm /tmp/requirements.txt
WORKDIR /skillbus
COPY deploy/zenoh/ ./deploy/zenoh/
COPY tasks ./tasks
COPY pyproject.toml README.md ./
COPY shared ./shared
COPY services ./services
RUN pip install --no-deps --no-build-isolation . \
 && rm -rf build ./*.egg-info \
 && skillbus learn --help > /dev/null
USER skillbus
ENTRYPOINT ["skillbus"]
CMD ["--help"]
