#!/usr/bin/env bash
# Builds the fleetmap-server and fleetmap-agent container images FROM scratch: each holds its
# binary, exactly the shared libraries `ldd` lists for it (glibc's loader and libc, libm,
# libgcc_s), an /etc/nsswitch.conf and its data directory. No registry is needed (this
# project's machines cannot pull a base image) and nothing else is in them: no shell, no
# package manager, no CA bundle (the only TLS is the fleet's own, against its own CA, mounted
# at run time; see compose.yaml).
#
#   deploy/build-images.sh [BIN_DIR]     BIN_DIR holds fleetmap-server and fleetmap-agent
#                                        (default: target/release)
#   FLEETMAP_IMAGE_TAG=v1 deploy/...     tag (default: latest)
#
# Prints each image's size.
set -euo pipefail
cd "$(dirname "$0")/.."

bin_dir="${1:-target/release}"
tag="${FLEETMAP_IMAGE_TAG:-latest}"

stage_root="$(mktemp -d)"
trap 'rm -rf "$stage_root"' EXIT

# Copies $1 into rootfs $2 at the same path, following symlinks (so the image holds the file
# the loader opens under that name).
copy_into() {
  mkdir -p "$2$(dirname "$1")"
  cp -L "$1" "$2$1"
}

for program in fleetmap-server fleetmap-agent; do
  binary="$bin_dir/$program"
  if [ ! -x "$binary" ]; then
    echo "build-images: $binary is missing; build it first (cargo build --release -p $program)" >&2
    exit 1
  fi
  context="$stage_root/$program"
  rootfs="$context/rootfs"
  mkdir -p "$rootfs/usr/local/bin" "$rootfs/etc" "$context/data"
  # Line tables are for backtraces on a developer machine; the image ships without them.
  strip --strip-debug -o "$rootfs/usr/local/bin/$program" "$binary"
  # `ldd` prints `name => /path (addr)` for libraries and `/path (addr)` for the loader.
  libraries="$(ldd "$binary" | awk '$2 == "=>" && $3 ~ /^\// { print $3 } $1 ~ /^\// { print $1 }')"
  for library in $libraries; do
    copy_into "$library" "$rootfs"
  done
  # Reverse DNS first: `run --robot-id auto` asks Docker's DNS for this replica's name, and
  # /etc/hosts would answer the container id instead (see agent/src/identity.rs).
  printf 'hosts: dns files\n' > "$rootfs/etc/nsswitch.conf"
  printf 'fleetmap:x:65532:65532:fleetmap:/nonexistent:/nonexistent\n' > "$rootfs/etc/passwd"
  printf 'fleetmap:x:65532:\n' > "$rootfs/etc/group"
  cp "deploy/$program.Dockerfile" "$context/Dockerfile"
  echo "== building $program:$tag from $binary ($(echo $libraries | wc -w) shared libraries)"
  docker build --quiet --tag "$program:$tag" "$context" >/dev/null
  size="$(docker image inspect --format '{{.Size}}' "$program:$tag")"
  echo "$program:$tag $((size / 1024 / 1024)) MiB"
done
