#!/usr/bin/env bash
# Build the local base images of deploy/ from Debian packages (no image registry is needed):
#
#   iarl-base:bookworm               Debian 12 minbase + python3 (3.11), python3-venv, libgomp1: the FROM of
#                                    deploy/Dockerfile where python:3.11-slim-bookworm cannot be pulled
#   iarl-prometheus-standin:bookworm Debian's prometheus package: a STAND-IN for the prom/prometheus image
#                                    (same flags and paths as the compose file gives it), for tests only
#
# mmdebstrap uses this machine's own apt sources (/etc/apt/sources.list and sources.list.d), so it fetches from
# wherever apt does here. Needs root, mmdebstrap and a running Docker engine (DOCKER_HOST is honoured).
#   scripts/build_base_images.sh [--force]     (skips an image that already exists unless --force)
set -euo pipefail

force=0
[ "${1:-}" = --force ] && force=1
SUITE="${IARL_BASE_SUITE:-bookworm}"
# a fixed timestamp: the same packages give the same tarball
export SOURCE_DATE_EPOCH="${SOURCE_DATE_EPOCH:-1700000000}"

mirrors=()
[ -s /etc/apt/sources.list ] && grep -q '^deb ' /etc/apt/sources.list && mirrors+=(/etc/apt/sources.list)
for f in /etc/apt/sources.list.d/*.list /etc/apt/sources.list.d/*.sources; do
  [ -s "$f" ] && mirrors+=("$f")
done
if [ ${#mirrors[@]} -eq 0 ]; then
  echo "build_base_images: no apt sources on this machine" >&2
  exit 1
fi

build() { # build TAG PACKAGES...
  local tag="$1"
  shift
  if [ "$force" = 0 ] && docker image inspect "$tag" >/dev/null 2>&1; then
    echo "build_base_images: $tag exists ($(docker image inspect --format '{{.Id}}' "$tag"))"
    return
  fi
  local tmp
  tmp="$(mktemp -d)"
  local t0=$SECONDS
  mmdebstrap --quiet --variant=minbase --mode=root --format=tar \
    --aptopt='Acquire::Check-Valid-Until "false"' \
    --aptopt='APT::Install-Recommends "false"' \
    --dpkgopt='path-exclude=/usr/share/man/*' --dpkgopt='path-exclude=/usr/share/doc/*' \
    --dpkgopt='path-exclude=/usr/share/locale/*' \
    --include="$(IFS=,; echo "$*")" \
    --customize-hook='rm -rf "$1"/var/lib/apt/lists/* "$1"/var/cache/apt/*' \
    "$SUITE" "$tmp/rootfs.tar" "${mirrors[@]}"
  docker import \
    --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
    --change 'ENV LANG=C.UTF-8' \
    --change 'CMD ["bash"]' \
    "$tmp/rootfs.tar" "$tag" >/dev/null
  rm -rf "$tmp"
  echo "build_base_images: $tag built in $((SECONDS - t0)) s ($(docker image inspect --format '{{.Id}}' "$tag"))"
}

build "iarl-base:$SUITE" python3 python3-venv libgomp1 ca-certificates
build "iarl-prometheus-standin:$SUITE" prometheus wget ca-certificates
