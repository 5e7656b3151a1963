# The image of a Kubernetes sweep's pods (`macacc sweep kubernetes --image
# ...`): the macacc binary and Debian's SUMO 1.15 for the traffic-signal
# grid.
#
#   podman build -t macacc -f Containerfile .   (or docker build, the same arguments)
#
# The binary is built in the first stage, so the host needs no Rust. The
# base images are arguments for registries that mirror Docker Hub's (and
# for the project's test, which cannot reach Docker Hub: tests/sweep_kubernetes.rs).
ARG RUST_IMAGE=docker.io/library/rust:1-bookworm
ARG BASE_IMAGE=docker.io/library/debian:bookworm-slim

FROM ${RUST_IMAGE} AS build
# The stage label lets a rebuild's untagged leftovers be pruned by it.
LABEL io.macacc.stage=build
WORKDIR /src
COPY Cargo.toml Cargo.lock ./
COPY assets assets
COPY src src
# The cache keeps the compiled dependencies between builds; the binary is
# copied out of it because a cache mount is not part of the layer.
RUN --mount=type=cache,target=/src/target \
    cargo build --release --locked --bin macacc \
    && install -D target/release/macacc /out/macacc

FROM ${BASE_IMAGE}
LABEL io.macacc.stage=image
RUN apt-get update \
    && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends sumo \
    && rm -rf /var/lib/apt/lists/*
ENV SUMO_HOME=/usr/share/sumo
COPY --from=build /out/macacc /usr/local/bin/macacc
# Fail the build, not the first pod, if the binary cannot run on this base.
RUN macacc --version && sumo --version
WORKDIR /sweep
CMD ["macacc", "--help"]
