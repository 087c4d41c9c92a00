#!/usr/bin/env bash
# `make compose-test`: build the Docker stack of deploy/docker-compose.yml, drive one task
# through the gateway with an API key, and tear everything down (volumes too), pass or fail.
#
# Environment: COMPOSE_GPU=1 adds deploy/docker-compose.gpu.yml (the segmenter on a GPU);
# PROMPTSERVO_GATEWAY_PORT / PROMPTSERVO_ROUTER_PORT pick the host ports (18000 / 17447);
# COMPOSE_TEST_TIMEOUT bounds startup and the task, in seconds (300).
set -euo pipefail

src="${BASH_SOURCE[0]}"
[[ "$src" == */* ]] || src="./$src"
here="$(cd "${src%/*}" && pwd)"
project="promptservo-compose-test"
timeout="${COMPOSE_TEST_TIMEOUT:-300}"

fail() {
    echo "compose-test: $*" >&2
    exit 2
}

command -v docker >/dev/null 2>&1 \
    || fail "docker is not installed. make compose-test needs Docker with Compose v2; without \
it, tests/test_compose.py checks the compose files and runs the same topology as local processes."
if ! info="$(docker info 2>&1)"; then
    fail "the Docker daemon is not reachable ($(printf '%s\n' "$info" | grep -v '^ *$' | tail -n 1)). \
Start Docker (or run where it runs); without it, tests/test_compose.py checks the compose files \
and runs the same topology as local processes."
fi
docker compose version >/dev/null 2>&1 \
    || fail "Docker Compose v2 (\`docker compose\`) is not available; install the compose plugin."
command -v python3 >/dev/null 2>&1 || fail "python3 is needed to drive the task (deploy/drive_task.py)."

tmp="$(mktemp -d)"
chmod 700 "$tmp"  # private folder; the key file itself must be readable by the container's user
python3 -c 'import secrets; print("# compose-test key"); print(secrets.token_urlsafe(32))' \
    >"$tmp/api-keys"
chmod 644 "$tmp/api-keys"
export PROMPTSERVO_API_KEYS_SECRET="$tmp/api-keys"
export PROMPTSERVO_GATEWAY_BIND=127.0.0.1 PROMPTSERVO_ROUTER_BIND=127.0.0.1
export PROMPTSERVO_GATEWAY_PORT="${PROMPTSERVO_GATEWAY_PORT:-18000}"
export PROMPTSERVO_ROUTER_PORT="${PROMPTSERVO_ROUTER_PORT:-17447}"

files=(-f "$here/docker-compose.yml")
if [[ "${COMPOSE_GPU:-0}" == 1 ]]; then
    files+=(-f "$here/docker-compose.gpu.yml")
fi
compose() {
    docker compose -p "$project" "${files[@]}" "$@"
}

cleanup() {
    local rc=$?
    if [[ $rc -ne 0 ]]; then
        echo "compose-test: FAILED (status $rc); the services' last log lines:" >&2
        compose ps -a >&2 || true
        compose logs --no-color --tail 60 >&2 || true
    fi
    echo "compose-test: tearing down" >&2
    compose down --volumes --remove-orphans --timeout 20 >&2 || true
    rm -rf "$tmp"
    exit "$rc"
}
trap cleanup EXIT

echo "compose-test: building the images" >&2
compose build
echo "compose-test: starting the stack and waiting until every service is healthy" >&2
compose up --detach --wait --wait-timeout "$timeout"
compose ps >&2
python3 "$here/drive_task.py" \
    --url "http://127.0.0.1:${PROMPTSERVO_GATEWAY_PORT}" \
    --key-file "$tmp/api-keys" \
    --check-auth \
    --ready-timeout "$timeout" \
    --timeout "$timeout"
echo "compose-test: passed" >&2
