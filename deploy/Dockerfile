# The iarl image: every iarl service (learner, actor + expert, evaluator, iarl router) and tool, one `iarl` verb
# per container. Build from the repository root with BuildKit (the compose file does this for you):
#
#   DOCKER_BUILDKIT=1 docker build -f deploy/Dockerfile \
#     --build-arg TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu -t iarl:0.1.0 .
#
# Base image (BASE_IMAGE): any Debian 12 image with Python 3.11 and `python3 -m venv`. The default is the public
# python:3.11-slim-bookworm, so a first build needs nothing but a registry to pull it from. Without one,
# scripts/build_base_images.sh builds iarl-base:bookworm from Debian's packages (`--build-arg
# BASE_IMAGE=iarl-base:bookworm`, or IARL_BASE_IMAGE for compose; CI does this, scripts/ci_compose.sh). Pin it by
# digest in production, e.g.
#   --build-arg BASE_IMAGE=python:3.11-slim-bookworm@sha256:<digest>   (`docker image inspect --format
#   '{{index .RepoDigests 0}}' python:3.11-slim-bookworm` after a pull; a local import has its image ID instead:
#   scripts/build_base_images.sh prints it). deploy/README.md lists the tags and digests in use.
#
# Python packages: pip's own configuration (index, proxy) by default. WHEELS_URL points pip at a wheelhouse
# instead (`pip wheel -c constraints.txt -w DIR '.[drone]' 'setuptools>=68'`, served over HTTP and built with
# `--network host`: CI does this, scripts/ci_compose.sh). TORCH_INDEX_URL adds an index for torch: constraints.txt
# pins torch==2.13.0, and PyPI's Linux wheel of it is a multi-GB CUDA build, so a CPU image takes PyTorch's CPU
# wheel index (https://download.pytorch.org/whl/cpu: 2.13.0+cpu, which the pin admits; the compose file's
# default), and the GPU image (docker-compose.gpu.yml, the learner's alone) PyPI's or one of PyTorch's CUDA
# indexes.
#
# Layers: the dependencies (from pyproject.toml, pinned by constraints.txt: torch, numpy, ..., and the `drone`
# extra, mavsdk + pymavlink, so `--backend mavsdk` works in this image) come first and are rebuilt only when
# pyproject.toml or constraints.txt change; then the code, installed without dependencies (seconds); then the
# caches. The caches the services need at first use (the 100 scenes and the default gate model G) are built into
# IARL_CACHE=/opt/iarl/cache, so that no container fits G at start-up (a minute of CPU each, and N scaled actors
# would race to write the same file). deploy/build-caches.sh keeps a copy in a BuildKit cache mount, keyed by the
# source of every module that shapes them and by GATE_FRAMES: a code change elsewhere reuses it, a change to
# the simulator, the expert or the configs refits G.

ARG BASE_IMAGE=python:3.11-slim-bookworm

# --- deps: a virtual environment with iarl's pinned dependencies, no iarl code ---------------------------------
FROM ${BASE_IMAGE} AS deps
ARG WHEELS_URL=""
ARG TORCH_INDEX_URL=""
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PATH=/opt/venv/bin:$PATH
RUN python3 -m venv /opt/venv
WORKDIR /src
COPY constraints.txt pyproject.toml ./
# the dependency list of pyproject.toml (the runtime ones and the drone extra), then one pip install under the pins
RUN python3 -c 'import tomllib; p = tomllib.load(open("pyproject.toml", "rb"))["project"]; print("\n".join(p["dependencies"] + p["optional-dependencies"]["drone"] + ["setuptools>=68"]))' > requirements.txt \
    && pip install ${WHEELS_URL:+--no-index --find-links "$WHEELS_URL"} \
        ${TORCH_INDEX_URL:+--extra-index-url "$TORCH_INDEX_URL"} -c constraints.txt -r requirements.txt \
    && rm -rf /root/.cache

# --- runtime ---------------------------------------------------------------------------------------------------
FROM ${BASE_IMAGE}
LABEL org.opencontainers.image.title="iarl" \
      org.opencontainers.image.description="Intervention Aided Reinforcement Learning over Zenoh" \
      org.opencontainers.image.licenses="Apache-2.0"
COPY --from=deps /opt/venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    OMP_NUM_THREADS=1 \
    IARL_CACHE=/opt/iarl/cache \
    NUMBA_CACHE_DIR=/opt/iarl/numba
COPY --chmod=0755 deploy/iarl-actor-pair.sh /usr/local/bin/iarl-actor-pair
COPY --chmod=0755 deploy/iarl-login.sh /usr/local/bin/iarl-login
COPY --chmod=0755 deploy/iarl-healthcheck.py /usr/local/bin/iarl-healthcheck
# the code, without dependencies (they are all in the layer above); the source is bind-mounted, not kept
RUN --mount=type=bind,target=/src,rw \
    pip install --no-deps --no-build-isolation --no-index /src \
    && rm -rf /root/.cache

# the caches: scenes, then G fitted on GATE_FRAMES frames (default 50000, as the paper)
ARG GATE_FRAMES=50000
RUN --mount=type=bind,source=deploy/build-caches.sh,target=/usr/local/bin/iarl-build-caches \
    --mount=type=cache,target=/var/cache/iarl-build \
    sh /usr/local/bin/iarl-build-caches /var/cache/iarl-build "${GATE_FRAMES}"

# non-root, numeric (Kubernetes runAsNonRoot can check it); /data and /secrets/<part> are where the named volumes
# mount (a new named volume copies its mount point's owner and mode: the secrets service, uid 10001, can write its
# volumes, and they are 0700)
RUN groupadd --system --gid 10001 iarl \
    && useradd --system --uid 10001 --gid 10001 --home-dir /home/iarl --create-home --shell /usr/sbin/nologin iarl \
    && mkdir -p /data/runs /data/spool \
    && chown -R 10001:10001 /opt/iarl/numba \
    && chown -R 10001:10001 /data \
    && mkdir -p /secrets/all /secrets/router /secrets/learner /secrets/evaluator /secrets/actors \
    && chown -R 10001:10001 /secrets \
    && chmod 0700 /secrets/all /secrets/router /secrets/learner /secrets/evaluator /secrets/actors
USER 10001:10001
WORKDIR /data
# every iarl process of the container that serves --metrics-port answers /metrics (the compose file sets the same)
HEALTHCHECK --interval=15s --timeout=5s --start-period=60s --retries=3 CMD ["iarl-healthcheck"]
# 7447: `iarl router`; 9100-9104: the services' /metrics (learner, evaluator, actor, expert, router)
EXPOSE 7447 9100 9101 9102 9103 9104
ENTRYPOINT ["iarl"]
CMD ["--help"]
