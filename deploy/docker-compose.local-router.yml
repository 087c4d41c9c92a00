# Overlay: the project's own router instead of eclipse/zenoh, for hosts that cannot pull it.
#
#   docker compose -f deploy/docker-compose.yml -f deploy/docker-compose.local-router.yml up -d
#
# `promptservo router` is a Zenoh router inside a Python process (eclipse-zenoh 1.10.2, the
# version the official eclipse/zenoh:1.10.2 image runs), built from deploy/Dockerfile with the
# `bus` extra only. What differs from zenohd: no REST plugin (no admin space over HTTP), so its
# health check only asks whether port 7447 accepts connections; no zenohd flags (it takes
# `promptservo router` flags: --listen, --connect, --zenoh-config, --no-multicast); the same
# json5 configs work (`--zenoh-config deploy/zenoh/router-mtls.json5`). make compose-test uses
# this overlay when `docker pull eclipse/zenoh:1.10.2` fails.

services:
  router:
    image: promptservo/router:latest
    build:
      context: ..
      dockerfile: deploy/Dockerfile
      args:
        ZENOH_VERSION: 1.10.2
        PYTHON_IMAGE: ${PROMPTSERVO_PYTHON_IMAGE:-python:3.11-slim}
        SERVICE: router
        EXTRA: bus
        HEALTHCHECK_URL: tcp://127.0.0.1:7447
    command:
      - router
      - --listen
      - tcp/0.0.0.0:7447
      - --no-multicast
    healthcheck:
      test: ["CMD", "python", "/usr/local/bin/promptservo-healthcheck", "tcp://127.0.0.1:7447"]
