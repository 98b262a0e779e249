# syntax=docker/dockerfile:1
# hybrid-egomotion, CPU image: the batch service, stream workers and the CLI (docs/deployment.md).
#
#   docker build -f docker/Dockerfile -t egomotion:cpu .          # from the repository root
#   docker run --rm -p 8000:8000 -e EGOMOTION_API_KEYS=change-me egomotion:cpu
#       (all in one: API + embedded zenoh router on the container's loopback + one worker; vehicles from other
#        machines go through docker/compose.yaml's router, which speaks TLS with client certificates and an ACL)
#
# torch is pinned (==2.13.0) and comes from the PyTorch CPU wheel index: PyPI's default Linux wheel of torch
# is the CUDA build and pulls several GB of nvidia-* wheels. The build fails if a CUDA torch got in anyway.
# Build arguments say where things come from (docs/deployment.md, "Building and running the images"):
#   PYTHON_IMAGE      the base of both stages: Debian bookworm (Python 3.11) with python3, python3-venv,
#                     ca-certificates and useradd, e.g. python:3.11-slim-bookworm or a local mmdebstrap image
#   TORCH_INDEX_URL   the index of the CPU torch wheel (behind a mirror: your mirror of the CPU index)
#   TORCH_FIND_LINKS  instead of that index: a folder or page of wheels holding the CPU torch wheel, e.g. a host
#                     folder mounted into the build (buildah bud -v /srv/wheels:/wheels:ro --build-arg
#                     TORCH_FIND_LINKS=/wheels); torch itself then comes from there only, its dependencies
#                     from PIP_INDEX_URL
#   PIP_INDEX_URL     the index of everything else (default PyPI)
#   PIP_CERT          the CA bundle pip trusts (behind a TLS-intercepting proxy: its bundle, mounted into the build)
# scripts/build-images.sh builds the image with podman/buildah and runs it.

ARG PYTHON_IMAGE=python:3.11-slim-bookworm

# ---- build: a virtual environment with the project and its dependencies --------------------------------------------
FROM ${PYTHON_IMAGE} AS build
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ARG TORCH_FIND_LINKS=""
ARG TORCH_VERSION=2.13.0
# pip reads these as its own settings (PIP_*) in every RUN of this stage; none of them reaches the runtime stage.
ARG PIP_INDEX_URL=https://pypi.org/simple
ARG PIP_CERT=/etc/ssl/certs/ca-certificates.crt
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_NO_CACHE_DIR=1 \
    PYTHONDONTWRITEBYTECODE=1
RUN python3 -m venv /opt/venv
ENV PATH="/opt/venv/bin:${PATH}"
WORKDIR /src

# CPU torch first, from its own index (or wheel folder), so that nothing below can resolve torch to a CUDA build.
RUN if [ -n "${TORCH_FIND_LINKS}" ]; then \
        pip install --no-cache-dir --no-index --no-deps --find-links "${TORCH_FIND_LINKS}" "torch==${TORCH_VERSION}" \
        && pip install --no-cache-dir "torch==${TORCH_VERSION}"; \
    else \
        pip install --no-cache-dir --index-url "${TORCH_INDEX_URL}" "torch==${TORCH_VERSION}"; \
    fi

# The dependencies as a layer of their own: it is rebuilt only when pyproject.toml changes.
# EXTRAS: optional dependency groups of pyproject.toml to add, comma-separated (e.g. ray for the Ray executor).
ARG EXTRAS=""
COPY pyproject.toml README.md ./
RUN python -c "import os, tomllib; p = tomllib.load(open('pyproject.toml', 'rb'))['project']; \
extras = [e for e in os.environ.get('EXTRAS', '').split(',') if e.strip()]; \
print('\n'.join(p['dependencies'] + [d for e in extras for d in p['optional-dependencies'][e.strip()]]))" \
        > /tmp/requirements.txt \
 && pip install --no-cache-dir -r /tmp/requirements.txt

COPY egomotion ./egomotion
COPY service ./service
COPY worker ./worker
COPY clients ./clients
RUN pip install --no-cache-dir --no-deps . \
 && python -c "import torch, sys; sys.exit(f'CUDA torch in a CPU image: {torch.version.cuda}' if torch.version.cuda else 0)" \
 && egomotion --help > /dev/null

# ---- runtime: the environment, a non-root user, nothing else ------------------------------------------------------
FROM ${PYTHON_IMAGE} AS runtime
LABEL org.opencontainers.image.title="hybrid-egomotion" \
      org.opencontainers.image.description="Stereo egomotion: batch service, zenoh stream worker and CLI (CPU)" \
      org.opencontainers.image.licenses="Apache-2.0"
# uid/gid 10001: a fixed number, so that USER below (and host-side ownership of bind mounts) can rely on it
RUN groupadd --system --gid 10001 egomotion \
 && useradd --system --no-log-init --uid 10001 --gid egomotion --home-dir /var/lib/egomotion \
        --shell /usr/sbin/nologin egomotion \
 && mkdir -p /var/lib/egomotion/db /var/lib/egomotion/results /data /models \
 && chown -R egomotion:egomotion /var/lib/egomotion

COPY --from=build /opt/venv /opt/venv
COPY --chmod=0755 docker/healthcheck.py /usr/local/bin/egomotion-healthcheck

# Container defaults; every one is a setting of docs/configuration.md and can be overridden with -e.
ENV PATH="/opt/venv/bin:${PATH}" \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    MPLCONFIGDIR=/tmp/matplotlib \
    EGOMOTION_LOG_JSON=true \
    EGOMOTION_HOST=0.0.0.0 \
    EGOMOTION_PORT=8000 \
    EGOMOTION_STATE_DIR=/var/lib/egomotion \
    EGOMOTION_DATABASE_URL=sqlite:////var/lib/egomotion/db/jobs.sqlite3 \
    EGOMOTION_RESULTS_DIR=/var/lib/egomotion/results

USER 10001:10001
WORKDIR /var/lib/egomotion
EXPOSE 8000

# /readyz of the API by default: with `egomotion serve` it fails while no embedded stream worker serves (its
# processing loop stalled, it is being restarted), where /healthz would only say that the process answers.
# A worker container checks its zenoh token and heartbeat instead (compose.yaml: egomotion-healthcheck worker).
HEALTHCHECK --interval=30s --timeout=10s --start-period=60s --retries=3 CMD ["egomotion-healthcheck", "http"]

# All in one (API + embedded zenoh router + a worker); host and port come from EGOMOTION_HOST / EGOMOTION_PORT.
# The embedded router listens on the container's loopback only (tcp/127.0.0.1:7447, no TLS, no ACL): never
# publish it; a router for vehicles is the secure one of docker/compose.yaml (docs/deployment.md).
CMD ["egomotion", "serve"]
