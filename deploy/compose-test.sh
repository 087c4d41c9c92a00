#!/usr/bin/env bash
# `make compose-test`: the Docker stack for real, then multi-host faults across containers.
#
#   1. Docker: deploy/docker-setup.sh makes it usable (idempotent; installs and starts it only
#      as root) and says which base images to build on (local ones when no registry answers).
#      Where Docker cannot run, it fails loudly and so does this script, with status 3 (any
#      other failure: 1 or 2), so that CI can skip only that case, printing why.
#   2. Images: every image from deploy/Dockerfile (layer cache kept between runs; the images
#      that a rebuild superseded are removed, so repeated runs do not fill the disk); the
#      segmenter with a CPU torch when a CPU wheel lies on local disk (pip's find-links), which
#      a web server on the host's loopback hands to the build (no layer holds the wheel).
#   3. Stack: deploy/docker-compose.yml (+ the local-router overlay where eclipse/zenoh cannot
#      be pulled): drive one task through the gateway with an API key, tear down.
#   4. Faults: deploy/docker-compose.mtls.yml (mutual TLS + ACL, two segmenters on a network
#      that reaches only the router): deploy/faults/run_faults.py kills one segmenter and cuts
#      another off mid-task, tries containers without credentials, restarts the router.
#
# Environment: COMPOSE_GPU=1 adds deploy/docker-compose.gpu.yml to step 3;
# COMPOSE_TEST_FAULTS=0 skips step 4; PROMPTSERVO_DOCKER_SETUP=0 skips the setup (your Docker);
# PROMPTSERVO_GATEWAY_PORT / PROMPTSERVO_ROUTER_PORT pick the host ports (18000 / 17447);
# COMPOSE_TEST_TIMEOUT bounds each startup and task, in seconds (300); COMPOSE_TEST_MIN_FREE_GB
# the free space it needs where Docker keeps its images (8); PROMPTSERVO_WHEEL_PORT the loopback
# port that serves the torch wheel to the build (17480). Prints the seconds of every step;
# everything it started is removed, pass or fail (images stay: the layer cache).
set -euo pipefail

src="${BASH_SOURCE[0]}"
[[ "$src" == */* ]] || src="./$src"
here="$(cd "${src%/*}" && pwd)"
root="$(cd "$here/.." && pwd)"
project="promptservo-compose-test"
faults_project="promptservo-compose-faults"
timeout="${COMPOSE_TEST_TIMEOUT:-300}"
zenoh_image="eclipse/zenoh:1.10.2"
t_start=$SECONDS

say() { echo "compose-test: $*" >&2; }
fail() {
    {
        echo
        echo "=================================================================="
        echo "compose-test: FAILED: $*"
        echo "=================================================================="
    } >&2
    exit 2
}
# Docker cannot run here: status 3, so that CI can tell this from a failed test (status 2 or 1)
# and skip, printing why; anything else that fails is a failure.
unavailable() {
    {
        echo
        echo "=================================================================="
        echo "compose-test: DOCKER UNAVAILABLE: $*"
        echo "=================================================================="
    } >&2
    exit 3
}
step() {
    say "[$((SECONDS - t_start)) s] $*"
}

# ---- 1. Docker ------------------------------------------------------------------------------
if [[ "${PROMPTSERVO_DOCKER_SETUP:-1}" != 0 ]]; then
    base_env="$("$BASH" "$here/docker-setup.sh")" \
        || unavailable "Docker is not usable here (deploy/docker-setup.sh said why, above). Without \
Docker, tests/test_compose.py still checks the compose files and runs the same topology as \
local processes."
    export "PROMPTSERVO_PYTHON_IMAGE=$(printf '%s\n' "$base_env" | sed -n 's/^PYTHON_IMAGE=//p')"
fi
command -v docker >/dev/null 2>&1 \
    || unavailable "docker is not installed. make compose-test needs Docker with Compose v2; without \
it, tests/test_compose.py checks the compose files and runs the same topology as local processes."
if ! info="$(docker info 2>&1)"; then
    unavailable "the Docker daemon is not reachable ($(printf '%s\n' "$info" | grep -v '^ *$' | tail -n 1)). \
Start Docker (or run where it runs); without it, tests/test_compose.py checks the compose files \
and runs the same topology as local processes."
fi
docker compose version >/dev/null 2>&1 \
    || unavailable "Docker Compose v2 (\`docker compose\`) is not available; install the compose plugin."
command -v python3 >/dev/null 2>&1 || fail "python3 is needed to drive the task (deploy/drive_task.py)."
# The classic builder: BuildKit's frontends cannot be pulled without a registry, and there is
# no buildx plugin here; the Dockerfile needs nothing BuildKit-only.
export DOCKER_BUILDKIT="${DOCKER_BUILDKIT:-0}"

# ---- 2. the segmenter's torch ----------------------------------------------------------------
# A CPU build of torch from a folder pip already knows (find-links), with the torchvision that
# pairs with it. The build reads it from a web server on the host's loopback (step 2 below), so
# the segmenter builds on the host's network and no layer ever holds the wheel.
torch_wheel=""
if [[ -z "${PROMPTSERVO_TORCH_REQUIREMENTS:-}" ]]; then
    links="$(pip config list 2>/dev/null | sed -n "s/.*find-links='\(.*\)'/\1/p" | tr ' ' '\n')"
    links="$links"$'\n'"${PIP_FIND_LINKS:-}"
    while read -r dir; do
        [[ -n "$dir" && -d "$dir" ]] || continue
        torch_wheel="$(ls "$dir"/torch-*+cpu-cp311-*.whl 2>/dev/null | sort -V | tail -n 1)"
        [[ -n "$torch_wheel" ]] && break
    done <<<"$links"
    if [[ -n "$torch_wheel" ]]; then
        version="$(basename "$torch_wheel" | cut -d- -f2)"         # 2.13.0+cpu
        minor="$(echo "$version" | cut -d. -f2)"
        tv="0.$((minor + 15)).0"                                     # torch 2.13 <-> torchvision 0.28
        export PROMPTSERVO_TORCH_REQUIREMENTS="torch==$version torchvision==$tv"
    else
        say "no CPU torch wheel on local disk: the segmenter gets PyPI's torch (a CUDA build)"
    fi
fi
say "segmenter torch: ${PROMPTSERVO_TORCH_REQUIREMENTS:-PyPI default}"

# Room for the images: a full build writes about 4 GB; a full disk fails halfway through pip.
docker_root="$(docker info --format '{{.DockerRootDir}}' 2>/dev/null || echo /var/lib/docker)"
min_free_gb="${COMPOSE_TEST_MIN_FREE_GB:-8}"
free_kb="$(df -Pk "$docker_root" 2>/dev/null | awk 'NR == 2 { print $4 }')"
if [[ -n "$free_kb" ]] && ((free_kb < min_free_gb * 1024 * 1024)); then
    fail "only $((free_kb / 1024 / 1024)) GB free in $docker_root; building the images needs \
$min_free_gb GB (COMPOSE_TEST_MIN_FREE_GB). Free some: 'docker system df' shows what Docker holds, \
'docker image prune' removes untagged images."
fi
say "$((${free_kb:-0} / 1024 / 1024)) GB free in $docker_root"

tmp="$(mktemp -d)"
chmod 700 "$tmp"  # private folder; the files inside must be readable by the container's user
python3 -c 'import secrets; print("# compose-test key"); print(secrets.token_urlsafe(32))' \
    >"$tmp/api-keys"
chmod 644 "$tmp/api-keys"
export PROMPTSERVO_API_KEYS_SECRET="$tmp/api-keys"
export PROMPTSERVO_GATEWAY_BIND=127.0.0.1 PROMPTSERVO_ROUTER_BIND=127.0.0.1
export PROMPTSERVO_GATEWAY_PORT="${PROMPTSERVO_GATEWAY_PORT:-18000}"
export PROMPTSERVO_ROUTER_PORT="${PROMPTSERVO_ROUTER_PORT:-17447}"

files=(-f "$here/docker-compose.yml")
if ! docker image inspect "$zenoh_image" >/dev/null 2>&1 \
    && ! timeout 30 docker pull -q "$zenoh_image" >/dev/null 2>&1; then
    say "cannot pull $zenoh_image: the router is the project's own (docker-compose.local-router.yml)"
    files+=(-f "$here/docker-compose.local-router.yml")
fi
if [[ "${COMPOSE_GPU:-0}" == 1 ]]; then
    files+=(-f "$here/docker-compose.gpu.yml")
fi
compose() {
    docker compose -p "$project" "${files[@]}" "$@"
}
faults_compose() {
    PROMPTSERVO_CERTS="$tmp/certs" docker compose -p "$faults_project" \
        -f "$here/docker-compose.mtls.yml" "$@"
}

# The images a rebuild superseded (untagged now) and what a failed build left: only this
# project's (label io.promptservo.image), never a stopped container of a compose project.
prune_superseded() {
    docker container prune -f --filter label=io.promptservo.image \
        --filter 'label!=com.docker.compose.project' >/dev/null 2>&1 || true
    docker image prune -f --filter label=io.promptservo.image >/dev/null 2>&1 || true
}
wheel_server_pid=""
# Serves only the torch wheel, on the loopback, while the images build.
start_wheel_server() {
    [[ -n "$torch_wheel" ]] || return 0
    mkdir -p "$tmp/wheels"
    ln -sf "$torch_wheel" "$tmp/wheels/"
    # A fixed port when it is free: the URL is a build argument of the venv's layer, so a port
    # that changed each run would rebuild the segmenter's 2 GB venv every time.
    local port="${PROMPTSERVO_WHEEL_PORT:-17480}"
    # (SO_REUSEADDR, as http.server binds: the last run's connections may linger in TIME_WAIT)
    if ! python3 -c "import socket, sys; s = socket.socket(); \
s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1); s.bind(('127.0.0.1', int(sys.argv[1])))" \
        "$port" 2>/dev/null; then
        port="$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')"
        say "port ${PROMPTSERVO_WHEEL_PORT:-17480} is taken: the wheel is served on $port (the segmenter's venv is rebuilt)"
    fi
    python3 -m http.server --bind 127.0.0.1 --directory "$tmp/wheels" "$port" >"$tmp/wheels.log" 2>&1 &
    wheel_server_pid=$!
    for _ in $(seq 50); do
        python3 -c "import urllib.request; urllib.request.urlopen('http://127.0.0.1:$port/')" \
            2>/dev/null && break
        sleep 0.1
    done
    export PROMPTSERVO_TORCH_FIND_LINKS="http://127.0.0.1:$port/" PROMPTSERVO_BUILD_NETWORK=host
    say "the torch wheel is served at $PROMPTSERVO_TORCH_FIND_LINKS for the segmenter's build"
}
stop_wheel_server() {
    if [[ -n "$wheel_server_pid" ]]; then
        kill "$wheel_server_pid" 2>/dev/null || true
        wait "$wheel_server_pid" 2>/dev/null || true
        wheel_server_pid=""
    fi
}

cleanup() {
    local rc=$?
    if [[ $rc -ne 0 ]]; then
        echo "compose-test: FAILED (status $rc); the services' last log lines:" >&2
        compose ps -a >&2 || true
        compose logs --no-color --tail 60 >&2 || true
        faults_compose ps -a >&2 2>/dev/null || true
        faults_compose logs --no-color --tail 40 >&2 2>/dev/null || true
    fi
    echo "compose-test: tearing down" >&2
    compose down --volumes --remove-orphans --timeout 20 >&2 2>/dev/null || true
    faults_compose down --volumes --remove-orphans --timeout 20 >&2 2>/dev/null || true
    stop_wheel_server
    prune_superseded
    rm -rf "$tmp"
    echo "compose-test: $([[ $rc -eq 0 ]] && echo passed || echo FAILED) in $((SECONDS - t_start)) s" >&2
    exit "$rc"
}
trap cleanup EXIT
trap 'exit 143' TERM  # a signal is a failure: the EXIT trap must not report "passed"
trap 'exit 130' INT

# ---- 2. images ------------------------------------------------------------------------------
step "building the images (base ${PROMPTSERVO_PYTHON_IMAGE:-python:3.11-slim})"
prune_superseded
start_wheel_server
compose build
stop_wheel_server
prune_superseded
docker images --format '{{.Repository}}:{{.Tag}} {{.Size}}' | grep '^promptservo/' | sort >&2
docker system df >&2

# ---- 3. the stack ---------------------------------------------------------------------------
step "starting the stack and waiting until every service is healthy"
compose up --detach --wait --wait-timeout "$timeout"
compose ps >&2
step "driving a task through the gateway"
python3 "$here/drive_task.py" \
    --url "http://127.0.0.1:${PROMPTSERVO_GATEWAY_PORT}" \
    --key-file "$tmp/api-keys" \
    --check-auth \
    --ready-timeout "$timeout" \
    --timeout "$timeout"
compose down --volumes --remove-orphans --timeout 20 >&2
step "the stack passed and is down"

# ---- 4. faults across containers and networks ----------------------------------------------
if [[ "${COMPOSE_TEST_FAULTS:-1}" != 0 ]]; then
    step "mutual TLS: certificates, the stack with two segmenters on their own network"
    "$BASH" "$here/zenoh/make-certs.sh" --out "$tmp/certs" >/dev/null
    chmod 700 "$tmp/certs"
    chmod 644 "$tmp/certs"/*.key  # readable by uid 10001 in the containers; the folder is private
    # The router image: compose-test's own when eclipse/zenoh is absent (built in step 2).
    faults_compose build router
    faults_compose up --detach --wait --wait-timeout "$timeout"
    faults_compose ps >&2
    step "faults: kill, disconnect, no credentials, router restart"
    python3 "$here/faults/run_faults.py" \
        --project "$faults_project" \
        --url "http://127.0.0.1:${PROMPTSERVO_GATEWAY_PORT}" \
        --key-file "$tmp/api-keys" \
        --certs "$tmp/certs" \
        --timeout "$timeout"
    faults_compose down --volumes --remove-orphans --timeout 20 >&2
    step "faults passed"
fi
say "passed"
