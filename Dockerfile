# zenrl: one image for every service (router, api, learner, evaluator, actor); the service is the
# argument, e.g. `docker run zenrl:latest router`. deploy/docker-compose.yml runs them all.
#
#   docker build -t zenrl:latest .

# --- The dashboard's chart library, from the npm registry at a pinned version (never a CDN) ---
FROM node:22-slim AS vendor
WORKDIR /build
RUN npm install --no-audit --no-fund --no-save uplot@1.6.32

# --- The image ---
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_ROOT_USER_ACTION=ignore

# torch first, pinned, from the CPU-only index: never a CUDA build. PyPI's Linux torch wheel pulls
# gigabytes of CUDA libraries that no zenrl service uses. Once 2.13.0+cpu is installed, the
# `torch==2.13.0` in pyproject.toml is already satisfied (a local "+cpu" label matches it), so
# `pip install .` below leaves it alone.
RUN pip install --index-url https://download.pytorch.org/whl/cpu torch==2.13.0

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
RUN pip install ".${ZENRL_EXTRAS:+[${ZENRL_EXTRAS}]}" \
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
