# promptservo on one Docker host: a Zenoh router and the five services, each its own container.
#
#   install -d -m 700 deploy/secrets
#   python3 -c 'import secrets; print(secrets.token_urlsafe(32))' > deploy/secrets/api-keys
#   chmod 644 deploy/secrets/api-keys   # readable by the container's user; the folder is private
#   docker compose -f deploy/docker-compose.yml up -d --build --wait
#   add `-f deploy/docker-compose.gpu.yml` to run the segmenter on an NVIDIA GPU
#
# Every service joins the bus only through the router, as a Zenoh client with multicast
# scouting off (multicast does not cross Docker networks). Each bus service serves Prometheus
# metrics and /healthz on port 9100 inside its container; the gateway serves both on its HTTP
# port. The router and the gateway are published on the host's loopback only: see
# deploy/README.md before opening them to other hosts (TLS and access control: deploy/zenoh/).
#
# tests/test_compose.py checks this file against the code (commands, flags, environment,
# ports, health checks) and runs the same topology as local processes; keep the two in step.

name: promptservo

# Every image builds from the one deploy/Dockerfile; its build arguments pick the service, its
# pyproject extra and the base (PROMPTSERVO_PYTHON_IMAGE, default python:3.11-slim; the
# segmenter's torch: PROMPTSERVO_TORCH_REQUIREMENTS, default PyPI's, and a folder URL where pip
# also looks for it, PROMPTSERVO_TORCH_FIND_LINKS). Where eclipse/zenoh cannot be pulled,
# deploy/docker-compose.local-router.yml swaps in the project's own router.

x-build-args: &build-args
  ZENOH_VERSION: 1.10.2
  PYTHON_IMAGE: ${PROMPTSERVO_PYTHON_IMAGE:-python:3.11-slim}

x-service: &service
  restart: unless-stopped
  init: true
  stop_grace_period: 15s
  environment: &service-env
    PROMPTSERVO_LOG_FORMAT: json

x-healthcheck: &healthcheck
  interval: 10s
  timeout: 5s
  retries: 3
  start_period: 30s

services:
  router:
    image: eclipse/zenoh:1.10.2
    restart: unless-stopped
    init: true
    # zenohd flags; the REST plugin answers the health check on the container's loopback only.
    command:
      - --listen
      - tcp/0.0.0.0:7447
      - --no-multicast-scouting
      - --rest-http-port
      - 127.0.0.1:8000
    environment:
      RUST_LOG: info
    ports:
      - "${PROMPTSERVO_ROUTER_BIND:-127.0.0.1}:${PROMPTSERVO_ROUTER_PORT:-7447}:7447"
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8000/@/*/router"]
      <<: *healthcheck
      start_period: 10s

  segmenter:
    <<: *service
    build:
      context: ..
      dockerfile: deploy/Dockerfile
      # make compose-test: `host`, to reach the torch wheel it serves on the host's loopback
      network: ${PROMPTSERVO_BUILD_NETWORK:-default}
      args:
        <<: *build-args
        SERVICE: segmenter
        EXTRA: segmenter
        TORCH_REQUIREMENTS: ${PROMPTSERVO_TORCH_REQUIREMENTS:-}
        TORCH_FIND_LINKS: ${PROMPTSERVO_TORCH_FIND_LINKS:-}
    image: promptservo/segmenter:latest
    # The shipped model baked into the image (models/tabletop-tiny); no --instance, so every
    # replica of `--scale segmenter=N` names itself segmenter-<container>-<pid>.
    command:
      - segmenter
      - --device
      - cpu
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
    expose: ["9100"]
    healthcheck:
      test: ["CMD", "python", "/usr/local/bin/promptservo-healthcheck", "http://127.0.0.1:9100/healthz"]
      <<: *healthcheck
      start_period: 90s
    depends_on:
      router:
        condition: service_healthy

  composer:
    <<: *service
    build:
      context: ..
      dockerfile: deploy/Dockerfile
      args:
        <<: *build-args
        SERVICE: composer
        EXTRA: composer
    image: promptservo/composer:latest
    command:
      - composer
      - --metrics-port
      - "9100"
      - --mode
      - client
      - --connect
      - tcp/router:7447
      - --no-multicast
      - --connect-wait
      - "60"
    expose: ["9100"]
    healthcheck:
      test: ["CMD", "python", "/usr/local/bin/promptservo-healthcheck", "http://127.0.0.1:9100/healthz"]
      <<: *healthcheck
    depends_on:
      router:
        condition: service_healthy

  servo:
    <<: *service
    build:
      context: ..
      dockerfile: deploy/Dockerfile
      args:
        <<: *build-args
        SERVICE: servo
        EXTRA: servo
    image: promptservo/servo:latest
    command:
      - servo
      - --metrics-port
      - "9100"
      - --mode
      - client
      - --connect
      - tcp/router:7447
      - --no-multicast
      - --connect-wait
      - "60"
    expose: ["9100"]
    healthcheck:
      test: ["CMD", "python", "/usr/local/bin/promptservo-healthcheck", "http://127.0.0.1:9100/healthz"]
      <<: *healthcheck
    depends_on:
      router:
        condition: service_healthy

  sim:
    <<: *service
    build:
      context: ..
      dockerfile: deploy/Dockerfile
      args:
        <<: *build-args
        SERVICE: sim
        EXTRA: sim
    image: promptservo/sim:latest
    # One simulated arm over the scene seed:19 (its start view shows a yellow banana); each
    # task's video, error plot and report go to the sim-runs volume.
    command:
      - sim
      - serve
      - --robots
      - "1"
      - --scene
      - seed:19
      - --camera-encoding
      - png
      - --out
      - /data/sim
      - --metrics-port
      - "9100"
      - --mode
      - client
      - --connect
      - tcp/router:7447
      - --no-multicast
      - --connect-wait
      - "60"
    expose: ["9100"]
    volumes:
      - sim-runs:/data
    healthcheck:
      test: ["CMD", "python", "/usr/local/bin/promptservo-healthcheck", "http://127.0.0.1:9100/healthz"]
      <<: *healthcheck
    depends_on:
      router:
        condition: service_healthy

  gateway:
    <<: *service
    build:
      context: ..
      dockerfile: deploy/Dockerfile
      args:
        <<: *build-args
        SERVICE: gateway
        EXTRA: gateway
        HEALTHCHECK_URL: http://127.0.0.1:8000/healthz
    image: promptservo/gateway:latest
    # The REST API and its own /metrics and /healthz on port 8000. A task needs a live
    # segmenter, composer and servo; until they are up the API answers 503 with Retry-After.
    command:
      - gateway
      - --host
      - 0.0.0.0
      - --port
      - "8000"
      - --mode
      - client
      - --connect
      - tcp/router:7447
      - --no-multicast
      - --connect-wait
      - "60"
    environment:
      <<: *service-env
      PROMPTSERVO_API_KEYS_FILE: /run/secrets/api_keys
      PROMPTSERVO_DB: /data/gateway.sqlite3
    secrets:
      - api_keys
    volumes:
      - gateway-data:/data
    ports:
      - "${PROMPTSERVO_GATEWAY_BIND:-127.0.0.1}:${PROMPTSERVO_GATEWAY_PORT:-8000}:8000"
    healthcheck:
      test: ["CMD", "python", "/usr/local/bin/promptservo-healthcheck", "http://127.0.0.1:8000/healthz"]
      <<: *healthcheck
    depends_on:
      router:
        condition: service_healthy

volumes:
  sim-runs:
  gateway-data:

secrets:
  api_keys:
    # One key per line, `#` comments. compose-test.sh points this at a key it makes.
    file: ${PROMPTSERVO_API_KEYS_SECRET:-./secrets/api-keys}
