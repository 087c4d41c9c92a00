"""``promptservo up``: the router and every service as separate OS processes on this machine.

Order: the router (ready when its port accepts), then segmenter(s), composer, servo, sim and
the gateway, all joining the router as Zenoh clients with multicast off (what works across
hosts works here). A service is ready when its liveliness token
``promptservo/alive/<service>/<instance>`` is seen (instance ids are given explicitly, so the
right process is checked); the gateway also when its HTTP port accepts. The first child that
exits early or is not ready in time is named, with its last log lines. Then the supervisor
streams their prefixed logs until Ctrl-C / SIGTERM, restarting any child that dies (with a
backoff; :meth:`~services.launcher.supervisor.Supervisor.supervise`), and at the end stops them
all. Each child's state, restart count and last exit go to ``OUT/supervisor.json``, which the
gateway serves in ``GET /v1/services``. Children die with ``up``, even on SIGKILL.

The bus is closed (unless ``--insecure-bus``): ``up`` writes fresh per-service passwords and
the router's access control to ``OUT/bus`` (:mod:`services.launcher.buslock`), so a process on
this machine without a service's password cannot join the bus, and each service may only
publish its own topics.

The gateway is never started open by accident: unless ``--no-auth`` or ``--api-keys-file`` is
given, ``up`` uses the API key in ``OUT/gateway-api-key``, writing a fresh random one (mode
0600) when there is none; the demo client reads it from there. Its tasks go to
``--gateway-db`` (default ``OUT/gateway.sqlite3``).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import sys
import threading
from collections.abc import Callable
from pathlib import Path

from services.bus.supervision import ENV_SUPERVISOR_STATUS, write_status
from services.launcher.buslock import BusFiles, write_bus_files
from services.launcher.supervisor import (
    ChildStatus,
    ProcessSpec,
    StartupError,
    Supervisor,
    port_open,
)

__all__ = [
    "API_KEY_FILE",
    "STATUS_FILE",
    "add_arguments",
    "build_specs",
    "ensure_key",
    "gateway_key_file",
    "run_up",
]

LOOPBACK = "127.0.0.1"
API_KEY_FILE = "gateway-api-key"
"""Name of the generated key file in ``--out``."""
STATUS_FILE = "supervisor.json"
"""Name of the process status file in ``--out`` (read by the gateway)."""
DB_FILE = "gateway.sqlite3"
UP_SHUTDOWN_DEADLINE_S = 30.0
"""``up`` stops its children first (each within the supervisor's grace), so it gets longer."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robots", type=int, default=1, help="simulated robots (1)")
    p.add_argument("--port", type=int, default=7447, help="Zenoh router port on 127.0.0.1 (7447)")
    p.add_argument("--gateway-port", type=int, default=8000, help="REST gateway port (8000)")
    p.add_argument(
        "--gateway-host", default=LOOPBACK, help="REST gateway address (127.0.0.1; 0.0.0.0: all)"
    )
    p.add_argument(
        "--out", default="runs/sim", metavar="DIR", help="sim videos and plots (runs/sim)"
    )
    p.add_argument("--scene", default="seed:0", help="sim scene: seed:S (robot i: S+i) or FILE")
    p.add_argument("--segmenters", type=int, default=1, help="segmenter instances (1)")
    p.add_argument("--device", default="cpu", help="segmenter torch device (cpu)")
    p.add_argument("--checkpoint", default=None, metavar="DIR", help="segmenter model folder")
    p.add_argument(
        "--oracle",
        action="store_true",
        help="debug: the segmenter asks the sim for ground-truth masks instead of the model",
    )
    p.add_argument("--rate", type=float, default=10.0, help="sim camera/joint rate in Hz (10)")
    p.add_argument(
        "--camera-rate",
        type=float,
        default=0.0,
        metavar="HZ",
        help="free-running sim: physics on the wall clock, cameras at HZ, and the servo settles "
        "only its probes and servos on every new frame (0: lockstep, one frame per command; 0)",
    )
    p.add_argument("--no-gateway", action="store_true", help="do not start the gateway (bus only)")
    p.add_argument(
        "--gateway-log-level",
        default="warning",
        choices=("critical", "error", "warning", "info", "debug"),
        help="gateway log level (warning: no access log lines in the stream)",
    )
    p.add_argument(
        "--no-auth",
        action="store_true",
        help="start the gateway without API keys (this machine only; default: a generated key)",
    )
    p.add_argument(
        "--api-keys-file",
        default=None,
        metavar="FILE",
        help=f"the gateway's API keys (default: a fresh key written to OUT/{API_KEY_FILE})",
    )
    p.add_argument(
        "--gateway-db",
        default=None,
        metavar="PATH",
        help=f"the gateway's task database (default: OUT/{DB_FILE})",
    )
    p.add_argument(
        "--rate-limit",
        default=None,
        metavar="N/s",
        help="the gateway's per-key request rate (N/s, N/min, N/h; 0: off; default: its own)",
    )
    p.add_argument(
        "--insecure-bus",
        action="store_true",
        help="leave the local bus open: no passwords, no access control (any local process "
        "can then command the robots)",
    )
    p.add_argument(
        "--startup-timeout",
        type=float,
        default=120.0,
        metavar="S",
        help="how long every service may take to come up (120 s)",
    )


def _bus_flags(port: int, config: Path | None = None) -> list[str]:
    return [
        *(["--zenoh-config", str(config)] if config is not None else []),
        "--mode",
        "client",
        "--connect",
        f"tcp/{LOOPBACK}:{port}",
        "--no-multicast",
        "--connect-wait",
        "15",
    ]


LiveProbe = Callable[[str, str], bool]
"""``(service, instance) -> alive?``"""


def gateway_key_file(args: argparse.Namespace) -> Path:
    """Where the gateway's keys are: ``--api-keys-file``, else the generated ``OUT`` file."""
    return Path(args.api_keys_file) if args.api_keys_file else Path(args.out) / API_KEY_FILE


def ensure_key(path: Path) -> tuple[str, bool]:
    """The API key in ``path`` when it holds a usable one, else a fresh one written there;
    ``(key, reused)``. A key file others may read is not reused (it is replaced)."""
    from services.gateway.security import SecurityConfigError, load_key_file

    try:
        private = path.is_file() and (path.stat().st_mode & 0o077) == 0
        found = load_key_file(path) if private else []
    except (OSError, SecurityConfigError):
        found = []
    if found:
        return found[-1], True
    return write_new_key(path), False


def write_new_key(path: Path) -> str:
    """A fresh API key in ``path`` (owner-only permissions, replacing an older one)."""
    from services.gateway.security import new_api_key

    key = new_api_key()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(f"# API key of the gateway started by `promptservo up`\n{key}\n")
    os.replace(tmp, path)
    return key


def _gateway_auth_flags(args: argparse.Namespace) -> list[str]:
    if args.no_auth and args.api_keys_file:
        raise ValueError("--no-auth and --api-keys-file contradict each other: drop one")
    if args.no_auth:
        return ["--no-auth"]
    return ["--api-keys-file", str(gateway_key_file(args))]


def build_specs(
    args: argparse.Namespace,
    live: LiveProbe,
    python: str = sys.executable,
    bus_files: BusFiles | None = None,
) -> list[ProcessSpec]:
    """The children of ``up``, router first; ``live`` answers their liveliness probes;
    ``bus_files``: the closed bus's configs (None: an open bus)."""
    port = int(args.port)

    def flags(identity: str) -> list[str]:
        return _bus_flags(port, None if bus_files is None else bus_files.client(identity))

    m = [python, "-m"]
    router_cfg = [] if bus_files is None else ["--zenoh-config", str(bus_files.router)]
    specs = [
        ProcessSpec(
            "router",
            [
                *m,
                "services",
                "router",
                "--listen",
                f"tcp/{LOOPBACK}:{port}",
                "--no-multicast",
                *router_cfg,
            ],
            ready=lambda: port_open(LOOPBACK, port),
        )  # fmt: skip
    ]

    def probe(service: str, instance: str) -> Callable[[], bool]:
        return lambda: live(service, instance)

    for i in range(int(args.segmenters)):
        inst = f"segmenter-{i}"
        argv = [*m, "services.segmenter", "--instance", inst, "--device", args.device]
        argv += flags("segmenter")
        if args.oracle:
            argv.append("--oracle")
        elif args.checkpoint:
            argv += ["--checkpoint", args.checkpoint]
        name = "segmenter" if args.segmenters == 1 else inst
        specs.append(ProcessSpec(name, argv, ready=probe("segmenter", inst)))
    specs.append(
        ProcessSpec(
            "composer",
            [*m, "services.composer", "--instance", "composer-0", *flags("composer")],
            ready=probe("composer", "composer-0"),
        )
    )
    settle = ["--settle", "probing"] if args.camera_rate > 0 else []
    specs.append(
        ProcessSpec(
            "servo",
            [*m, "services.servo", "--instance", "servo-0", *settle, *flags("servo")],
            ready=probe("servo", "servo-0"),
        )
    )
    specs.append(
        ProcessSpec(
            "sim",
            [
                *m,
                "services.sim",
                "--instance",
                "sim-0",
                "--robots",
                str(args.robots),
                "--scene",
                args.scene,
                "--rate",
                str(args.rate),
                "--camera-rate",
                str(args.camera_rate),
                "--out",
                str(Path(args.out)),
                *flags("sim"),
            ],
            ready=probe("sim", "sim-0"),
        )
    )
    if not args.no_gateway:
        gport = int(args.gateway_port)
        host = LOOPBACK if args.gateway_host in ("0.0.0.0", "::") else args.gateway_host
        gw_live = probe("gateway", "gateway-0")
        specs.append(
            ProcessSpec(
                "gateway",
                [
                    *m,
                    "services.gateway",
                    "--instance",
                    "gateway-0",
                    "--host",
                    args.gateway_host,
                    "--port",
                    str(gport),
                    "--log-level",
                    args.gateway_log_level,
                    *_gateway_auth_flags(args),
                    "--db",
                    str(args.gateway_db or Path(args.out) / DB_FILE),
                    *(["--rate-limit", args.rate_limit] if args.rate_limit is not None else []),
                    *flags("gateway"),
                ],
                env={
                    ENV_SUPERVISOR_STATUS: str((Path(args.out) / STATUS_FILE).resolve()),
                    # the task artifacts the gateway serves are the sim's runs
                    "PROMPTSERVO_ARTIFACTS": str(Path(args.out).resolve()),
                },
                ready=lambda: port_open(host, gport) and gw_live(),
            )
        )
    # every child is a promptservo service, which prints its stacks on the dump signal
    return [dataclasses.replace(spec, stack_dump=True) for spec in specs]


def run_up(args: argparse.Namespace, stop: threading.Event | None = None) -> int:
    """Start everything, wait until live, stream logs until stopped; returns an exit status."""
    from services.bus.runtime import LivelinessWatcher, ShutdownFlag, install_signal_handlers
    from services.bus.session import BusSettings, open_session

    if args.robots < 1 or args.segmenters < 1:
        print("promptservo up: --robots and --segmenters must be >= 1", file=sys.stderr)
        return 2
    if args.no_auth and args.api_keys_file:
        print("promptservo up: --no-auth and --api-keys-file: drop one", file=sys.stderr)
        return 2
    key_note = ""
    if not args.no_gateway:
        if args.no_auth:
            key_note = "; gateway auth OFF (--no-auth)"
        elif args.api_keys_file:
            key_note = f"; gateway API keys from {args.api_keys_file}"
        else:
            path = gateway_key_file(args)
            try:
                _, reused = ensure_key(path)
            except OSError as exc:
                print(f"promptservo up: cannot write the API key to {path}: {exc}", file=sys.stderr)
                return 2
            key_note = (
                f"; gateway API key in {path} ({'kept from an earlier start' if reused else 'new'}"
                f'; curl -H "Authorization: Bearer $(tail -n1 {path})")'
            )
    endpoint = f"tcp/{LOOPBACK}:{args.port}"
    bus_files: BusFiles | None = None
    if not args.insecure_bus:
        try:
            bus_files = write_bus_files(Path(args.out), endpoint, endpoint)
        except OSError as exc:
            print(f"promptservo up: cannot write the bus credentials: {exc}", file=sys.stderr)
            return 2
    flag: ShutdownFlag | threading.Event = (
        stop if stop is not None else install_signal_handlers(deadline_s=UP_SHUTDOWN_DEADLINE_S)
    )
    sup = Supervisor()
    watchers: dict[str, LivelinessWatcher] = {}
    session = None

    def live(service: str, instance: str) -> bool:
        if session is None:
            return False
        w = watchers.get(service)
        if w is None:
            w = watchers[service] = LivelinessWatcher(session, service)
        return instance in w.instances

    specs = build_specs(args, live, bus_files=bus_files)
    status_path = Path(args.out) / STATUS_FILE

    def report(states: list[ChildStatus]) -> None:
        write_status(status_path, states, bus="open" if bus_files is None else "closed")

    code = 0
    try:
        router, rest = specs[0], specs[1:]
        if bus_files is None:
            sup.emit("up", "the bus is OPEN (--insecure-bus): any local process can command the "
                     "robots and start tasks")  # fmt: skip
        else:
            sup.emit("up", f"the bus is closed: per-service passwords and access control in "
                     f"{bus_files.folder}")  # fmt: skip
        sup.start(router)
        sup.wait_ready(min(30.0, args.startup_timeout), ["router"], stop=flag)  # type: ignore[arg-type]
        settings = BusSettings(
            mode="client",
            connect=(endpoint,),
            multicast=False,
            connect_wait_s=10.0,
            config_file=None if bus_files is None else str(bus_files.client("launcher")),
        )
        session = open_session(settings)
        for spec in rest:
            sup.start(spec)
        sup.wait_ready(args.startup_timeout, stop=flag)  # type: ignore[arg-type]
        where = (
            f"; REST API at http://{args.gateway_host}:{args.gateway_port} (docs: /docs){key_note}"
            if not args.no_gateway
            else ""
        )
        sup.emit("up", f"all {len(specs)} processes are live{where}; Ctrl-C stops them")
        sup.supervise(flag, on_change=report)  # type: ignore[arg-type]
    except StartupError as exc:
        if flag.is_set():  # stopped (Ctrl-C, SIGTERM) while the services were coming up
            code = 0
        else:
            print(f"promptservo up: {exc}", file=sys.stderr, flush=True)
            code = 1
    except KeyboardInterrupt:
        code = 130
    finally:
        sup.emit("up", "stopping")
        for w in watchers.values():
            w.close()
        if session is not None:
            session.close()
        statuses = sup.stop()
        sup.emit("up", "stopped: " + ", ".join(f"{k}={v}" for k, v in statuses.items()))
        with contextlib.suppress(OSError):
            report(sup.statuses())
    return code
