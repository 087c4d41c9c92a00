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
#                    "torch==2.13.0+cpu torchvision==0.28.0"; empty: pip's default torch (CUDA on
#                    Linux, for a GPU host)
# TORCH_FIND_LINKS   a folder URL pip also looks in (--find-links), where such a wheel lies: make
#                    compose-test serves the host's CPU wheel over http://127.0.0.1 and builds the
#                    segmenter on the host's network, so no wheel is ever copied into a layer
# HEALTHCHECK_URL    what the HEALTHCHECK asks (default: /healthz of the metrics port 9100)
# Only the segmenter's extra holds torch; the install step checks that no other image has it.
# One stage holds the virtual environment, so it is stored once on the build host (a build
# stage copied into the runtime stage would store it twice). Every layer carries the label
# io.promptservo.image, by which compose-test removes its own superseded images.
# deploy/docker-compose.yml builds every image from here; tests/test_compose.py checks this file.

ARG PYTHON_IMAGE=python:3.11-slim

# ---- models: the shipped model for the segmenter image, an empty folder for the others -------
FROM ${PYTHON_IMAGE} AS models
ARG SERVICE=composer
LABEL io.promptservo.image=${SERVICE}
COPY models/ /stage/models/
RUN if [ "${SERVICE}" != segmenter ]; then rm -rf /stage/models/*; fi

# ---- the image -------------------------------------------------------------------------------
FROM ${PYTHON_IMAGE}
ARG SERVICE=composer
ARG EXTRA=composer
ARG ZENOH_VERSION=1.10.2
ARG TORCH_REQUIREMENTS=
ARG TORCH_FIND_LINKS=
ARG HEALTHCHECK_URL=
LABEL io.promptservo.image=${SERVICE}
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONPATH=/app \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PROMPTSERVO_SERVICE=${SERVICE} \
    PROMPTSERVO_METRICS_PORT=9100 \
    PROMPTSERVO_HEALTHCHECK_URL=${HEALTHCHECK_URL}
RUN useradd --create-home --uid 10001 --user-group promptservo \
    && install -d -o promptservo -g promptservo /data
# pyproject.toml alone resolves the extra, so this layer is rebuilt only when it changes (the
# README it names is an empty stand-in: an edit of the real one rebuilt every venv). The
# project itself is not installed: its source is copied below, on PYTHONPATH.
# The segmenter's torchvision (open_clip needs it) is PyPI's CUDA build even on CPU torch:
# deploy/base/patch_torchvision.py makes it importable there (see that file).
COPY pyproject.toml deploy/base/patch_torchvision.py /tmp/build/
RUN cd /tmp/build \
    && touch README.md \
    && python -m venv /opt/venv \
    && export PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 \
    && /opt/venv/bin/pip install ${TORCH_FIND_LINKS:+--find-links "$TORCH_FIND_LINKS"} \
        ${TORCH_REQUIREMENTS} "eclipse-zenoh==${ZENOH_VERSION}" ".[${EXTRA}]" \
    && /opt/venv/bin/pip uninstall -y promptservo \
    && if [ "${EXTRA}" = segmenter ]; then \
        /opt/venv/bin/python patch_torchvision.py \
        && /opt/venv/bin/python -c "import torch, open_clip; print('torch', torch.__version__)"; \
    else ! /opt/venv/bin/python -c "import torch" 2>/dev/null; fi \
    && cd / && rm -rf /tmp/build
COPY --from=models /stage/models /app/models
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
