"""deploy/: the Dockerfile and compose files checked against the code, and the compose topology
run as local processes.

``make compose-test`` runs the real stack where Docker runs (deploy/compose-test.sh); this
module checks, without Docker, what Docker would otherwise find out:

* statically: every image builds from the one ``deploy/Dockerfile`` with its build arguments;
  the entrypoint's default command and the compose ``command:`` resolve to a real
  ``promptservo`` subcommand that the real CLI parser accepts with every flag given; every
  environment variable is one the code reads; ports, health checks, volumes, secrets and
  ``depends_on`` agree; each service imports with only its pyproject extra installed (torch and
  the other extras' packages blocked by a meta-path hook); the GPU and local-router overlays
  change nothing but what they say; the mutual-TLS stack mounts each service only its own key;
* dynamically: the compose file's own commands, translated (the ``router`` hostname to
  127.0.0.1, container ports to free ports, volume and secret paths to a temporary folder), are
  started as local processes next to a real Zenoh router, each service again with only its extra
  importable; each compose health check must pass; ``deploy/drive_task.py`` (what
  ``make compose-test`` runs) drives one task through the gateway with an API key to success;
  SIGTERM stops every process with status 0.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import importlib.metadata as md
import importlib.util
import io
import json
import re
import secrets
import shlex
import shutil
import socket
import subprocess
import sys
import time
import tomllib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any
from urllib.parse import urlsplit, urlunsplit

import pytest
import yaml
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

from services.cli import build_parser
from services.launcher.supervisor import ProcessSpec, StartupError, Supervisor, port_open

pytestmark = pytest.mark.timeout(180)

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
COMPOSE = DEPLOY / "docker-compose.yml"
GPU_OVERLAY = DEPLOY / "docker-compose.gpu.yml"
LOCAL_ROUTER = DEPLOY / "docker-compose.local-router.yml"
MTLS = DEPLOY / "docker-compose.mtls.yml"
DOCKERFILE = DEPLOY / "Dockerfile"
ENTRYPOINT_SCRIPT = DEPLOY / "entrypoint.sh"
PY = sys.executable
SERVICES = ("segmenter", "composer", "servo", "sim", "gateway")
BUS_SERVICES = ("segmenter", "composer", "servo", "sim")
ROUTER_HOST, ROUTER_PORT = "router", 7447
METRICS_PORT = 9100
ENTRYPOINT = ["/usr/local/bin/promptservo-entrypoint"]
HEALTHCHECK_BIN = "/usr/local/bin/promptservo-healthcheck"
RESTART_POLICIES = ("always", "unless-stopped", "on-failure")
SUBCOMMAND = {s: [s] for s in SERVICES} | {"sim": ["sim", "serve"]}
# Environment the Python runtime or pip reads, not the code.
RUNTIME_ENV = re.compile(r"^(PATH|PYTHON[A-Z_]*|PIP_[A-Z_]+)$")


# ------------------------------------------------------------------------- compose files


_VAR = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?:(:?[-?])([^}]*))?\}")


def interpolate(value: Any, env: Mapping[str, str]) -> Any:
    """Compose's ``${VAR}``, ``${VAR:-default}``, ``${VAR-default}``, ``${VAR:?error}``."""
    if isinstance(value, dict):
        return {k: interpolate(v, env) for k, v in value.items()}
    if isinstance(value, list):
        return [interpolate(v, env) for v in value]
    if not isinstance(value, str):
        return value

    def sub(m: re.Match[str]) -> str:
        name, op, arg = m.group(1), m.group(2), m.group(3) or ""
        got = env.get(name)
        if op in (":-", ":?") and not got or op in ("-", "?") and got is None:
            if op.endswith("?"):
                raise ValueError(f"${{{name}}} is required: {arg}")
            return arg
        return got or ""

    return _VAR.sub(sub, value).replace("$$", "$")


def merge(base: Any, over: Any) -> Any:
    """Compose's override rule for what these files use: maps merge, everything else replaces."""
    if isinstance(base, dict) and isinstance(over, dict):
        out = dict(base)
        for k, v in over.items():
            out[k] = merge(base[k], v) if k in base else v
        return out
    return over


def load_compose(*files: Path, env: Mapping[str, str] | None = None) -> dict[str, Any]:
    """The compose model of ``files`` (later ones override), interpolated, ``x-`` keys dropped."""
    model: dict[str, Any] = {}
    for f in files:
        raw = yaml.safe_load(f.read_text())
        assert isinstance(raw, dict), f"{f} is not a YAML mapping"
        model = merge(model, {k: v for k, v in raw.items() if not str(k).startswith("x-")})
    return interpolate(model, env or {})


@functools.cache
def compose() -> dict[str, Any]:
    return load_compose(COMPOSE)


def service(name: str) -> dict[str, Any]:
    return compose()["services"][name]


def environment(svc: Mapping[str, Any]) -> dict[str, str]:
    env = svc.get("environment") or {}
    if isinstance(env, list):
        env = dict(e.split("=", 1) if "=" in e else (e, "") for e in env)
    return {str(k): str(v) for k, v in env.items()}


def volume_mounts(svc: Mapping[str, Any]) -> dict[str, str]:
    """Container path -> named volume (short syntax ``name:/path[:mode]``)."""
    out = {}
    for v in svc.get("volumes") or []:
        source, target, *_ = v.split(":")
        out[target] = source
    return out


def published(svc: Mapping[str, Any]) -> list[tuple[str, int, int]]:
    """``(host address, host port, container port)`` of each ``ports`` entry."""
    out = []
    for p in svc.get("ports") or []:
        parts = str(p).split(":")
        assert len(parts) == 3, f"publish {p!r} with an explicit host address (ADDR:PORT:PORT)"
        out.append((parts[0], int(parts[1]), int(parts[2].split("/")[0])))
    return out


def health_test(svc: Mapping[str, Any]) -> list[str]:
    test = (svc.get("healthcheck") or {}).get("test")
    assert isinstance(test, list) and test[:1] == ["CMD"], f"healthcheck.test {test!r}: use CMD"
    return [str(t) for t in test[1:]]


def health_url(svc: Mapping[str, Any]) -> Any:
    test = health_test(svc)
    assert test[:2] == ["python", HEALTHCHECK_BIN], test
    assert len(test) == 3, test
    return urlsplit(test[2])


# ------------------------------------------------------------------------- Dockerfiles


@dataclass
class Dockerfile:
    """The instructions of a Dockerfile that these tests look at (one build stage at a time)."""

    path: Path
    instructions: list[tuple[str, str]]
    args: dict[str, str] = field(default_factory=dict)

    @classmethod
    def read(cls, path: Path, build_args: Mapping[str, str] | None = None) -> Dockerfile:
        lines: list[str] = []
        pending = ""
        for line in path.read_text().splitlines():
            if line.lstrip().startswith("#"):  # Docker drops comment lines, even mid-instruction
                continue
            if line.rstrip().endswith("\\"):
                pending += line.rstrip()[:-1] + " "
                continue
            lines.append(pending + line)
            pending = ""
        out = []
        for line in lines:
            if line.strip():
                keyword, _, rest = line.strip().partition(" ")
                out.append((keyword.upper(), rest.strip()))
        args = {}
        for kw, rest in out:
            if kw == "ARG" and "=" in rest:
                k, v = rest.split("=", 1)
                args.setdefault(k, v)
        args |= {str(k): str(v) for k, v in (build_args or {}).items()}
        return cls(path, out, args)

    def all(self, keyword: str) -> list[str]:
        return [rest for kw, rest in self.instructions if kw == keyword]

    def final(self, keyword: str) -> list[str]:
        """The ``keyword`` instructions of the last stage (the image that runs)."""
        starts = [i for i, (kw, _) in enumerate(self.instructions) if kw == "FROM"]
        return [rest for kw, rest in self.instructions[starts[-1] :] if kw == keyword]

    def resolve(self, text: str) -> str:
        return re.sub(r"\$\{(\w+)\}", lambda m: self.args.get(m.group(1), m.group(0)), text)

    def base_image(self) -> str:
        return self.resolve(self.all("FROM")[-1].split()[0])

    def exec_form(self, keyword: str) -> list[str]:
        (text,) = self.final(keyword)[-1:]
        value = json.loads(text)
        assert isinstance(value, list), f"{self.path}: {keyword} must use the JSON (exec) form"
        return [str(v) for v in value]

    def env(self) -> dict[str, str]:
        out: dict[str, str] = {}
        for rest in self.final("ENV"):
            for item in shlex.split(rest):
                k, _, v = item.partition("=")
                out[k] = self.resolve(v)
        return out

    def copies(self) -> dict[str, str]:
        """Container path -> repository path of each ``COPY`` from the build context."""
        out = {}
        for rest in self.final("COPY"):
            words = [w for w in shlex.split(rest) if not w.startswith("--")]
            if any(w.startswith("--from") for w in shlex.split(rest)):
                continue
            *sources, dest = words
            for s in sources:
                out[dest if len(sources) == 1 else f"{dest.rstrip('/')}/{Path(s).name}"] = s
        return out

    def copies_inverse(self) -> dict[str, str]:
        """Repository path -> container path of the last stage's ``COPY`` from the context."""
        return {src: dest for dest, src in self.copies().items()}

    def context_sources(self) -> list[str]:
        """Every path any stage copies from the build context."""
        out = []
        for rest in self.all("COPY"):
            words = shlex.split(rest)
            if any(w.startswith("--from") for w in words):
                continue
            out += [w for w in words if not w.startswith("--")][:-1]
        return out


def dockerfile(name: str, svc: Mapping[str, Any] | None = None) -> Dockerfile:
    """deploy/Dockerfile as compose builds the image of service ``name`` (its build args)."""
    svc = svc if svc is not None else service(name)
    build = svc["build"]
    assert (COMPOSE.parent / build["context"]).resolve() == ROOT, name
    assert (ROOT / build["dockerfile"]).resolve() == DOCKERFILE, name
    return Dockerfile.read(DOCKERFILE, build.get("args") or {})


def installed_extra(df: Dockerfile) -> str:
    runs = df.resolve(" ".join(df.all("RUN")))
    extras = re.findall(r"""["']?\.\[([a-z,]+)\]["']?""", runs)
    assert len(extras) == 1, f"{df.path}: install exactly one extra, '.[<name>]' ({extras})"
    return extras[0]


def dockerignore_patterns() -> list[tuple[bool, re.Pattern[str]]]:
    pats = []
    for line in (ROOT / ".dockerignore").read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        negate = line.startswith("!")
        pat = line[1:] if negate else line
        rx = ""
        i = 0
        while i < len(pat):
            if pat.startswith("**/", i):
                rx += "(?:.*/)?"
                i += 3
            elif pat.startswith("**", i):
                rx += ".*"
                i += 2
            elif pat[i] == "*":
                rx += "[^/]*"
                i += 1
            elif pat[i] == "?":
                rx += "[^/]"
                i += 1
            else:
                rx += re.escape(pat[i])
                i += 1
        pats.append((negate, re.compile(rx.strip("/") + "$")))
    return pats


def dockerignored(rel: str) -> bool:
    """Whether ``.dockerignore`` keeps ``rel`` out of the build context (the last match wins; a
    pattern also matches everything under a folder it matches)."""
    parts = PurePosixPath(rel).parts
    prefixes = ["/".join(parts[: i + 1]) for i in range(len(parts))]
    excluded = False
    for negate, rx in dockerignore_patterns():
        if any(rx.match(p) for p in prefixes):
            excluded = not negate
    return excluded


# ------------------------------------------------------------------------- the CLI


def parse(command: list[str], where: str) -> argparse.Namespace:
    """``command`` parsed by the real ``promptservo`` parser; a clear failure if it refuses it
    or abbreviates a flag (argparse would accept ``--mask-enc``; a renamed flag must fail)."""
    parser = build_parser()
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            args = parser.parse_args(command)
    except SystemExit:
        pytest.fail(f"{where}: `promptservo {shlex.join(command)}` is refused:\n{err.getvalue()}")
    leaf = parser
    for tok in command:
        sub = [a for a in leaf._actions if isinstance(a, argparse._SubParsersAction)]
        if not sub or tok not in sub[0].choices:
            break
        leaf = sub[0].choices[tok]
    options = {o for a in leaf._actions for o in a.option_strings}
    inexact = [t for t in command if t.startswith("--") and t.split("=")[0] not in options]
    assert not inexact, f"{where}: flags that are not {leaf.prog}'s own: {inexact}"
    return args


ZENOHD_VALUE_FLAGS = (
    ("-c", "--config"),
    ("-l", "--listen"),
    ("-e", "--connect"),
    ("-i", "--id"),
    ("-P", "--plugin"),
    ("--plugin-search-dir",),
    ("--rest-http-port",),
    ("--cfg",),
    ("--adminspace-permissions",),
)


def zenohd_parser() -> argparse.ArgumentParser:
    """The flags of zenohd 1.x (its clap ``Args``: zenohd/src/main.rs of eclipse-zenoh/zenoh)."""
    p = argparse.ArgumentParser(prog="zenohd", add_help=False, allow_abbrev=False)
    for names in ZENOHD_VALUE_FLAGS:
        p.add_argument(*names, action="append")
    p.add_argument("--no-timestamp", action="store_true")
    p.add_argument("--no-multicast-scouting", action="store_true")
    return p


# ------------------------------------------------------------------------- extras and imports


@functools.cache
def pyproject() -> dict[str, Any]:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def extra_requirements(extra: str) -> list[str]:
    project = pyproject()["project"]
    return [*project["dependencies"], *project["optional-dependencies"][extra]]


def closure(requirements: list[str]) -> set[str]:
    """Canonical names of the distributions ``requirements`` pull in (installed metadata)."""
    seen: set[str] = set()
    todo = [Requirement(r) for r in requirements]
    while todo:
        req = todo.pop()
        name = canonicalize_name(req.name)
        if name in seen or (req.marker is not None and not req.marker.evaluate({"extra": ""})):
            continue
        seen.add(name)
        try:
            todo += [Requirement(r) for r in md.requires(req.name) or []]
        except md.PackageNotFoundError:
            continue
    return seen


def blocked_modules(extra: str) -> list[str]:
    """Top-level modules of every distribution some service extra names that the image of
    ``extra`` does not install (directly or as a dependency): a container would not have them."""
    extras = pyproject()["project"]["optional-dependencies"]
    named = {
        canonicalize_name(Requirement(r).name)
        for e, reqs in extras.items()
        if e not in ("dev", "all")
        for r in reqs
    }
    missing = named - closure(extra_requirements(extra))
    modules = {
        mod
        for mod, dists in md.packages_distributions().items()
        if all(canonicalize_name(d) in missing for d in dists) and not mod.startswith("_")
    }
    if "torch" in missing:
        modules.add("torch")
    return sorted(modules)


BLOCKER = """\
import importlib.abc, sys
_BLOCKED = frozenset(sys.argv.pop(1).split(","))
class _NotInThisImage(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] in _BLOCKED:
            raise ModuleNotFoundError(
                f"No module named {name!r} (not in this service's image)", name=name)
        return None
sys.meta_path.insert(0, _NotInThisImage())
"""
RUN_CLI = BLOCKER + "from services.cli import entry\nentry()\n"


# ========================================================================= static checks


def test_compose_runs_the_router_and_every_service() -> None:
    assert set(compose()["services"]) == {"router", *SERVICES}


def test_the_router_is_the_official_image_of_the_zenoh_the_services_use() -> None:
    router = service("router")
    image, _, tag = router["image"].partition(":")
    assert image == "eclipse/zenoh" and re.fullmatch(r"\d+\.\d+\.\d+", tag), router["image"]
    local = md.version("eclipse-zenoh")
    assert tag.split(".")[:2] == local.split(".")[:2], (
        f"the router image {tag} and the eclipse-zenoh tested here ({local}) differ"
    )
    for name in SERVICES:
        assert dockerfile(name).args.get("ZENOH_VERSION") == tag, name
        assert service(name)["build"]["args"]["ZENOH_VERSION"] == tag, name
    args = zenohd_parser().parse_args([str(a) for a in router["command"]])
    assert args.listen == [f"tcp/0.0.0.0:{ROUTER_PORT}"] and not args.connect
    assert args.no_multicast_scouting, "multicast scouting must be off (it does not cross Docker)"
    assert router["restart"] in RESTART_POLICIES
    # health: the REST plugin, bound to the container's loopback only, answers the check
    (rest,) = args.rest_http_port
    host, _, port = rest.rpartition(":")
    assert host == "127.0.0.1", "keep the router's REST API (it can write the key space) private"
    test = health_test(router)
    assert test[0] == "wget", test
    url = urlsplit(test[-1])
    assert (url.hostname, url.port) == ("127.0.0.1", int(port)) and url.path.startswith("/@/")
    assert [p[2] for p in published(router)] == [ROUTER_PORT]


@pytest.mark.parametrize("name", SERVICES)
def test_each_service_builds_from_its_dockerfile_with_a_real_command(name: str) -> None:
    svc = service(name)
    df = dockerfile(name)
    assert df.args["SERVICE"] == name and df.env()["PROMPTSERVO_SERVICE"] == name
    assert df.exec_form("ENTRYPOINT") == ENTRYPOINT
    assert df.copies()[ENTRYPOINT[0]] == "deploy/entrypoint.sh"
    assert df.exec_form("CMD") == [], "no CMD: the entrypoint runs the image's own service"
    assert (ROOT / "services" / "__main__.py").is_file()
    for where, command in (
        ("compose", [str(c) for c in svc["command"]]),
        ("the entrypoint's default", entrypoint_command(df.env())),
    ):
        args = parse(command, f"{name} ({where})")
        assert command[: len(SUBCOMMAND[name])] == SUBCOMMAND[name]
        assert callable(args.func)
        # the bus: a client of the router only, multicast off, waiting for the router
        assert args.mode == "client", f"{name} ({where}) must join the router as a client"
        assert args.connect == [f"tcp/{ROUTER_HOST}:{ROUTER_PORT}"], args.connect
        assert args.no_multicast and not args.listen
        assert args.connect_wait and args.connect_wait >= 10
        assert args.zenoh_config is None or (ROOT / args.zenoh_config).is_file()
    assert svc["restart"] in RESTART_POLICIES
    assert svc.get("init") is True, "init: true reaps children and forwards SIGTERM"


def entrypoint_command(env: Mapping[str, str], *argv: str) -> list[str]:
    """What deploy/entrypoint.sh runs, through a stand-in ``python`` that prints its argv."""
    with __import__("tempfile").TemporaryDirectory() as tmp:
        fake = Path(tmp) / "python"
        fake.write_text('#!/bin/sh\nfor a in "$@"; do printf "%s\\n" "$a"; done\n')
        fake.chmod(0o755)
        sh = shutil.which("sh") or "/bin/sh"
        out = subprocess.run(
            [sh, str(ENTRYPOINT_SCRIPT), *argv],
            capture_output=True,
            text=True,
            env={**env, "PATH": f"{tmp}:/usr/bin:/bin"},
            timeout=10,
        )
    assert out.returncode == 0, out.stderr
    words = out.stdout.splitlines()
    assert words[:2] == ["-m", "services"], words
    return words[2:]


def test_the_entrypoint_passes_arguments_through() -> None:
    env = {"PROMPTSERVO_SERVICE": "composer"}
    assert entrypoint_command(env, "segmenter", "--help") == ["segmenter", "--help"]
    assert entrypoint_command(env, "a b", "") == ["a b", ""]  # quoting survives
    router = entrypoint_command({"PROMPTSERVO_SERVICE": "router"})
    args = parse(router, "router (the entrypoint's default)")
    assert router[0] == "router" and args.listen == [f"tcp/0.0.0.0:{ROUTER_PORT}"]


@pytest.mark.parametrize("name", BUS_SERVICES)
def test_bus_services_serve_metrics_and_health_on_9100(name: str) -> None:
    svc = service(name)
    args = parse([str(c) for c in svc["command"]], name)
    assert args.metrics_port == METRICS_PORT
    url = health_url(svc)
    assert (url.hostname, url.port, url.path) == ("127.0.0.1", args.metrics_port, "/healthz")
    assert str(METRICS_PORT) in [str(p) for p in svc.get("expose", [])]
    assert not svc.get("ports"), f"{name} is reached over the bus only; publish no ports"
    # the image's own HEALTHCHECK asks the port its environment gives the metrics server
    df = dockerfile(name)
    assert df.env()["PROMPTSERVO_METRICS_PORT"] == str(METRICS_PORT)
    (check,) = df.final("HEALTHCHECK")
    assert json.loads(check.split("CMD", 1)[1]) == ["python", HEALTHCHECK_BIN]


def test_the_gateway_health_check_and_port_agree() -> None:
    svc = service("gateway")
    args = parse([str(c) for c in svc["command"]], "gateway")
    assert args.host == "0.0.0.0"
    url = health_url(svc)
    assert (url.hostname, url.port, url.path) == ("127.0.0.1", args.port, "/healthz")
    assert [p[2] for p in published(svc)] == [args.port]
    df = dockerfile("gateway")
    (check,) = df.final("HEALTHCHECK")
    assert json.loads(check.split("CMD", 1)[1]) == ["python", HEALTHCHECK_BIN]
    # the image's own check (no URL argument) asks what the build argument names
    assert df.env()["PROMPTSERVO_HEALTHCHECK_URL"] == f"http://127.0.0.1:{args.port}/healthz"
    check_env = load_script("healthcheck").default_url
    assert check_env(df.env()) == f"http://127.0.0.1:{args.port}/healthz"
    assert check_env(dockerfile("sim").env()) == f"http://127.0.0.1:{METRICS_PORT}/healthz"


def test_published_ports_default_to_the_loopback() -> None:
    for name, svc in compose()["services"].items():
        for host, _, _ in published(svc):
            assert host == "127.0.0.1", f"{name}: publish on 127.0.0.1 unless told otherwise"


@functools.cache
def code_text() -> str:
    files = [*(ROOT / "services").rglob("*.py"), DEPLOY / "healthcheck.py"]
    return "\n".join(f.read_text() for f in files)


def read_by_the_code(name: str) -> bool:
    if re.search(rf"""["']{re.escape(name)}["']""", code_text()):
        return True
    return re.search(rf"\$\{{?{re.escape(name)}\b", ENTRYPOINT_SCRIPT.read_text()) is not None


def test_every_environment_variable_is_one_the_code_reads() -> None:
    unread = []
    for name, svc in compose()["services"].items():
        for var in environment(svc):
            if name == "router":
                assert var == "RUST_LOG", f"router: zenohd reads RUST_LOG only, not {var}"
            elif not read_by_the_code(var):
                unread.append(f"compose {name}: {var}")
    for name in SERVICES:
        for var in dockerfile(name).env():
            if not RUNTIME_ENV.match(var) and not read_by_the_code(var):
                unread.append(f"services/{name}/Dockerfile: {var}")
    assert not unread, "environment no code reads (a typo, or a setting not implemented yet):\n" + (
        "\n".join(unread)
    )
    assert environment(service("gateway"))["PROMPTSERVO_LOG_FORMAT"] in ("text", "json")


def test_the_gateway_keys_come_from_a_secret_and_its_tasks_live_on_a_volume() -> None:
    gw = service("gateway")
    env = environment(gw)
    secrets = compose()["secrets"]
    keys_file = PurePosixPath(env["PROMPTSERVO_API_KEYS_FILE"])
    assert keys_file.parent == PurePosixPath("/run/secrets")
    assert keys_file.name in gw["secrets"] and keys_file.name in secrets
    assert secrets[keys_file.name]["file"], "the secret must name its file"
    assert "PROMPTSERVO_API_KEYS" not in env, "keep keys out of the compose file"
    mounts = volume_mounts(gw)
    db = PurePosixPath(env["PROMPTSERVO_DB"])
    assert any(db.is_relative_to(t) for t in mounts), f"{db} is not on a volume: {mounts}"
    assert set(mounts.values()) <= set(compose()["volumes"])
    default = PurePosixPath(secrets[keys_file.name]["file"])
    ignored = (DEPLOY / ".gitignore").read_text().split()
    assert f"/{default.parts[0]}/" in ignored, f"deploy/.gitignore must ignore {default.parent}/"


def test_the_sim_writes_its_runs_to_a_volume_and_runs_the_scene_of_the_drive_prompt() -> None:
    from services.sim.robot import SimRobot
    from services.sim.scenes import load_grasp_scene

    sim = service("sim")
    args = parse([str(c) for c in sim["command"]], "sim")
    mounts = volume_mounts(sim)
    assert any(PurePosixPath(args.out).is_relative_to(t) for t in mounts), (args.out, mounts)
    assert set(mounts.values()) <= set(compose()["volumes"])
    prompt = load_script("drive_task").build_parser().parse_args([]).prompt
    res = SimRobot("robot-0", load_grasp_scene(args.scene), video=False).resolve(prompt)
    target, why = res.object_id, res.reason
    assert target is not None, (
        f"drive_task's prompt {prompt!r} fits no object of {args.scene}: {why}"
    )


def test_dependencies_wait_for_a_healthy_router_and_every_service_has_a_health_check() -> None:
    services = compose()["services"]
    for name, svc in services.items():
        health_test(svc)
        hc = svc["healthcheck"]
        for key in ("interval", "timeout", "retries", "start_period"):
            assert key in hc, f"{name}: healthcheck.{key}"
        deps = svc.get("depends_on") or {}
        assert isinstance(deps, dict), f"{name}: depends_on with conditions"
        if name != "router":
            assert deps.get("router", {}).get("condition") == "service_healthy", name
        for dep, cond in deps.items():
            assert dep in services and dep != name, (name, dep)
            assert cond["condition"] in ("service_started", "service_healthy")
            if cond["condition"] == "service_healthy":
                assert services[dep].get("healthcheck"), f"{name} waits for {dep}'s health"

    def visit(name: str, path: tuple[str, ...]) -> None:
        assert name not in path, f"depends_on cycle: {' -> '.join((*path, name))}"
        for dep in services[name].get("depends_on") or {}:
            visit(dep, (*path, name))

    for name in services:
        visit(name, ())


def test_the_virtual_environment_is_stored_once_and_no_layer_holds_a_wheel() -> None:
    """A build stage copied into the runtime stage stored each venv twice on the build host (the
    disk filled up in CI); the torch wheel travels over the host's loopback, not in a layer."""
    df = Dockerfile.read(DOCKERFILE)
    runs = df.final("RUN")
    assert any("python -m venv /opt/venv" in r for r in runs), "the venv is made in the image"
    assert not any("/opt/venv" in c for c in df.all("COPY")), "no stage copies a venv"
    assert not any("wheels" in c or c.endswith(".whl") for c in df.context_sources())
    # the README pyproject names is a stand-in: an edit of the real one rebuilt every venv
    assert "README.md" not in df.context_sources() and "pyproject.toml" in df.context_sources()
    assert any("touch README.md" in r and "pip install" in r for r in runs)
    starts = [i for i, (kw, _) in enumerate(df.instructions) if kw == "FROM"]
    for a, b in zip(starts, [*starts[1:], len(df.instructions)], strict=True):
        labels = [rest for kw, rest in df.instructions[a:b] if kw == "LABEL"]
        assert "io.promptservo.image=${SERVICE}" in labels, "every stage is labelled"
    install = next(r for r in runs if "pip install" in r)
    assert '${TORCH_FIND_LINKS:+--find-links "$TORCH_FIND_LINKS"}' in install
    build = service("segmenter")["build"]
    assert build["network"] == "default" and build["args"]["TORCH_FIND_LINKS"] == ""  # unset
    raw = COMPOSE.read_text()
    assert "network: ${PROMPTSERVO_BUILD_NETWORK:-default}" in raw
    assert "TORCH_FIND_LINKS: ${PROMPTSERVO_TORCH_FIND_LINKS:-}" in raw
    for name in SERVICES:
        if name != "segmenter":
            assert "network" not in service(name)["build"], f"{name} builds on Docker's network"
    script = (DEPLOY / "compose-test.sh").read_text()
    prunes = [line.strip() for line in script.splitlines() if " prune " in line]
    assert prunes and all("--filter label=io.promptservo.image" in p for p in prunes), prunes


def test_the_segmenter_runs_the_baked_in_model() -> None:
    from services.segmenter.inference import DEFAULT_MODEL_DIR

    args = parse([str(c) for c in service("segmenter")["command"]], "segmenter")
    df = dockerfile("segmenter")
    assert "PROMPTSERVO_MODEL" not in df.env(), "the image's model is the code's default"
    # the code finds its model next to services/: in the image, /app/models/<name>
    app = PurePosixPath(df.copies_inverse()["services"])
    model = app.parent / DEFAULT_MODEL_DIR.relative_to(ROOT).as_posix()
    assert "COPY --from=models /stage/models /app/models" in [f"COPY {c}" for c in df.final("COPY")]
    assert "models/ /stage/models/" in df.all("COPY")
    assert any(
        '[ "${SERVICE}" != segmenter ]' in r and "rm -rf /stage/models/*" in r
        for r in df.all("RUN")
    ), "only the segmenter image carries the model"
    assert str(model).startswith("/app/models/")
    src = ROOT / DEFAULT_MODEL_DIR.relative_to(ROOT)
    assert (src / "config.json").is_file()
    weights = src / "model.safetensors"
    assert weights.is_file() and weights.stat().st_size > 100_000, "weights (not a pointer)"
    assert src.resolve() == (ROOT / "models" / "tabletop-tiny").resolve()
    assert args.checkpoint in (None, model) and not args.oracle
    assert args.device == "cpu"


@pytest.mark.parametrize("name", SERVICES)
def test_each_dockerfile_is_non_root_healthy_and_installs_only_its_extra(name: str) -> None:
    df = dockerfile(name)
    assert Dockerfile.read(DOCKERFILE).base_image() == "python:3.11-slim", "the default base"
    assert df.args["PYTHON_IMAGE"] in ("python:3.11-slim", ""), df.args  # compose's default
    assert installed_extra(df) == name
    torchless = not any(
        canonicalize_name(Requirement(r).name) == "torch" for r in extra_requirements(name)
    )
    assert torchless == (name != "segmenter")
    users = df.final("USER")
    assert users and users[-1] not in ("root", "0"), f"{df.path}: run as a non-root USER"
    assert df.final("HEALTHCHECK"), f"{df.path}: HEALTHCHECK"
    assert df.copies().get(HEALTHCHECK_BIN) == "deploy/healthcheck.py"
    workdir = df.final("WORKDIR")[-1]
    assert any(f"install -d -o {users[-1]}" in r and workdir in r for r in df.all("RUN")), (
        f"{df.path}: the WORKDIR {workdir} (volumes mount there) must belong to {users[-1]}"
    )
    for src in df.context_sources():
        path = ROOT / src
        assert path.exists(), f"{df.path}: COPY {src}: no such file in the build context"
        files = [path] if path.is_file() else [p for p in path.rglob("*") if p.is_file()]
        kept = [p for p in files if not dockerignored(p.relative_to(ROOT).as_posix())]
        assert kept, f"{df.path}: COPY {src}: .dockerignore excludes all of it"
        if src in ("pyproject.toml", "README.md", "deploy/healthcheck.py", "deploy/entrypoint.sh"):
            assert kept == files, f".dockerignore excludes {src}"


def test_dockerignore_keeps_secrets_caches_and_the_venv_out() -> None:
    for rel in (
        ".venv/bin/python",
        ".git/HEAD",
        "runs/sim/robot-0/report.json",
        "services/bus/__pycache__/keys.cpython-311.pyc",
        "deploy/secrets/api-keys",
        "deploy/zenoh/certs/ca.key",
        "deploy/zenoh/certs/usrpwd.txt",
        ".pytest_cache/v/cache/lastfailed",
        "models/other-model/model.safetensors",
    ):
        assert dockerignored(rel), rel
    for rel in ("services/bus/keys.py", "models/tabletop-tiny/config.json", "pyproject.toml"):
        assert not dockerignored(rel), rel


def test_the_gpu_overlay_gives_the_segmenter_a_gpu_and_changes_nothing_else() -> None:
    overlay = yaml.safe_load(GPU_OVERLAY.read_text())
    assert set(overlay) == {"services"} and set(overlay["services"]) == {"segmenter"}
    seg = overlay["services"]["segmenter"]
    assert set(seg) == {"command", "deploy"}
    (device,) = seg["deploy"]["resources"]["reservations"]["devices"]
    assert device["driver"] == "nvidia" and "gpu" in device["capabilities"]
    merged = load_compose(COMPOSE, GPU_OVERLAY)["services"]["segmenter"]
    base, gpu = (
        vars(parse([str(c) for c in s["command"]], "segmenter"))
        for s in (service("segmenter"), merged)
    )
    assert gpu.pop("device") == "cuda" and base.pop("device") == "cpu"
    assert base == gpu, "the overlay's command must be the base one with --device cuda"
    rest = {k: v for k, v in merged.items() if k not in ("command", "deploy")}
    assert rest == {k: v for k, v in service("segmenter").items() if k != "command"}


@pytest.mark.parametrize("name", SERVICES)
def test_each_service_imports_and_parses_with_only_its_extra(name: str) -> None:
    """What the container has: its extra's packages only (torch blocked outside the segmenter)."""
    blocked = blocked_modules(name)
    if name != "segmenter":
        assert "torch" in blocked
    assert "services" not in blocked and "numpy" not in blocked and "zenoh" not in blocked
    modules = [f"services.{name}.service"] if name != "gateway" else []
    modules += {"gateway": ["services.gateway.app", "services.gateway.zenoh_bus"]}.get(name, [])
    modules += {"sim": ["services.sim.robot", "services.sim.loop", "services.sim.recording"]}.get(
        name, []
    )
    code = BLOCKER + (
        "import importlib, json\n"
        "from services.cli import build_parser\n"
        f"args = build_parser().parse_args({[str(c) for c in service(name)['command']]!r})\n"
        f"for m in {modules!r}:\n"
        "    importlib.import_module(m)\n"
        "print(json.dumps(sorted(m for m in sys.modules if m.partition('.')[0] in _BLOCKED)))\n"
    )
    out = subprocess.run(
        [PY, "-c", code, ",".join(blocked)], capture_output=True, text=True, cwd=ROOT, timeout=60
    )
    assert out.returncode == 0, f"{name} needs a package outside its extra:\n{out.stderr}"
    assert json.loads(out.stdout.splitlines()[-1]) == []


def load_script(name: str) -> Any:
    """A stand-alone script of deploy/ as a module."""
    spec = importlib.util.spec_from_file_location(f"deploy_{name}", DEPLOY / f"{name}.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _compose_test(path: Path, **env: str) -> subprocess.CompletedProcess[str]:
    bash = shutil.which("bash")
    assert bash is not None
    env = {"PATH": str(path), "HOME": str(path), **env}
    return subprocess.run(
        [bash, str(DEPLOY / "compose-test.sh")], capture_output=True, text=True, env=env, timeout=30
    )


def test_compose_test_fails_loudly_where_docker_cannot_run(tmp_path: Path) -> None:
    # nothing on PATH: docker-setup.sh can neither find nor install Docker (nor, off root,
    # start it); the failure is a banner, not a line that scrolls past, and the status is not 0
    out = _compose_test(tmp_path)
    assert out.returncode == 3, out  # 3: Docker cannot run (CI may skip on exactly that)
    assert "DOCKER IS NOT AVAILABLE" in out.stderr and "=====" in out.stderr, out.stderr
    assert "compose-test: DOCKER UNAVAILABLE: Docker is not usable here" in out.stderr
    assert "tests/test_compose.py" in out.stderr


def test_compose_test_fails_clearly_without_docker(tmp_path: Path) -> None:
    out = _compose_test(tmp_path, PROMPTSERVO_DOCKER_SETUP="0")  # nothing on PATH: no docker
    assert out.returncode == 3, out
    assert "docker is not installed" in out.stderr and "tests/test_compose.py" in out.stderr
    for tool in ("grep", "tail"):
        (tmp_path / tool).symlink_to(shutil.which(tool) or f"/usr/bin/{tool}")
    docker = tmp_path / "docker"  # a client whose daemon is not running, as here
    docker.write_text(
        "#!/bin/sh\necho 'Client:'\necho ' Version: 28'\necho\n"
        "echo 'Cannot connect to the Docker daemon at unix:///var/run/docker.sock.'\nexit 1\n"
    )
    docker.chmod(0o755)
    out = _compose_test(tmp_path, PROMPTSERVO_DOCKER_SETUP="0")
    assert out.returncode == 3, out
    assert "the Docker daemon is not reachable (Cannot connect to the Docker daemon" in out.stderr
    makefile = (ROOT / "Makefile").read_text()
    assert re.search(r"^compose-test:\n\tbash deploy/compose-test\.sh$", makefile, re.M)
    assert re.search(r"^\.PHONY:.*\bcompose-test\b", makefile, re.M)


def test_the_local_router_overlay_builds_the_projects_router_with_the_same_zenoh() -> None:
    merged = load_compose(COMPOSE, LOCAL_ROUTER)
    router = merged["services"]["router"]
    assert router["image"].startswith("promptservo/router")
    df = dockerfile("router", router)
    assert (df.args["SERVICE"], installed_extra(df)) == ("router", "bus")
    assert df.args["ZENOH_VERSION"] == service("router")["image"].partition(":")[2]
    assert not any(
        canonicalize_name(Requirement(r).name) == "torch" for r in extra_requirements("bus")
    )
    args = parse([str(c) for c in router["command"]], "router (local overlay)")
    assert args.listen == [f"tcp/0.0.0.0:{ROUTER_PORT}"] and args.no_multicast
    test = health_test(router)
    assert test == ["python", HEALTHCHECK_BIN, f"tcp://127.0.0.1:{ROUTER_PORT}"]
    assert df.env()["PROMPTSERVO_HEALTHCHECK_URL"] == f"tcp://127.0.0.1:{ROUTER_PORT}"
    # everything else of the router (ports, restart, init) is the base file's
    assert published(router) == published(service("router"))
    others = {k: v for k, v in merged["services"].items() if k != "router"}
    assert others == {k: v for k, v in compose()["services"].items() if k != "router"}


def test_the_healthcheck_tcp_url_asks_only_whether_the_port_listens() -> None:
    check = load_script("healthcheck").check
    with socket.socket() as srv:
        srv.bind(("127.0.0.1", 0))
        srv.listen(1)
        port = srv.getsockname()[1]
        assert check(f"tcp://127.0.0.1:{port}", 2.0) is None
    assert "refused" in (check(f"tcp://127.0.0.1:{port}", 2.0) or "")
    assert "expected tcp://HOST:PORT" in (check("tcp://nohost", 1.0) or "")


@functools.cache
def mtls() -> dict[str, Any]:
    return load_compose(MTLS, env={"PROMPTSERVO_CERTS": "/certs"})


def test_the_mtls_stack_runs_every_service_over_mutual_tls_with_only_its_own_key() -> None:
    model = mtls()
    svcs = model["services"]
    assert set(svcs) == {"router", "segmenter-a", "segmenter-b", "composer", "servo", "sim",
                         "gateway"}  # fmt: skip
    router = svcs["router"]
    rargs = parse([str(c) for c in router["command"]], "mtls router")
    assert rargs.zenoh_config == "deploy/zenoh/router-mtls.json5"
    assert rargs.listen == [f"tls/0.0.0.0:{ROUTER_PORT}"]
    for name, svc in svcs.items():
        mounts = {}
        for v in svc.get("volumes") or []:
            src, dst, mode = v.rsplit(":", 2)
            assert mode == "ro", f"{name}: mount {v} read-only"
            mounts[dst] = src
        args = parse([str(c) for c in svc["command"]], f"mtls {name}")
        assert args.zenoh_config and (ROOT / args.zenoh_config).is_file(), name
        assert f"/data/{args.zenoh_config}" in mounts, f"{name} does not mount its config"
        cfg = (ROOT / args.zenoh_config).read_text()
        named = set(re.findall(r'"(deploy/zenoh/certs/[^"]+)"', cfg))
        certs = {d for d in mounts if "/certs/" in d}
        assert certs == {f"/data/{n}" for n in named}, f"{name} mounts {certs}, names {named}"
        ident = "router" if name == "router" else name.split("-")[0]
        for d in certs:
            assert PurePosixPath(d).stem in ("ca", ident), f"{name} holds another's key: {d}"
            assert mounts[d].startswith("/certs/"), mounts[d]
        assert not any(d.endswith("ca.key") for d in mounts), f"{name} must not hold the CA key"
        if name != "router":
            assert args.connect == [f"tls/{ROUTER_HOST}:{ROUTER_PORT}"], (name, args.connect)
            assert "enable_mtls: true" in cfg
    for seg in ("segmenter-a", "segmenter-b"):
        assert svcs[seg]["networks"] == ["gpu"], "the segmenters reach only the router"
        assert "lease: 1000" in (ROOT / "deploy/zenoh/client-segmenter-remote.json5").read_text()
    assert set(router["networks"]) == {"robot", "gpu"}
    assert all(svcs[n]["networks"] == ["robot"] for n in ("composer", "servo", "sim", "gateway"))
    assert model["networks"]["gpu"].get("internal") is True
    for host, _, _ in published(svcs["gateway"]):
        assert host == "127.0.0.1"
    assert not any(published(s) for n, s in svcs.items() if n != "gateway")


def test_the_remote_segmenter_config_is_client_segmenter_plus_a_short_lease() -> None:
    def strip(path: Path) -> list[str]:
        lines = [ln.strip() for ln in path.read_text().splitlines()]
        return [ln for ln in lines if ln and not ln.startswith("//")]

    base = strip(DEPLOY / "zenoh" / "client-segmenter.json5")
    remote = strip(DEPLOY / "zenoh" / "client-segmenter-remote.json5")
    assert [ln for ln in remote if not ln.startswith("tx:")] == base


# ========================================================================= the topology, locally


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class Local:
    """How one compose service runs here: its argv, environment, folder and health check."""

    name: str
    argv: list[str]
    env: dict[str, str]
    cwd: str
    health: list[str] | None
    ports: dict[int, int]


class Translation:
    """Container names, ports and paths -> this machine's (free ports, a temporary folder)."""

    def __init__(self, model: Mapping[str, Any], tmp: Path) -> None:
        self.model = model
        self.tmp = tmp
        self.router_port = free_port()
        self.ports: dict[str, dict[int, int]] = {}
        for name in SERVICES:
            svc = model["services"][name]
            inside = {METRICS_PORT} if name in BUS_SERVICES else set()
            inside |= {p[2] for p in published(svc)}
            self.ports[name] = {p: free_port() for p in inside}
        (tmp / "secrets").mkdir()
        self.key = secrets.token_urlsafe(32)
        for secret in model.get("secrets", {}):
            (tmp / "secrets" / secret).write_text(f"# local test key\n{self.key}\n")

    def paths(self, name: str) -> dict[str, str]:
        """Container path -> local path: volumes, secrets, the image's COPYs and WORKDIR."""
        svc = self.model["services"][name]
        out = {t: str(self.tmp / "volumes" / v) for t, v in volume_mounts(svc).items()}
        out |= {f"/run/secrets/{s}": str(self.tmp / "secrets" / s) for s in svc.get("secrets", [])}
        df = dockerfile(name)
        out |= {dest: str(ROOT / src) for dest, src in df.copies().items()}
        workdir = df.final("WORKDIR")[-1]
        out.setdefault(workdir, str(self.tmp / "workdirs" / name))
        return out

    def value(self, name: str, text: str) -> str:
        text = text.replace(f"{ROUTER_HOST}:{ROUTER_PORT}", f"127.0.0.1:{self.router_port}")
        text = text.replace("0.0.0.0", "127.0.0.1")
        for inside, local in sorted(self.paths(name).items(), key=lambda kv: -len(kv[0])):
            if text == inside or text.startswith(inside.rstrip("/") + "/"):
                return local + text[len(inside) :]
        return text

    def port_flags(self, name: str, argv: list[str]) -> list[str]:
        out = list(argv)
        for i, tok in enumerate(out[:-1]):
            if tok in ("--metrics-port", "--port") and int(out[i + 1]) in self.ports[name]:
                out[i + 1] = str(self.ports[name][int(out[i + 1])])
        return out

    def url(self, name: str, url: str) -> str:
        parts = urlsplit(url)
        assert parts.port in self.ports[name], f"{name}: health check on {parts.port}?"
        netloc = f"{parts.hostname}:{self.ports[name][parts.port]}"
        return urlunsplit(parts._replace(netloc=netloc))

    def local(self, name: str) -> Local:
        svc = self.model["services"][name]
        df = dockerfile(name)
        argv = [self.value(name, str(c)) for c in svc["command"]]
        argv = self.port_flags(name, argv)
        env: dict[str, str] = {}
        for k, v in {**df.env(), **environment(svc)}.items():
            if RUNTIME_ENV.match(k):
                continue
            env[k] = self.value(name, v)
            if k == "PROMPTSERVO_METRICS_PORT" and int(v) in self.ports[name]:
                env[k] = str(self.ports[name][int(v)])
            if k == "PROMPTSERVO_GATEWAY_PORT" and int(v) in self.ports[name]:
                env[k] = str(self.ports[name][int(v)])
        entry = df.exec_form("ENTRYPOINT")
        assert entry == ENTRYPOINT  # it runs `python -m services ARGS`, as RUN_CLI does here
        blocked = ",".join(blocked_modules(installed_extra(df)))
        test = health_test(svc)
        script = self.paths(name)[test[1]]
        health = [PY, script, self.url(name, test[2])]
        cwd = self.paths(name)[df.final("WORKDIR")[-1]]
        return Local(name, [PY, "-c", RUN_CLI, blocked, *argv], env, cwd, health, self.ports[name])

    def router(self) -> list[str]:
        """zenohd's flags as ``promptservo router`` flags (the same Zenoh router, in Python)."""
        args = zenohd_parser().parse_args(
            [str(c) for c in self.model["services"]["router"]["command"]]
        )
        argv = [PY, "-m", "services", "router"]
        for ep in args.listen:
            argv += [
                "--listen",
                ep.replace(f"0.0.0.0:{ROUTER_PORT}", f"127.0.0.1:{self.router_port}"),
            ]
        if args.no_multicast_scouting:
            argv.append("--no-multicast")
        return argv


def start_order(model: Mapping[str, Any]) -> list[str]:
    order: list[str] = []

    def visit(name: str) -> None:
        for dep in model["services"][name].get("depends_on") or {}:
            visit(dep)
        if name not in order:
            order.append(name)

    for name in model["services"]:
        visit(name)
    return order


@pytest.fixture
def topology(
    tmp_path: Path,
) -> Iterator[tuple[Supervisor, io.StringIO, Translation, dict[str, Local]]]:
    model = compose()
    tr = Translation(model, tmp_path)
    check = load_script("healthcheck").check
    log = io.StringIO()
    sup = Supervisor(log, grace_s=10.0, tail_lines=120)  # room for a straggler's stacks
    locals_: dict[str, Local] = {}
    try:
        for name in start_order(model):
            if name == "router":
                ready = functools.partial(port_open, "127.0.0.1", tr.router_port)
                sup.start(ProcessSpec("router", tr.router(), ready=ready, stack_dump=True))
                sup.wait_ready(30, ["router"])
                continue
            loc = locals_[name] = tr.local(name)
            Path(loc.cwd).mkdir(parents=True, exist_ok=True)
            url = loc.health[2] if loc.health else ""
            sup.start(
                ProcessSpec(
                    name,
                    loc.argv,
                    env=loc.env,
                    cwd=loc.cwd,
                    ready=lambda u=url: check(u, 1.0) is None,
                    stack_dump=True,
                )
            )
        sup.wait_ready(90)
    except StartupError as exc:
        sup.stop()
        pytest.fail(f"{exc}\n--- all logs ---\n{log.getvalue()[-6000:]}")
    yield sup, log, tr, locals_
    sup.stop()


def test_the_compose_topology_runs_as_local_processes_and_drives_a_task(topology: Any) -> None:
    sup, log, tr, locals_ = topology

    def tail() -> str:
        return "\n".join(log.getvalue().splitlines()[-80:])

    for name, loc in locals_.items():  # the compose health checks themselves, as commands
        assert loc.health is not None
        out = subprocess.run(loc.health, capture_output=True, text=True, timeout=20)
        assert out.returncode == 0, f"{name}'s health check failed: {out.stderr}\n{tail()}"
    gw_port = tr.ports["gateway"][8000]
    drive = subprocess.run(
        [
            PY,
            str(DEPLOY / "drive_task.py"),
            "--url",
            f"http://127.0.0.1:{gw_port}",
            "--key-file",
            str(tr.tmp / "secrets" / "api_keys"),
            "--check-auth",
            "--ready-timeout",
            "30",
            "--timeout",
            "90",
        ],
        capture_output=True,
        text=True,
        timeout=150,
    )
    assert drive.returncode == 0, f"{drive.stderr}\n{drive.stdout}\n--- services ---\n{tail()}"
    task = json.loads(drive.stdout.splitlines()[-1])
    assert task["state"] == "succeeded", task
    # the sim wrote the task's report where the compose file mounts its volume
    sim_out = parse([str(c) for c in service("sim")["command"]], "sim").out
    report = Path(tr.value("sim", sim_out)) / task["robot"] / task["id"] / "report.json"
    deadline = time.monotonic() + 10
    while not report.is_file():  # written as the sim closes the episode, just after the verdict
        assert time.monotonic() < deadline, f"no sim report at {report}\n{tail()}"
        time.sleep(0.1)
    rep = json.loads(report.read_text())
    assert rep["success"] and rep["correct"] is True and rep["grasped"].startswith("banana"), rep
    # the gateway kept the task in its SQLite file on the volume
    db = Path(locals_["gateway"].env["PROMPTSERVO_DB"])
    assert db.is_file() and db.is_relative_to(tr.tmp / "volumes")
    codes = sup.stop()
    unclean = [name for name, code in codes.items() if code != 0]
    # each unclean child's own last lines first (its stacks, if it hung): a long log is cut
    # in the middle, and the whole log's tail is mostly the others' shutdown
    own = "\n".join(f"--- {name} ---\n" + "\n".join(sup.tail(name)) for name in unclean)
    assert codes and not unclean, f"unclean exits {codes}\n{own}\n--- all ---\n{tail()}"
