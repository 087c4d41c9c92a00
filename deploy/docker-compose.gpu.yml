# Overlay: the segmenter on an NVIDIA GPU (needs the NVIDIA Container Toolkit on the host).
#
#   docker compose -f deploy/docker-compose.yml -f deploy/docker-compose.gpu.yml up -d --wait
#
# Compose replaces a service's command as a whole, so this is the base file's segmenter command
# with `--device cuda` (tests/test_compose.py checks that nothing else differs). Every replica
# of `--scale segmenter=N` reserves one GPU; to pin replicas to GPUs, give each its own service
# with `device_ids` instead of `count` (deploy/README.md).

services:
  segmenter:
    command:
      - segmenter
      - --device
      - cuda
      - --mask-encoding
      - png
      - --metrics-port
      - "9100"
      - --mode
      - client
      - --connect
      - tcp/router:7447
      - --no-multicast
      - --connect-wait
      - "60"
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
