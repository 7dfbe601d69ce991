# syntax=docker/dockerfile:1.7
# Image of the pose service (`python -m service`), with the served version of the bundled store at /models.
#
# Build from the repository root:
#   GPU (default): docker build -f docker/service.Dockerfile -t fcgf6d/pose-service:gpu .
#   CPU:           docker build -f docker/service.Dockerfile -t fcgf6d/pose-service:cpu \
#                    --build-arg BASE_IMAGE=ubuntu:24.04 \
#                    --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cpu .
#
# The torch wheel from PyPI carries its own CUDA runtime, cuDNN and cuBLAS, so the GPU base is the
# small `base` flavour of nvidia/cuda: it gives the NVIDIA container runtime settings and the
# driver requirement check; a cudnn-runtime base would ship a second copy of those libraries.
# Its CUDA major version must match the wheel's (torch 2.13 on PyPI is built for CUDA 13).
# Versions of torch and open3d come from docker/constraints.txt only.

ARG BASE_IMAGE=nvidia/cuda:13.0.0-base-ubuntu24.04

# ---------------------------------------------------------------------------------------------
FROM ${BASE_IMAGE} AS builder
# Empty: PyPI. A PyTorch wheel index (e.g. https://download.pytorch.org/whl/cpu) otherwise.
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
# The two big wheels first, in a layer that changes only with constraints.txt.
RUN --mount=type=cache,target=/root/.cache/pip \
    if [[ -n "${TORCH_INDEX}" ]]; then \
        pip install --index-url "${TORCH_INDEX}" -c /tmp/constraints.txt torch; \
    else \
        pip install -c /tmp/constraints.txt torch; \
    fi \
    && pip install -c /tmp/constraints.txt open3d

# The service needs fcgf6d, model_store and service (with boto3 for s3:// stores); training stays out.
# Every other package at the version of docker/requirements.lock.
COPY docker/requirements.lock /tmp/requirements.lock
COPY pyproject.toml README.md /src/
COPY fcgf6d /src/fcgf6d
COPY model_store /src/model_store
COPY service /src/service
RUN --mount=type=cache,target=/root/.cache/pip \
    pip install -c /tmp/constraints.txt -c /tmp/requirements.lock '/src[serve,icp,s3]'

# The image holds only the version it serves: copy that one (and the aliases pointing at it) out of
# the bundled store, verifying every file; the runtime stage takes the picked store alone.
ARG SERVED_MODEL=lmo@production
COPY model_store/bundled /tmp/bundled
RUN python -m model_store copy /tmp/bundled /picked/model_store/bundled --ref "${SERVED_MODEL}" \
    && rm -rf /tmp/bundled

# ---------------------------------------------------------------------------------------------
FROM ${BASE_IMAGE} AS runtime
ENV DEBIAN_FRONTEND=noninteractive
# python3 for the venv's interpreter; libgl1, libegl1, libusb-1.0-0, libgomp1: what open3d's
# shared libraries link against (checked with ldd) and the wheels do not bundle.
RUN apt-get update \
    && apt-get install -y --no-install-recommends python3 libgl1 libegl1 libusb-1.0-0 libgomp1 \
    && rm -rf /var/lib/apt/lists/* \
    && groupadd --system --gid 10001 pose \
    && useradd --system --uid 10001 --gid pose --home-dir /home/pose --create-home --shell /usr/sbin/nologin pose

COPY --from=builder /opt/venv /opt/venv
# Fails the build here, not at start-up, when a shared library is missing from this stage.
RUN /opt/venv/bin/python -c "import torch, open3d, fcgf6d, model_store, service.app; print('torch', torch.__version__, 'open3d', open3d.__version__)"
# The served version of the bundled model store; a volume mounted at /models replaces it.
COPY --from=builder --chown=pose:pose /picked/model_store/bundled /models

ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    POSE_MODEL_STORE=/models \
    POSE_MODEL=lmo@production \
    POSE_DEVICE=auto

USER 10001:10001
WORKDIR /home/pose
EXPOSE 8000
# Liveness only (/healthz); readiness for load balancers is /readyz. The start period covers
# loading, verifying and warming up the model.
HEALTHCHECK --interval=15s --timeout=5s --start-period=120s --retries=3 \
    CMD ["python", "-c", "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4).status == 200 else 1)"]
# SIGTERM starts the graceful shutdown (in-flight requests finish within POSE_SHUTDOWN_GRACE_S);
# give the container more than that before SIGKILL (compose: stop_grace_period).
STOPSIGNAL SIGTERM
# Exec form: python is PID 1 and receives the signal itself.
CMD ["python", "-m", "service", "--host", "0.0.0.0", "--port", "8000"]
