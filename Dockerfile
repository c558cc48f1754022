# The yolo3d inference service (`yolo3d serve`: FastAPI + onnxruntime, torch-free) as an image.
#
#   docker build -t yolo3d .                      # target `cpu`, the default (the last stage)
#   docker build --target gpu -t yolo3d:gpu .     # target `gpu` (onnxruntime-gpu, CUDA 13, cuDNN 9)
#   docker run -p 8000:8000 yolo3d                # serves the bundled model on port 8000
#
# Both targets install the same way: docker/build-venv.sh builds a wheel of the project and a venv
# in /opt/yolo3d holding exactly the pinned docker/requirements-<target>.txt, then the wheel.
# tests/test_dockerfile.py parses this file and runs the `cpu` target's own steps (the same
# script, list and command) without a Docker engine. See docs/docker.md.
#
# With BuildKit (the default builder since Docker 23) `docker build .` builds only the `cpu` stage
# and the stages it copies from; the CUDA image is pulled only for `--target gpu`.

ARG PYTHON_IMAGE=python:3.11-slim-trixie
# onnxruntime-gpu 1.32 is built for CUDA 13.0 and cuDNN 9 (see docker/requirements-gpu.txt).
ARG CUDA_IMAGE=nvidia/cuda:13.0.1-cudnn-runtime-ubuntu24.04

# ---- the project's source: exactly what the wheel is built from --------------------------------
FROM scratch AS source
COPY pyproject.toml README.md /src/
COPY yolo3d/ /src/yolo3d/
COPY model/ /src/model/
COPY export/ /src/export/
COPY server/ /src/server/
COPY client/ /src/client/

# ---- cpu: the venv, built on the same Python image the service runs on --------------------------
FROM ${PYTHON_IMAGE} AS cpu-builder
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_ROOT_USER_ACTION=ignore
WORKDIR /build
COPY docker/build-venv.sh docker/requirements-build.txt docker/requirements-cpu.txt docker/
# the pinned dependencies first: a code change rebuilds only the layer below
RUN sh docker/build-venv.sh deps python3 docker/requirements-cpu.txt /opt/yolo3d
COPY --from=source /src/ src/
RUN sh docker/build-venv.sh project python3 src /opt/yolo3d

# ---- gpu: Python on the CUDA runtime image (Ubuntu 24.04's Python 3.12) -------------------------
FROM ${CUDA_IMAGE} AS gpu-base
ARG DEBIAN_FRONTEND=noninteractive
# Ubuntu's archive drops superseded patch releases, so version pins here would break the build
# within weeks; the Python packages, where it matters, are pinned in docker/requirements-gpu.txt.
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends python3.12 python3.12-venv \
    && rm -rf /var/lib/apt/lists/*

FROM gpu-base AS gpu-builder
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_ROOT_USER_ACTION=ignore
WORKDIR /build
COPY docker/build-venv.sh docker/requirements-build.txt docker/requirements-gpu.txt docker/
RUN sh docker/build-venv.sh deps python3.12 docker/requirements-gpu.txt /opt/yolo3d
COPY --from=source /src/ src/
RUN sh docker/build-venv.sh project python3.12 src /opt/yolo3d

FROM gpu-base AS gpu
RUN groupadd --system --gid 10001 yolo3d \
    && useradd --system --uid 10001 --gid 10001 --create-home --home-dir /home/yolo3d \
        --shell /usr/sbin/nologin yolo3d
COPY --from=gpu-builder /opt/yolo3d /opt/yolo3d
ENV PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    VIRTUAL_ENV=/opt/yolo3d \
    PATH=/opt/yolo3d/bin:$PATH \
    YOLO3D_HOST=0.0.0.0 \
    YOLO3D_PORT=8000
LABEL org.opencontainers.image.title="yolo3d (gpu)" \
      org.opencontainers.image.description="3D YOLO LiDAR detector service, onnxruntime-gpu (CUDA 13, cuDNN 9)" \
      org.opencontainers.image.licenses="MIT AND CC-BY-NC-SA-3.0"
USER 10001:10001
WORKDIR /home/yolo3d
EXPOSE 8000
# 200 once the model is loaded and warmed up; the port follows YOLO3D_PORT
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/readyz' % os.environ.get('YOLO3D_PORT', '8000'), timeout=4)"]
ENTRYPOINT ["yolo3d"]
CMD ["serve"]

# ---- cpu: the default target, so it is the last stage -------------------------------------------
FROM ${PYTHON_IMAGE} AS cpu
RUN groupadd --system --gid 10001 yolo3d \
    && useradd --system --uid 10001 --gid 10001 --create-home --home-dir /home/yolo3d \
        --shell /usr/sbin/nologin yolo3d
COPY --from=cpu-builder /opt/yolo3d /opt/yolo3d
ENV PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    VIRTUAL_ENV=/opt/yolo3d \
    PATH=/opt/yolo3d/bin:$PATH \
    YOLO3D_HOST=0.0.0.0 \
    YOLO3D_PORT=8000
LABEL org.opencontainers.image.title="yolo3d" \
      org.opencontainers.image.description="3D YOLO LiDAR detector service, onnxruntime-openvino on CPU" \
      org.opencontainers.image.licenses="MIT AND CC-BY-NC-SA-3.0"
USER 10001:10001
WORKDIR /home/yolo3d
EXPOSE 8000
# 200 once the model is loaded and warmed up; the port follows YOLO3D_PORT
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/readyz' % os.environ.get('YOLO3D_PORT', '8000'), timeout=4)"]
ENTRYPOINT ["yolo3d"]
CMD ["serve"]
