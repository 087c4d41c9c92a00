# The segmenter "on its own host", on one Docker host: mutual TLS with the deploy ACL, and the
# segmenters on a network of their own that reaches only the router.
#
#   deploy/zenoh/make-certs.sh --out DIR        # then: chmod 700 DIR; chmod 644 DIR/*.key
#   PROMPTSERVO_CERTS=DIR docker compose -f deploy/docker-compose.mtls.yml up -d --wait
#
# Networks: `robot` (router, gateway, composer, servo, sim) and `gpu` (internal: no route out
# of it; the router and two segmenters, segmenter-a and segmenter-b). The router runs
# deploy/zenoh/router-mtls.json5 (TLS only, client certificates required, default-deny access
# rules by certificate CN); every service mounts only its own certificate and key, read-only,
# where its client-<service>.json5 names them (relative to the image's working directory
# /data). make compose-test (deploy/faults/run_faults.py) runs its fault checks on this file:
# kill or cut off a segmenter mid-task, a container without credentials, a router restart.
# The router is the project's own (`promptservo router`, deploy/docker-compose.local-router.yml
# says how it differs from eclipse/zenoh); `zenohd -c router-mtls.json5` takes the same file.

name: promptservo-mtls

x-build-args: &build-args
  ZENOH_VERSION: 1.10.2
  PYTHON_IMAGE: ${PROMPTSERVO_PYTHON_IMAGE:-python:3.11-slim}

x-service: &service
  restart: unless-stopped
  init: true
  stop_grace_period: 15s
  environment:
    PROMPTSERVO_LOG_FORMAT: json
  networks: [robot]
  depends_on:
    router:
      condition: service_healthy
  healthcheck: &healthcheck
    test: ["CMD", "python", "/usr/local/bin/promptservo-healthcheck", "http://127.0.0.1:9100/healthz"]
    interval: 5s
    timeout: 5s
    retries: 3
    start_period: 30s

x-segmenter: &segmenter
  <<: *service
  image: promptservo/segmenter:latest
  networks: [gpu]
  command: [segmenter, --device, cpu, --mask-encoding, png, --metrics-port, "9100",
            --zenoh-config, deploy/zenoh/client-segmenter-remote.json5,
            --connect, "tls/router:7447", --connect-wait, "60"]
  volumes:
    - ./zenoh/client-segmenter-remote.json5:/data/deploy/zenoh/client-segmenter-remote.json5:ro
    - ${PROMPTSERVO_CERTS:-./zenoh/certs}/ca.pem:/data/deploy/zenoh/certs/ca.pem:ro
    - ${PROMPTSERVO_CERTS:-./zenoh/certs}/segmenter.pem:/data/deploy/zenoh/certs/segmenter.pem:ro
    - ${PROMPTSERVO_CERTS:-./zenoh/certs}/segmenter.key:/data/deploy/zenoh/certs/segmenter.key:ro
  healthcheck:
    <<: *healthcheck
    start_period: 90s

services:
  router:
    image: promptservo/router:latest
    build:
      context: ..
      dockerfile: deploy/Dockerfile
      args:
        <<: *build-args
        SERVICE: router
        EXTRA: bus
        HEALTHCHECK_URL: tcp://127.0.0.1:7447
    restart: unless-stopped
    init: true
    command: [router, --zenoh-config, deploy/zenoh/router-mtls.json5,
              --listen, "tls/0.0.0.0:7447"]
    networks: [robot, gpu]
    volumes:
      - ./zenoh/router-mtls.json5:/data/deploy/zenoh/router-mtls.json5:ro
      - ${PROMPTSERVO_CERTS:-./zenoh/certs}/ca.pem:/data/deploy/zenoh/certs/ca.pem:ro
      - ${PROMPTSERVO_CERTS:-./zenoh/certs}/router.pem:/data/deploy/zenoh/certs/router.pem:ro
      - ${PROMPTSERVO_CERTS:-./zenoh/certs}/router.key:/data/deploy/zenoh/certs/router.key:ro
    healthcheck:
      test: ["CMD", "python", "/usr/local/bin/promptservo-healthcheck", "tcp://127.0.0.1:7447"]
      interval: 5s
      timeout: 5s
      retries: 3
      start_period: 10s

  segmenter-a:
    <<: *segmenter
    hostname: segmenter-a

  segmenter-b:
    <<: *segmenter
    hostname: segmenter-b

  composer:
    <<: *service
    image: promptservo/composer:latest
    command: [composer, --metrics-port, "9100",
              --zenoh-config, deploy/zenoh/client-composer.json5,
              --connect, "tls/router:7447", --connect-wait, "60"]
    volumes:
      - ./zenoh/client-composer.json5:/data/deploy/zenoh/client-composer.json5:ro
      - ${PROMPTSERVO_CERTS:-./zenoh/certs}/ca.pem:/data/deploy/zenoh/certs/ca.pem:ro
      - ${PROMPTSERVO_CERTS:-./zenoh/certs}/composer.pem:/data/deploy/zenoh/certs/composer.pem:ro
      - ${PROMPTSERVO_CERTS:-./zenoh/certs}/composer.key:/data/deploy/zenoh/certs/composer.key:ro

  servo:
    <<: *service
    image: promptservo/servo:latest
    command: [servo, --metrics-port, "9100",
              --zenoh-config, deploy/zenoh/client-servo.json5,
              --connect, "tls/router:7447", --connect-wait, "60"]
    volumes:
      - ./zenoh/client-servo.json5:/data/deploy/zenoh/client-servo.json5:ro
      - ${PROMPTSERVO_CERTS:-./zenoh/certs}/ca.pem:/data/deploy/zenoh/certs/ca.pem:ro
      - ${PROMPTSERVO_CERTS:-./zenoh/certs}/servo.pem:/data/deploy/zenoh/certs/servo.pem:ro
      - ${PROMPTSERVO_CERTS:-./zenoh/certs}/servo.key:/data/deploy/zenoh/certs/servo.key:ro

  sim:
    <<: *service
    image: promptservo/sim:latest
    command: [sim, serve, --robots, "1", --scene, "seed:19", --camera-encoding, png,
              --out, /tmp/sim, --metrics-port, "9100",
              --zenoh-config, deploy/zenoh/client-sim.json5,
              --connect, "tls/router:7447", --connect-wait, "60"]
    volumes:
      - ./zenoh/client-sim.json5:/data/deploy/zenoh/client-sim.json5:ro
      - ${PROMPTSERVO_CERTS:-./zenoh/certs}/ca.pem:/data/deploy/zenoh/certs/ca.pem:ro
      - ${PROMPTSERVO_CERTS:-./zenoh/certs}/sim.pem:/data/deploy/zenoh/certs/sim.pem:ro
      - ${PROMPTSERVO_CERTS:-./zenoh/certs}/sim.key:/data/deploy/zenoh/certs/sim.key:ro

  gateway:
    <<: *service
    image: promptservo/gateway:latest
    command: [gateway, --host, 0.0.0.0, --port, "8000",
              --zenoh-config, deploy/zenoh/client-gateway.json5,
              --connect, "tls/router:7447", --connect-wait, "60"]
    environment:
      PROMPTSERVO_LOG_FORMAT: json
      PROMPTSERVO_API_KEYS_FILE: /run/secrets/api_keys
      PROMPTSERVO_DB: /tmp/gateway.sqlite3
    secrets: [api_keys]
    ports:
      - "127.0.0.1:${PROMPTSERVO_GATEWAY_PORT:-8000}:8000"
    volumes:
      - ./zenoh/client-gateway.json5:/data/deploy/zenoh/client-gateway.json5:ro
      - ${PROMPTSERVO_CERTS:-./zenoh/certs}/ca.pem:/data/deploy/zenoh/certs/ca.pem:ro
      - ${PROMPTSERVO_CERTS:-./zenoh/certs}/gateway.pem:/data/deploy/zenoh/certs/gateway.pem:ro
      - ${PROMPTSERVO_CERTS:-./zenoh/certs}/gateway.key:/data/deploy/zenoh/certs/gateway.key:ro
    healthcheck:
      <<: *healthcheck
      test: ["CMD", "python", "/usr/local/bin/promptservo-healthcheck", "http://127.0.0.1:8000/healthz"]

networks:
  robot: {}
  gpu:
    internal: true

secrets:
  api_keys:
    file: ${PROMPTSERVO_API_KEYS_SECRET:-./secrets/api-keys}
