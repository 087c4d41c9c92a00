# One Dockerfile for every promptservo image: the router and the five services.
#
# Build from the repository root (the context), choosing the image with build arguments:
#   docker build -f deploy/Dockerfile --build-arg SERVICE=sim --build-arg EXTRA=sim \
#       -t promptservo/sim .
# SERVICE   what the image runs (PROMPTSERVO_SERVICE; the entrypoint's default command)
# EXTRA     the pyproject extra it installs (the router: `bus`, Zenoh only)
# PYTHON_IMAGE       the base (python:3.11-slim; deploy/docker-setup.sh builds local/python:3.11
#                    from Debian's packages where no registry can be reached)
# TORCH_REQUIREMENTS extra pip requirements installed first, the segmenter's torch pin: e.g.
#                    "torch==2.13.0+cpu torchvision==0.28.0" with those wheels in deploy/wheels/;
#                    empty: pip's default torch (CUDA on Linux, for a GPU host)
# HEALTHCHECK_URL    what the HEALTHCHECK asks (default: /healthz of the metrics port 9100)
# Only the segmenter's extra holds torch; the build stage checks that no other image has it.
# deploy/docker-compose.yml builds every image from here; tests/test_compose.py checks this file.

ARG PYTHON_IMAGE=python:3.11-slim

# ---- build: a virtual environment with one extra's dependencies, and the image's assets ------
FROM ${PYTHON_IMAGE} AS build
ARG SERVICE=composer
ARG EXTRA=composer
ARG ZENOH_VERSION=1.10.2
ARG TORCH_REQUIREMENTS=
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
COPY deploy/wheels/ /wheels/
# pyproject.toml alone resolves the extra, so this layer is rebuilt only when it changes. The
# project itself is not installed: its source is copied into the runtime stage, on PYTHONPATH.
# The segmenter's torchvision (open_clip needs it) is PyPI's CUDA build even on CPU torch:
# deploy/base/patch_torchvision.py makes it importable there (see that file).
COPY pyproject.toml README.md deploy/base/patch_torchvision.py ./
RUN python -m venv /opt/venv \
    && /opt/venv/bin/pip install --find-links /wheels ${TORCH_REQUIREMENTS} \
        "eclipse-zenoh==${ZENOH_VERSION}" ".[${EXTRA}]" \
    && /opt/venv/bin/pip uninstall -y promptservo \
    && if [ "${EXTRA}" = segmenter ]; then \
        /opt/venv/bin/python patch_torchvision.py \
        && /opt/venv/bin/python -c "import torch, open_clip; print('torch', torch.__version__)"; \
    else ! /opt/venv/bin/python -c "import torch" 2>/dev/null; fi
# The shipped model goes into the segmenter image only (the others get an empty folder).
COPY models/ /stage/models/
RUN if [ "${SERVICE}" != segmenter ]; then rm -rf /stage/models/*; fi

# ---- runtime ---------------------------------------------------------------------------------
FROM ${PYTHON_IMAGE}
ARG SERVICE=composer
ARG HEALTHCHECK_URL=
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONPATH=/app \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PROMPTSERVO_SERVICE=${SERVICE} \
    PROMPTSERVO_METRICS_PORT=9100 \
    PROMPTSERVO_HEALTHCHECK_URL=${HEALTHCHECK_URL}
RUN useradd --create-home --uid 10001 --user-group promptservo \
    && install -d -o promptservo -g promptservo /data
COPY --from=build /opt/venv /opt/venv
COPY --from=build /stage/models /app/models
COPY deploy/healthcheck.py /usr/local/bin/promptservo-healthcheck
COPY deploy/entrypoint.sh /usr/local/bin/promptservo-entrypoint
COPY services /app/services
USER promptservo
WORKDIR /data
# A generous start period: the segmenter loads its model first.
HEALTHCHECK --interval=10s --timeout=5s --start-period=90s --retries=3 \
    CMD ["python", "/usr/local/bin/promptservo-healthcheck"]
ENTRYPOINT ["/usr/local/bin/promptservo-entrypoint"]
CMD []
