# syntax=docker/dockerfile:1
# The sim service: simulated arms with eye-in-hand cameras on the bus.
# Slim and without torch: only the `sim` extra of pyproject.toml is installed.
# Build from the repository root (the context):
#   docker build -f services/sim/Dockerfile -t promptservo/sim .
# deploy/docker-compose.yml builds and runs it; tests/test_compose.py checks this file.

ARG PYTHON_IMAGE=python:3.11-slim

# ---- build: a virtual environment with the `sim` extra's dependencies only -------------------
FROM ${PYTHON_IMAGE} AS build
ARG ZENOH_VERSION=1.10.2
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
# pyproject.toml alone resolves the extra, so this layer is rebuilt only when it changes. The
# project itself is not installed: its source is copied below and found on PYTHONPATH.
COPY pyproject.toml README.md ./
RUN python -m venv /opt/venv \
    && /opt/venv/bin/pip install "eclipse-zenoh==${ZENOH_VERSION}" ".[sim]" \
    && /opt/venv/bin/pip uninstall -y promptservo \
    && ! /opt/venv/bin/python -c "import torch" 2>/dev/null

# ---- runtime ---------------------------------------------------------------------------------
FROM ${PYTHON_IMAGE}
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONPATH=/app \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PROMPTSERVO_METRICS_PORT=9100
RUN useradd --create-home --uid 10001 --user-group promptservo \
    && install -d -o promptservo -g promptservo /data
COPY --from=build /opt/venv /opt/venv
COPY services /app/services
COPY deploy/healthcheck.py /usr/local/bin/promptservo-healthcheck
USER promptservo
WORKDIR /data
EXPOSE 9100
HEALTHCHECK --interval=10s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "/usr/local/bin/promptservo-healthcheck"]
ENTRYPOINT ["python", "-m", "services"]
CMD ["sim", "serve", "--out", "/data/sim", \
     "--mode", "client", "--connect", "tcp/router:7447", "--no-multicast", "--connect-wait", "60"]
