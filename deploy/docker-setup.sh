#!/usr/bin/env bash
# Make Docker usable for `make compose-test` on a Debian host: idempotent, as root only.
#
#   1. install Debian's docker.io when there is no dockerd;
#   2. start dockerd when the daemon does not answer (pid in $PROMPTSERVO_DOCKERD_PID,
#      default /run/promptservo-dockerd.pid; `deploy/docker-setup.sh --stop` stops that one);
#   3. install Compose v2 as a CLI plugin when `docker compose` is missing or v1 (bookworm
#      packages only v1, which cannot read the compose spec's `name:`; Debian trixie packages
#      v2 as a static plugin binary, fetched with apt into a private apt state);
#   4. when the official base images cannot be pulled (no registry reachable), build local ones:
#      debootstrap minbase bookworm -> `docker import` (local/debian:bookworm), and on top a
#      Python 3.11 layer (local/python:3.11) that carries this host's CA bundle for pip.
#
# Prints the base images to use as `KEY=VALUE` lines on stdout (PYTHON_IMAGE, ROUTER_BASE) and
# writes the same to $PROMPTSERVO_BASE_ENV (default /run/promptservo-base-images.env), so that
# compose-test.sh passes them as build arguments; the Dockerfiles' defaults stay the official
# images. Fails loudly (status 3) where Docker cannot be made to run.
set -euo pipefail

pidfile="${PROMPTSERVO_DOCKERD_PID:-/run/promptservo-dockerd.pid}"
dockerd_log="${PROMPTSERVO_DOCKERD_LOG:-/var/log/promptservo-dockerd.log}"
base_env="${PROMPTSERVO_BASE_ENV:-/run/promptservo-base-images.env}"
official_python="${PROMPTSERVO_OFFICIAL_PYTHON_IMAGE:-python:3.11-slim}"
local_debian="local/debian:bookworm"
local_python="local/python:3.11"
mirror="${DEBIAN_MIRROR:-http://deb.debian.org/debian}"
compose_suite="${COMPOSE_SUITE:-trixie}"
plugin_dir="/usr/local/lib/docker/cli-plugins"

say() { echo "docker-setup: $*" >&2; }
die() {
    {
        echo
        echo "=================================================================="
        echo "docker-setup: DOCKER IS NOT AVAILABLE: $*"
        echo "=================================================================="
    } >&2
    exit 3
}

src="${BASH_SOURCE[0]}"
[[ "$src" == */* ]] || src="./$src"
here="$(cd "${src%/*}" && pwd)"

if [[ "${1:-}" == "--stop" ]]; then
    if [[ -s "$pidfile" ]] && kill -0 "$(cat "$pidfile")" 2>/dev/null; then
        pid="$(cat "$pidfile")"
        say "stopping dockerd (pid $pid from $pidfile)"
        kill "$pid"
        for _ in $(seq 60); do kill -0 "$pid" 2>/dev/null || break; sleep 0.5; done
        rm -f "$pidfile"
    else
        say "no dockerd started by this script is running ($pidfile)"
    fi
    exit 0
fi

daemon_up() { docker info >/dev/null 2>&1; }

apt_install() {
    export DEBIAN_FRONTEND=noninteractive
    apt-get install -y -q --no-install-recommends "$@" >&2 \
        || { apt-get update -q >&2 && apt-get install -y -q --no-install-recommends "$@" >&2; }
}

# ---- 1 + 2: the engine ----------------------------------------------------------------------
if ! daemon_up; then
    [[ "${EUID}" == 0 ]] || die "the Docker daemon does not answer and this is not root \
(uid ${EUID}); run 'sudo deploy/docker-setup.sh' or start Docker yourself."
    if ! command -v dockerd >/dev/null 2>&1; then
        command -v apt-get >/dev/null 2>&1 || die "no dockerd and no apt-get to install docker.io"
        say "installing docker.io"
        apt_install docker.io iptables || die "apt-get could not install docker.io"
    fi
    if [[ -s "$pidfile" ]] && kill -0 "$(cat "$pidfile")" 2>/dev/null; then
        say "dockerd (pid $(cat "$pidfile")) is running but not answering yet"
    else
        say "starting dockerd (log: $dockerd_log)"
        setsid dockerd >"$dockerd_log" 2>&1 </dev/null &
        echo $! >"$pidfile"
    fi
    for _ in $(seq 120); do
        daemon_up && break
        kill -0 "$(cat "$pidfile")" 2>/dev/null \
            || die "dockerd exited; its last log lines: $(tail -n 5 "$dockerd_log" 2>/dev/null)"
        sleep 0.5
    done
    daemon_up || die "dockerd did not answer within 60 s; see $dockerd_log"
    say "dockerd is up (pid $(cat "$pidfile"))"
fi

# ---- 3: Compose v2 --------------------------------------------------------------------------
compose_v2() { docker compose version --short 2>/dev/null | grep -qE '^v?2\.'; }
if ! compose_v2; then
    [[ "${EUID}" == 0 ]] || die "Docker Compose v2 is missing and this is not root"
    say "installing Compose v2 from Debian $compose_suite into $plugin_dir"
    work="$(mktemp -d)"
    trap 'rm -rf "$work"' EXIT
    mkdir -p "$work/lists/partial" "$work/archives/partial"
    echo "deb $mirror $compose_suite main" >"$work/sources.list"
    aptopts=(-o "Dir::Etc::sourcelist=$work/sources.list" -o "Dir::Etc::sourceparts=-"
        -o "Dir::State::Lists=$work/lists" -o "Dir::Cache::Archives=$work/archives"
        -o "APT::Get::List-Cleanup=0")
    apt-get "${aptopts[@]}" update -q >&2 || die "apt-get update for $compose_suite failed"
    (cd "$work" && apt-get "${aptopts[@]}" download docker-compose >&2) \
        || die "apt-get download docker-compose ($compose_suite) failed"
    dpkg-deb -x "$work"/docker-compose_*.deb "$work/root"
    install -D -m 755 "$work/root/usr/libexec/docker/cli-plugins/docker-compose" \
        "$plugin_dir/docker-compose"
    compose_v2 || die "docker compose still is not v2 after installing the plugin"
fi
say "$(docker compose version)"

# ---- 4: base images -------------------------------------------------------------------------
have_image() { docker image inspect "$1" >/dev/null 2>&1; }
# The official image when it is here or can be pulled; else the local one (built once).
python_image="$official_python"
if have_image "$official_python"; then
    :
elif have_image "$local_python" && [[ "${PROMPTSERVO_TRY_PULL:-0}" != 1 ]]; then
    python_image="$local_python"
elif timeout 30 docker pull -q "$official_python" >/dev/null 2>&1; then
    :
else
    say "cannot pull $official_python (no registry reachable): building local base images"
    [[ "${EUID}" == 0 ]] || die "building local base images needs root (debootstrap)"
    if ! have_image "$local_debian"; then
        command -v debootstrap >/dev/null 2>&1 || apt_install debootstrap \
            || die "apt-get could not install debootstrap"
        rootfs="$(mktemp -d /var/tmp/promptservo-rootfs.XXXXXX)"
        say "debootstrap --variant=minbase bookworm (about a minute)"
        debootstrap --variant=minbase bookworm "$rootfs" "$mirror" >&2 \
            || { rm -rf "$rootfs"; die "debootstrap failed"; }
        # What an image does not need: the downloaded .debs, apt lists, documentation.
        rm -rf "$rootfs"/var/cache/apt/archives/*.deb "$rootfs"/var/lib/apt/lists/* \
            "$rootfs"/usr/share/doc/* "$rootfs"/usr/share/man/* "$rootfs"/usr/share/info/*
        tar -C "$rootfs" -c . | docker import \
            -c 'ENV LANG=C.UTF-8' -c 'CMD ["/bin/bash"]' - "$local_debian" >&2
        rm -rf "$rootfs"
    fi
    if ! have_image "$local_python"; then
        ctx="$(mktemp -d)"
        cp /etc/ssl/certs/ca-certificates.crt "$ctx/host-ca.crt"
        cp "$here/base/python.Dockerfile" "$ctx/Dockerfile"
        DOCKER_BUILDKIT=0 docker build -q --build-arg "DEBIAN_IMAGE=$local_debian" \
            -t "$local_python" "$ctx" >&2 || { rm -rf "$ctx"; die "building $local_python failed"; }
        rm -rf "$ctx"
    fi
    python_image="$local_python"
fi

printf 'PYTHON_IMAGE=%s\n' "$python_image" | tee "$base_env"
