# syntax=docker/dockerfile:1
# The REST gateway: tasks, robots and services over HTTP, on the bus.
# Slim and without torch: only the `gateway` extra of pyproject.toml is installed.
# Build from the repository root (the context):
#   docker build -f services/gateway/Dockerfile -t promptservo/gateway .
# deploy/docker-compose.yml builds and runs it; tests/test_compose.py checks this file.

ARG PYTHON_IMAGE=python:3.11-slim

# ---- build: a virtual environment with the `gateway` extra's dependencies only ---------------
FROM ${PYTHON_IMAGE} AS build
ARG ZENOH_VERSION=1.10.2
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
# pyproject.toml alone resolves the extra, so this layer is rebuilt only when it changes. The
# project itself is not installed: its source is copied below and found on PYTHONPATH.
COPY pyproject.toml README.md ./
RUN python -m venv /opt/venv \
    && /opt/venv/bin/pip install "eclipse-zenoh==${ZENOH_VERSION}" ".[gateway]" \
    && /opt/venv/bin/pip uninstall -y promptservo \
    && ! /opt/venv/bin/python -c "import torch" 2>/dev/null

# ---- runtime ---------------------------------------------------------------------------------
FROM ${PYTHON_IMAGE}
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONPATH=/app \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PROMPTSERVO_GATEWAY_HOST=0.0.0.0 \
    PROMPTSERVO_GATEWAY_PORT=8000 \
    PROMPTSERVO_DB=/data/gateway.sqlite3
RUN useradd --create-home --uid 10001 --user-group promptservo \
    && install -d -o promptservo -g promptservo /data
COPY --from=build /opt/venv /opt/venv
COPY services /app/services
COPY deploy/healthcheck.py /usr/local/bin/promptservo-healthcheck
USER promptservo
WORKDIR /data
EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "/usr/local/bin/promptservo-healthcheck", "http://127.0.0.1:8000/healthz"]
ENTRYPOINT ["python", "-m", "services"]
CMD ["gateway", \
     "--mode", "client", "--connect", "tcp/router:7447", "--no-multicast", "--connect-wait", "60"]
