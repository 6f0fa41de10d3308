# syntax=docker/dockerfile:1.7
#
# FlowPolicy serving image: `fp-serve` as entry point, `sim_worker` and the other console scripts
# inside too. Two targets, built from the repository root:
#
#   docker build -f deploy/Dockerfile --target cpu  -t flowpolicy-serving:cpu  .
#   docker build -f deploy/Dockerfile --target cuda -t flowpolicy-serving:cuda .
#
# Checkpoints are read from /models: mount them (`-v $PWD/runs:/models:ro`) or bake them into a
# derived image (`FROM flowpolicy-serving:cpu` + `COPY door-open.pt /models/`), see docs/deploy.md.
# The install steps are the ones CI runs (scripts/install.sh, run by .ci/run); tests/deploy/test_dockerfile.py keeps them equal.

ARG PYTHON_VERSION=3.11

# ---- base: Python, headless rendering libraries, an unprivileged user -------------------------------
FROM python:${PYTHON_VERSION}-slim-bookworm AS base
# MuJoCo reads MUJOCO_GL at import: EGL (Mesa llvmpipe, no display) for the sim workers. Caches go
# to /tmp, the one writable path when Kubernetes mounts the root file system read-only.
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MUJOCO_GL=egl \
    MPLCONFIGDIR=/tmp/matplotlib \
    XDG_CACHE_HOME=/tmp/.cache
# The same rendering packages CI installs; Mesa's EGL/OSMesa work without a GPU or X server.
RUN apt-get update \
    && apt-get install -y --no-install-recommends libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6 \
    && rm -rf /var/lib/apt/lists/*
# A fixed numeric uid so Kubernetes `runAsNonRoot` can verify it without reading /etc/passwd.
RUN groupadd --gid 10001 flowpolicy \
    && useradd --uid 10001 --gid 10001 --create-home --home-dir /home/flowpolicy flowpolicy \
    && mkdir -p /models && chmod 0755 /models

# ---- torch: the only dependency that differs between the targets ------------------------------------
# CPU: the CPU-only wheel (the default Linux wheel on PyPI bundles CUDA libraries: ~4 GB more).
FROM base AS torch-cpu
RUN --mount=type=cache,target=/root/.cache/pip \
    pip install --index-url https://download.pytorch.org/whl/cpu torch==2.13.0

# CUDA: the PyPI wheel ships its CUDA runtime as pip packages; the host needs only the NVIDIA driver
# and the container toolkit, which reads the two variables below.
FROM base AS torch-cuda
ENV NVIDIA_VISIBLE_DEVICES=all \
    NVIDIA_DRIVER_CAPABILITIES=compute,utility
RUN --mount=type=cache,target=/root/.cache/pip \
    pip install torch==2.13.0

# ---- the project, on top of either torch ------------------------------------------------------------
# The two final stages are the same lines on different parents (a test checks they stay equal).
FROM torch-cuda AS cuda
WORKDIR /src
COPY pyproject.toml README.md ./
COPY flowpolicy_ns ./flowpolicy_ns
COPY policy ./policy
COPY server ./server
COPY client ./client
COPY sim_worker ./sim_worker
COPY bench ./bench
COPY cli ./cli
COPY proto ./proto
RUN --mount=type=cache,target=/root/.cache/pip \
    pip install ".[lowp]" && rm -rf /src
WORKDIR /home/flowpolicy
USER 10001:10001
EXPOSE 50051 9090 7447
# Probes the standard grpc.health.v1 service (open even with --auth-token-file). Set FP_HEALTH_ADDR
# when fp-serve listens on another port. Plain-text only: with --tls-cert use the orchestrator's probe.
HEALTHCHECK --interval=10s --timeout=5s --start-period=120s --retries=3 \
    CMD ["python", "-c", "import os,sys,grpc; from grpc_health.v1 import health_pb2 as h, health_pb2_grpc as g; r=g.HealthStub(grpc.insecure_channel(os.environ.get('FP_HEALTH_ADDR','127.0.0.1:50051'))).Check(h.HealthCheckRequest(service=''), timeout=3); sys.exit(0 if r.status==h.HealthCheckResponse.SERVING else 1)"]
ENTRYPOINT ["fp-serve", "--host", "0.0.0.0", "--port", "50051", "--metrics-port", "9090"]
CMD ["--ckpt", "/models/model.pt"]

FROM torch-cpu AS cpu
WORKDIR /src
COPY pyproject.toml README.md ./
COPY flowpolicy_ns ./flowpolicy_ns
COPY policy ./policy
COPY server ./server
COPY client ./client
COPY sim_worker ./sim_worker
COPY bench ./bench
COPY cli ./cli
COPY proto ./proto
RUN --mount=type=cache,target=/root/.cache/pip \
    pip install ".[lowp]" && rm -rf /src
WORKDIR /home/flowpolicy
USER 10001:10001
EXPOSE 50051 9090 7447
# Probes the standard grpc.health.v1 service (open even with --auth-token-file). Set FP_HEALTH_ADDR
# when fp-serve listens on another port. Plain-text only: with --tls-cert use the orchestrator's probe.
HEALTHCHECK --interval=10s --timeout=5s --start-period=120s --retries=3 \
    CMD ["python", "-c", "import os,sys,grpc; from grpc_health.v1 import health_pb2 as h, health_pb2_grpc as g; r=g.HealthStub(grpc.insecure_channel(os.environ.get('FP_HEALTH_ADDR','127.0.0.1:50051'))).Check(h.HealthCheckRequest(service=''), timeout=3); sys.exit(0 if r.status==h.HealthCheckResponse.SERVING else 1)"]
ENTRYPOINT ["fp-serve", "--host", "0.0.0.0", "--port", "50051", "--metrics-port", "9090"]
CMD ["--ckpt", "/models/model.pt"]
