#!/bin/sh
# A local base image for zenrl's Dockerfile, built from Debian's own packages, for machines that
# reach Debian's mirror but no image registry (no python:3.11-slim to pull). Debian 12's python3
# is 3.11, the Python the official base has.
#
#   sh deploy/build-base-image.sh [IMAGE]         (default localhost/zenrl-base:bookworm)
#   docker build --build-arg BASE_IMAGE=localhost/zenrl-base:bookworm -t zenrl:latest .
#
# Needs root, debootstrap and podman (or docker: ENGINE=docker). An image that already exists is
# kept (FORCE=1 builds it again): debootstrap downloads a few hundred MB.
set -eu
IMAGE=${1:-localhost/zenrl-base:bookworm}
ENGINE=${ENGINE:-podman}
SUITE=${SUITE:-bookworm}
MIRROR=${MIRROR:-http://deb.debian.org/debian}

if [ "${FORCE:-0}" != 1 ] && "$ENGINE" image exists "$IMAGE" 2>/dev/null; then
  echo "$IMAGE exists (FORCE=1 to build it again)"
  exit 0
fi
ROOT=$(mktemp -d /tmp/zenrl-base.XXXXXX)
trap 'rm -rf "$ROOT"' EXIT
trap 'exit 1' INT TERM  # a signal ends the script, and the EXIT trap removes the root
# minbase: essential packages and apt; python3 with venv and pip; ca-certificates for pip's
# HTTPS; passwd for useradd; the zenrl services need nothing else from the system.
debootstrap --variant=minbase \
  --include=python3,python3-venv,python3-pip,ca-certificates,passwd \
  "$SUITE" "$ROOT" "$MIRROR"
# The base trusts what this machine trusts: a proxy's CA under /usr/local/share/ca-certificates
# (as on a network that inspects TLS) reaches pip and npm in the build. TRUST_HOST_CAS=0: not.
if [ "${TRUST_HOST_CAS:-1}" = 1 ] && ls /usr/local/share/ca-certificates/*.crt >/dev/null 2>&1; then
  cp /usr/local/share/ca-certificates/*.crt "$ROOT/usr/local/share/ca-certificates/"
  chroot "$ROOT" update-ca-certificates >/dev/null
fi
chroot "$ROOT" apt-get clean
rm -rf "$ROOT"/var/lib/apt/lists/* "$ROOT"/var/cache/apt/*.bin
tar -C "$ROOT" -c . | "$ENGINE" import \
  --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
  --change 'CMD ["/bin/bash"]' \
  - "$IMAGE"
echo "built $IMAGE"
