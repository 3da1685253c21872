# syntax=docker/dockerfile:1
#
# The SplatPose inspection service, CPU image.
#
#   docker build -t splatpose .
#   docker run --rm -p 8000:8000 -v splatpose-data:/var/lib/splatpose splatpose
#   splatpose demo --url http://127.0.0.1:8000          # from the host, or:
#   docker exec <container> splatpose demo --url http://127.0.0.1:8000
#
# GPU host: build from the CUDA runtime image that matches a CUDA torch wheel, and run with
# the GPU and the device setting:
#
#   docker build -t splatpose:cuda \
#     --build-arg BASE_IMAGE=nvidia/cuda:12.8.1-cudnn-runtime-ubuntu24.04 \
#     --build-arg TORCH_INDEX_URL=https://download.pytorch.org/whl/cu128 .
#   docker run --rm --gpus all -e SPLATPOSE_DEVICE=cuda -p 8000:8000 splatpose:cuda
#
# (add `pip install gsplat` for the CUDA rasterizer backend; without it the pure PyTorch
# rasterizer runs on the GPU too).

ARG BASE_IMAGE=python:3.12-slim-bookworm
FROM ${BASE_IMAGE}

ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu

ENV PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    VIRTUAL_ENV=/opt/venv \
    PATH=/opt/venv/bin:$PATH

# python3 + venv where the base image lacks them (the CUDA images); the shared libraries
# OpenCV's headless wheel still links against.
RUN set -eux; \
    apt-get update; \
    if ! python3 -m venv --help >/dev/null 2>&1; then \
        apt-get install -y --no-install-recommends python3 python3-venv; \
    fi; \
    apt-get install -y --no-install-recommends libglib2.0-0 libgomp1; \
    rm -rf /var/lib/apt/lists/*; \
    python3 -m venv "$VIRTUAL_ENV"; \
    pip install --upgrade pip

# torch first, from the PyTorch index (the CPU wheel by default: an unpinned torch from
# PyPI would pull a multi-GB CUDA build), so the project's own install finds it satisfied.
RUN pip install "torch==${TORCH_VERSION}" --index-url "${TORCH_INDEX_URL}"

WORKDIR /app
COPY pyproject.toml constraints.txt README.md* ./
COPY core ./core
COPY service ./service
COPY cli ./cli
COPY openapi ./openapi
# every other dependency at the version the project was tested with (constraints.txt)
RUN pip install -c constraints.txt ".[distributed]" \
    && python -c "import core, cli.main, service.main, celery, cv2, kornia, torch; print(torch.__version__)"

RUN useradd --system --uid 10001 --home-dir /var/lib/splatpose splatpose \
    && mkdir -p /var/lib/splatpose/models /var/lib/splatpose/jobs \
    && chown -R splatpose /var/lib/splatpose
USER splatpose

ENV SPLATPOSE_HOST=0.0.0.0 \
    SPLATPOSE_PORT=8000 \
    SPLATPOSE_MODEL_DIR=/var/lib/splatpose/models \
    SPLATPOSE_JOB_DIR=/var/lib/splatpose/jobs \
    SPLATPOSE_DEVICE=cpu
VOLUME ["/var/lib/splatpose"]
EXPOSE 8000

HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD python -c "import sys, urllib.request; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/v2/health/live', timeout=4).status == 200 else 1)"

# Two roles from one image. `splatpose serve` (the default): the API; with the embedded
# default (SPLATPOSE_JOB_ENGINE=local) it also runs the training jobs in processes it
# spawns. Scaled out (compose.yaml): API replicas with SPLATPOSE_JOB_ENGINE=celery, and
# training workers started with `splatpose worker`; scale with containers, not uvicorn
# workers.
CMD ["splatpose", "serve"]
