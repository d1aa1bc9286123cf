#!/usr/bin/env bash
# A local stand-in for python:3.11-slim, for a Docker host that reaches no image registry
# (only Debian's package mirror): Debian 12 (bookworm) with its python3.11, built with
# debootstrap and loaded with `docker import`.
#
#   sudo deploy/base-image.sh                 # -> image skillbus-base:bookworm
#   export SKILLBUS_BASE_IMAGE=skillbus-base:bookworm
#   deploy/compose.sh build                   # compose.yaml passes it as BASE_IMAGE
#   (docker build -f deploy/Dockerfile --build-arg BASE_IMAGE=skillbus-base:bookworm ...)
#   deploy/compose.sh and deploy/test-compose.sh take skillbus-base:bookworm by themselves
#   when SKILLBUS_BASE_IMAGE is unset, that image exists and python:3.11-slim does not.
#
# Environment:
#   ROOTFS     where debootstrap writes (default /tmp/skillbus-base-rootfs; reused when it
#              already holds a system); nothing is written inside the checkout
#   MIRROR     Debian mirror (default http://deb.debian.org/debian)
#   IMAGE      tag of the image (default skillbus-base:bookworm)
#
# No extra CA goes into this image: it is the base of the final images, and a CA that a
# proxy needs for the build must not be trusted at run time. The build takes it instead
# (SKILLBUS_EXTRA_CA, the Dockerfile's EXTRA_CA), in its builder stage only.
# Needs root, debootstrap and a running Docker daemon.
set -euo pipefail
rootfs=${ROOTFS:-/tmp/skillbus-base-rootfs}
mirror=${MIRROR:-http://deb.debian.org/debian}
image=${IMAGE:-skillbus-base:bookworm}
command -v debootstrap >/dev/null || { echo "base-image.sh: needs debootstrap (apt-get install debootstrap)" >&2; exit 1; }
if [ -n "${EXTRA_CA:-}" ]; then
  echo "base-image.sh: EXTRA_CA is not built into the base image (it would be trusted at run time);" \
       "give it to the build: SKILLBUS_EXTRA_CA=$EXTRA_CA deploy/compose.sh build" >&2
  exit 1
fi

if [ ! -x "$rootfs/usr/bin/python3.11" ]; then
  debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates bookworm "$rootfs" "$mirror"
fi
# What python:3.11-slim leaves out too: package caches, documentation, manuals.
rm -rf "$rootfs"/var/cache/apt/archives/*.deb "$rootfs"/var/lib/apt/lists/* \
       "$rootfs"/usr/share/doc/* "$rootfs"/usr/share/man/* "$rootfs"/usr/share/info/*

tar -C "$rootfs" -c . | docker import \
  --change 'ENV LANG=C.UTF-8' \
  --change 'CMD ["python3"]' \
  - "$image" >/dev/null
echo "base-image.sh: $image ($(docker image inspect -f '{{.Size}}' "$image" | awk '{printf "%.0f MB", $1/1e6}'))"
echo "base-image.sh: build on it with: export SKILLBUS_BASE_IMAGE=$image"
