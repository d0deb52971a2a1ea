# zenrl: one image for every service (router, api, learner, evaluator, actor); the service is the
# argument, e.g. `docker run zenrl:latest router`. deploy/docker-compose.yml runs them all.
#
#   docker build -t zenrl:latest .
#
# Where no image registry is reachable (deploy/README.md, "Building the image"):
#   sh deploy/build-base-image.sh          # localhost/zenrl-base:bookworm, from Debian's packages
#   cp torch-2.13.0+cpu-*.whl deploy/wheels/
#   podman build --build-arg BASE_IMAGE=localhost/zenrl-base:bookworm \
#                --build-arg NODE_IMAGE=localhost/zenrl-base:bookworm -t zenrl:latest .
#
# The torch step bind-mounts deploy/wheels (RUN --mount): BuildKit, which Docker 23 and later,
# `docker compose` and podman use; Docker 20.10 (Debian 12's docker.io) needs DOCKER_BUILDKIT=1.
ARG BASE_IMAGE=python:3.11-slim
ARG NODE_IMAGE=node:22-slim

# --- The dashboard's chart library, from the npm registry at a pinned version (never a CDN) ---
FROM ${NODE_IMAGE} AS vendor
# An image without npm (the local Debian base) takes Debian's. The system trust store is npm's
# too where there is one, so a base that trusts a proxy's CA reaches the registry through it.
RUN command -v npm >/dev/null 2>&1 \
 || (apt-get update -qq \
     && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends npm >/dev/null \
     && rm -rf /var/lib/apt/lists/*)
WORKDIR /build
RUN if [ -f /etc/ssl/certs/ca-certificates.crt ]; then \
      export NODE_EXTRA_CA_CERTS=/etc/ssl/certs/ca-certificates.crt; fi \
 && npm install --no-audit --no-fund --no-save uplot@1.6.32

# --- The image ---
FROM ${BASE_IMAGE}

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_ROOT_USER_ACTION=ignore

# zenrl lives in its own venv: a Debian base's python3 refuses system-wide pip installs (PEP 668),
# and the official base is happy either way. `python` and `zenrl` on PATH are the venv's.
RUN python3 -m venv /opt/zenrl
ENV PATH=/opt/zenrl/bin:$PATH

# torch first, pinned, CPU only: never a CUDA build (PyPI's Linux torch wheel pulls gigabytes of
# CUDA libraries that no zenrl service uses). From the CPU index by default; from a wheel in
# deploy/wheels/ where one is there (bind-mounted, so it adds nothing to the image). Once
# 2.13.0+cpu is installed, pyproject's `torch==2.13.0` is satisfied (a local "+cpu" label matches
# it), so `pip install .` below leaves it alone. pip trusts the system store, as npm does above.
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
RUN --mount=type=bind,source=deploy/wheels,target=/wheels \
    if [ -f /etc/ssl/certs/ca-certificates.crt ]; then \
      export PIP_CERT=/etc/ssl/certs/ca-certificates.crt; fi \
 && if ls /wheels/torch-2.13.0+cpu-*.whl >/dev/null 2>&1; then \
      pip install --find-links /wheels torch==2.13.0+cpu; \
    else \
      pip install --index-url ${TORCH_INDEX_URL} torch==2.13.0; \
    fi

# Install from a throwaway copy of the source: only the installed package is left, so neither
# `zenrl` nor `python -c` run in /app can import a stray source tree instead.
WORKDIR /src
COPY pyproject.toml ./
COPY shared ./shared
COPY services ./services
COPY studies ./studies
# The API serves services/api/static/ from its installed package, so the vendor files go into the
# source tree before the install (pyproject's package-data must list static/vendor/*).
COPY --from=vendor /build/node_modules/uplot/dist/uPlot.iife.min.js \
                   /build/node_modules/uplot/dist/uPlot.min.css \
                   ./services/api/static/vendor/
# ZENRL_EXTRAS=ray: the image for a Ray cluster (deploy/ray/raycluster.yaml).
ARG ZENRL_EXTRAS=
# Fail the build, rather than ship a dashboard without charts, when the vendor files did not make
# it into the installed package.
RUN if [ -f /etc/ssl/certs/ca-certificates.crt ]; then \
      export PIP_CERT=/etc/ssl/certs/ca-certificates.crt; fi \
 && pip install ".${ZENRL_EXTRAS:+[${ZENRL_EXTRAS}]}" \
 && cd / \
 && python -c "import importlib.resources as r, sys; \
vendor = r.files('services.api') / 'static' / 'vendor'; \
missing = [n for n in ('uPlot.iife.min.js', 'uPlot.min.css') if not (vendor / n).is_file()]; \
sys.exit(f'not installed: static/vendor/{missing}' if missing else 0)" \
 && rm -rf /src

RUN useradd --system --uid 10001 --user-group --create-home --home-dir /home/zenrl zenrl \
 && mkdir -p /app/var \
 && chown zenrl:zenrl /app/var

WORKDIR /app
COPY experiments ./experiments

# Containers do not share /dev/shm, so zenoh's shared memory is off unless a run turns it on.
ENV ZENRL_SHM=false
# Checkpoints and the SQLite store. Created above owned by zenrl, so a new named volume mounted
# here starts out writable by the service.
ENV ZENRL_VAR_DIR=/app/var
VOLUME /app/var

USER zenrl
# 7447: zenoh (router), 8642: API and dashboard.
EXPOSE 7447 8642
ENTRYPOINT ["zenrl"]
