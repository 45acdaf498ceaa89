# syntax=docker/dockerfile:1
# The iarl image: every iarl service (learner, actor + expert, evaluator, iarl router) and tool, one `iarl` verb
# per container. Build from the repository root (the compose file does this for you):
#
#   docker build -f deploy/Dockerfile -t iarl:0.1.0 .
#
# CPU torch by default. CUDA variant: point TORCH_INDEX_URL at a CUDA index of PyTorch, e.g.
#   docker build -f deploy/Dockerfile --build-arg TORCH_INDEX_URL=https://download.pytorch.org/whl/cu128 -t iarl:0.1.0-cuda .
# (or https://pypi.org/simple, whose Linux torch wheel is a CUDA build); the wheels bring their own CUDA
# runtime, the host needs only the NVIDIA driver and the container toolkit. See deploy/README.md.
#
# The caches the services need at first use (the 100 scenes and the default gate model G) are built here, into
# IARL_CACHE=/opt/iarl/cache, so that no container fits G at start-up (a minute of CPU each, and N scaled actors
# would race to write the same file). The cache is part of the image: read-only, the same for every replica.

ARG PYTHON_IMAGE=python:3.11.11-slim-bookworm

# --- build: a virtual environment with iarl and its pinned dependencies -----------------------------------
FROM ${PYTHON_IMAGE} AS build
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
# a compiler, in case a pinned package has no wheel for this platform; it stays in this stage only
RUN apt-get update \
    && apt-get install -y --no-install-recommends build-essential \
    && rm -rf /var/lib/apt/lists/*
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
WORKDIR /src
# dependencies first (constraints.txt pins every one, torch==2.13.0 included), so code edits rebuild fast
COPY constraints.txt pyproject.toml README.md ./
COPY iarl ./iarl
COPY services ./services
RUN pip install -c constraints.txt --extra-index-url "${TORCH_INDEX_URL}" .

# --- runtime -----------------------------------------------------------------------------------------------
FROM ${PYTHON_IMAGE}
ARG GATE_FRAMES=50000
LABEL org.opencontainers.image.title="iarl" \
      org.opencontainers.image.description="Intervention Aided Reinforcement Learning over Zenoh" \
      org.opencontainers.image.licenses="Apache-2.0"
RUN apt-get update \
    && apt-get install -y --no-install-recommends libgomp1 libstdc++6 \
    && rm -rf /var/lib/apt/lists/*
COPY --from=build /opt/venv /opt/venv
COPY deploy/iarl-actor-pair.sh /usr/local/bin/iarl-actor-pair
RUN chmod 0755 /usr/local/bin/iarl-actor-pair
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    OMP_NUM_THREADS=1 \
    IARL_CACHE=/opt/iarl/cache

# the caches: scenes, then G fitted on GATE_FRAMES frames (default 50000, as the paper)
RUN iarl scenarios \
    && iarl gate fit --frames "${GATE_FRAMES}" \
    && chmod -R a+rX /opt/iarl/cache

# non-root; /data is where the named volumes mount (a new named volume copies this folder's owner)
RUN groupadd --system --gid 10001 iarl \
    && useradd --system --uid 10001 --gid iarl --home-dir /home/iarl --create-home --shell /usr/sbin/nologin iarl \
    && mkdir -p /data \
    && chown iarl:iarl /data
USER iarl:iarl
WORKDIR /data
# 7447: `iarl router` (for hosts without the official router image); 9100-9103: the services' /metrics
EXPOSE 7447 9100 9101 9102 9103
ENTRYPOINT ["iarl"]
CMD ["--help"]
