# syntax=docker/dockerfile:1
# The segmenter service: camera frames + task prompts -> masks, with the CLIPUNetr model.
# On the CUDA PyTorch image (torch and torchvision come with it), with the shipped model
# models/tabletop-tiny baked in; runs on the CPU unless given `--device cuda` and a GPU
# (deploy/docker-compose.gpu.yml). Build from the repository root (the context):
#   docker build -f services/segmenter/Dockerfile -t promptservo/segmenter .
# deploy/docker-compose.yml builds and runs it; tests/test_compose.py checks this file.

ARG TORCH_IMAGE=pytorch/pytorch:2.7.1-cuda12.8-cudnn9-runtime

FROM ${TORCH_IMAGE}
ARG ZENOH_VERSION=1.10.2
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONPATH=/app \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PROMPTSERVO_MODEL=/app/models/tabletop-tiny \
    PROMPTSERVO_METRICS_PORT=9100
WORKDIR /src
# pyproject.toml alone resolves the extra, and this layer is rebuilt only when it changes. The
# image's torch and torchvision are pinned as constraints, so pip keeps them (no second CUDA
# build). The project itself is not installed: its source is copied below, found on PYTHONPATH.
COPY pyproject.toml README.md ./
RUN pip list --format=freeze | grep -iE '^(torch|torchvision)==' > /tmp/image-torch.txt \
    && pip install --constraint /tmp/image-torch.txt \
        "eclipse-zenoh==${ZENOH_VERSION}" ".[segmenter]" \
    && pip uninstall -y promptservo \
    && python -c "import torch, torchvision, open_clip; print('torch', torch.__version__)" \
    && rm -rf /src /tmp/image-torch.txt
RUN useradd --create-home --uid 10001 --user-group promptservo \
    && install -d -o promptservo -g promptservo /data
COPY models/tabletop-tiny /app/models/tabletop-tiny
COPY services /app/services
COPY deploy/healthcheck.py /usr/local/bin/promptservo-healthcheck
USER promptservo
WORKDIR /data
EXPOSE 9100
# Loading the model takes a while on a CPU: a generous start period.
HEALTHCHECK --interval=10s --timeout=5s --start-period=90s --retries=3 \
    CMD ["python", "/usr/local/bin/promptservo-healthcheck"]
ENTRYPOINT ["python", "-m", "services"]
CMD ["segmenter", "--device", "cpu", \
     "--mode", "client", "--connect", "tcp/router:7447", "--no-multicast", "--connect-wait", "60"]
