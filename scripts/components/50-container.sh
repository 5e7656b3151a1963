# Podman for the container image test (tests/sweep_kubernetes.rs), and stand-ins
# for the two base images the Containerfile names, which live on Docker Hub
# and cannot be pulled here: Debian 12 made by debootstrap from Debian's
# own mirror (for debian:bookworm-slim) and the same with gcc, whose Rust
# is this machine's toolchain mounted at build time (for rust:1-bookworm).
# Exports MACACC_PODMAN, MACACC_BASE_IMAGE, MACACC_RUST_IMAGE and
# MACACC_RUST_MOUNTS (the -v mounts that build needs) for the test.
if ! command -v podman >/dev/null || ! command -v runc >/dev/null ||
  ! command -v debootstrap >/dev/null; then
  if [ "$(id -u)" != 0 ]; then
    echo "podman/runc/debootstrap are missing and this is not root: install them with" \
      "'apt-get install -y --no-install-recommends podman runc debootstrap'" >&2
    exit 1
  fi
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
    podman runc debootstrap >/dev/null
fi
# This kind of machine needs runc, cgroupfs and lower rlimits than
# podman's defaults (scripts/components/containers.conf); podman reads them
# from CONTAINERS_CONF, so /etc/containers is left alone.
CONTAINERS_CONF="$PWD/scripts/components/containers.conf"
MACACC_PODMAN=podman
export CONTAINERS_CONF MACACC_PODMAN
MACACC_BASE_IMAGE=localhost/macacc-ci/debian:bookworm-slim
MACACC_RUST_IMAGE=localhost/macacc-ci/rust:1-bookworm
export MACACC_BASE_IMAGE MACACC_RUST_IMAGE
_rustup="${RUSTUP_HOME:-$HOME/.rustup}"
_cargo="${CARGO_HOME:-$HOME/.cargo}"
MACACC_RUST_MOUNTS="$_rustup:$_rustup:ro $_cargo:$_cargo"
export MACACC_RUST_MOUNTS
if ! $MACACC_PODMAN image exists "$MACACC_BASE_IMAGE"; then
  _root=$(mktemp -d)
  debootstrap --variant=minbase bookworm "$_root" http://deb.debian.org/debian >/dev/null
  tar -C "$_root" -c . | $MACACC_PODMAN import -q - "$MACACC_BASE_IMAGE" >/dev/null
  rm -rf "$_root"
fi
if ! $MACACC_PODMAN image exists "$MACACC_RUST_IMAGE"; then
  _ctx=$(mktemp -d)
  cat >"$_ctx/Containerfile" <<END
FROM $MACACC_BASE_IMAGE
RUN apt-get update && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends gcc libc6-dev ca-certificates && rm -rf /var/lib/apt/lists/*
ENV RUSTUP_HOME=$_rustup CARGO_HOME=$_cargo PATH=$_cargo/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin
END
  $MACACC_PODMAN build -q --network host -t "$MACACC_RUST_IMAGE" "$_ctx" >/dev/null
  rm -rf "$_ctx"
fi
podman --version
