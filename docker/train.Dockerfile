# syntax=docker/dockerfile:1.7
# Image of the trainer: `torchrun ... -m training.train ARGS`, one worker per GPU by default.
#
# Build from the repository root:
#   GPU (default): docker build -f docker/train.Dockerfile -t fcgf6d/pose-train:gpu .
#   CPU:           docker build -f docker/train.Dockerfile -t fcgf6d/pose-train:cpu \
#                    --build-arg BASE_IMAGE=ubuntu:24.04 \
#                    --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cpu .
# Run (one node, all its GPUs; writes a run folder, which docs/training.md's recipe calibrates and publishes):
#   docker run --gpus all -v "$PWD/data:/workspace/data:ro" -v runs:/workspace/runs fcgf6d/pose-train:gpu \
#     --config training/configs/demo.yaml --run-dir runs/demo
# Onboarding (meshes in, a calibrated version in the store at /models; docs/own_objects.md):
#   docker run --gpus all --entrypoint python -v models:/models -v "$PWD/data:/workspace/data:ro" fcgf6d/pose-train:gpu \
#     -m training.onboard --models data/hope/models --name hope --store /models --work runs/onboard --promote production
# Several nodes: the same NNODES, RDZV_ENDPOINT=host:port and RDZV_ID on every node (c10d
# rendezvous, so no NODE_RANK) (see docker/train-entrypoint.sh and docs/deploy.md).
#
# Same base images, wheels and pins as docker/service.Dockerfile (see the notes there).

ARG BASE_IMAGE=nvidia/cuda:13.0.0-base-ubuntu24.04

# ---------------------------------------------------------------------------------------------
FROM ${BASE_IMAGE} AS builder
ARG TORCH_INDEX=""
ENV DEBIAN_FRONTEND=noninteractive \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PATH=/opt/venv/bin:$PATH
SHELL ["/bin/bash", "-o", "pipefail", "-c"]
RUN apt-get update \
    && apt-get install -y --no-install-recommends python3 python3-venv \
    && rm -rf /var/lib/apt/lists/* \
    && python3 -m venv /opt/venv

COPY docker/constraints.txt /tmp/constraints.txt
RUN --mount=type=cache,target=/root/.cache/pip \
    if [[ -n "${TORCH_INDEX}" ]]; then \
        pip install --index-url "${TORCH_INDEX}" -c /tmp/constraints.txt torch; \
    else \
        pip install -c /tmp/constraints.txt torch; \
    fi \
    && pip install -c /tmp/constraints.txt open3d

# Every other package at the version of docker/requirements.lock.
COPY docker/requirements.lock /tmp/requirements.lock
COPY pyproject.toml README.md /src/
COPY fcgf6d /src/fcgf6d
COPY model_store /src/model_store
COPY training /src/training
RUN --mount=type=cache,target=/root/.cache/pip \
    pip install -c /tmp/constraints.txt -c /tmp/requirements.lock '/src[train]'

# ---------------------------------------------------------------------------------------------
FROM ${BASE_IMAGE} AS runtime
ENV DEBIAN_FRONTEND=noninteractive
# python3 for the venv's interpreter; the rest is what open3d's shared libraries link against.
RUN apt-get update \
    && apt-get install -y --no-install-recommends python3 libgl1 libegl1 libusb-1.0-0 libgomp1 \
    && rm -rf /var/lib/apt/lists/* \
    && groupadd --system --gid 10001 pose \
    && useradd --system --uid 10001 --gid pose --home-dir /home/pose --create-home --shell /usr/sbin/nologin pose \
    && mkdir -p /workspace/data /workspace/runs /models \
    && chown pose:pose /workspace /workspace/runs /models

COPY --from=builder /opt/venv /opt/venv
# Fails the build here, not at start-up, when a shared library is missing from this stage.
RUN /opt/venv/bin/python -c "import torch, open3d, fcgf6d, model_store, training.train, training.onboard; print('torch', torch.__version__, 'open3d', open3d.__version__)"
COPY --chmod=0755 docker/train-entrypoint.sh /usr/local/bin/train-entrypoint
# /workspace mirrors the repository root, so config paths such as training/configs/demo.yaml and
# the data/ and runs/ folders they name resolve as they do in a checkout.
COPY --chown=pose:pose training/configs /workspace/training/configs

ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    POSE_MODEL_STORE=/models

USER 10001:10001
WORKDIR /workspace
# torchrun forwards SIGTERM to its workers.
STOPSIGNAL SIGTERM
ENTRYPOINT ["/usr/local/bin/train-entrypoint"]
CMD ["--config", "training/configs/demo.yaml", "--run-dir", "runs/demo"]
