"""``promptservo gateway``: the REST gateway on the bus. Registration declares arguments only;
the handler imports FastAPI, uvicorn and Zenoh when it runs (and never torch)."""

from __future__ import annotations

import argparse
import os

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8000
ENV_HOST = "PROMPTSERVO_GATEWAY_HOST"
ENV_PORT = "PROMPTSERVO_GATEWAY_PORT"
LOG_LEVELS = ("critical", "error", "warning", "info", "debug")


def _port(text: str) -> int:
    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"port {text!r} is not a number") from None
    if not 0 < port < 65536:
        raise argparse.ArgumentTypeError(f"port {port} is outside 1-65535")
    return port


def _address(args: argparse.Namespace) -> tuple[str, int]:
    from services.cli import CliError

    host = args.host or os.environ.get(ENV_HOST, "").strip() or DEFAULT_HOST
    if args.port is not None:
        return host, args.port
    raw = os.environ.get(ENV_PORT, "").strip()
    try:
        return host, _port(raw) if raw else DEFAULT_PORT
    except argparse.ArgumentTypeError as exc:
        raise CliError(f"{ENV_PORT}: {exc}") from None


def run(args: argparse.Namespace) -> int:
    """Serve until SIGTERM/SIGINT; 0 after a clean shutdown, 1 if the server could not start."""
    import logging

    import uvicorn

    from services.bus.runtime import install_signal_handlers
    from services.bus.session import BusConfigError, BusSettings
    from services.cli import CliError
    from services.gateway.app import create_app
    from services.gateway.settings import (
        DEFAULT_REQUIRED_SERVICES,
        DEFAULT_WATCHED_SERVICES,
        GatewaySettings,
    )
    from services.gateway.zenoh_bus import ZenohGatewayBus

    host, port = _address(args)
    required = tuple(args.require) if args.require else DEFAULT_REQUIRED_SERVICES
    try:
        settings = GatewaySettings(
            required_services=required,
            robot_timeout_s=args.robot_timeout,
            ack_timeout_s=args.ack_timeout,
            status_timeout_s=args.status_timeout,
        )
    except ValueError as exc:
        raise CliError(str(exc)) from None
    logging.basicConfig(
        level=args.log_level.upper(),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    # uvicorn handles SIGTERM/SIGINT itself, then re-raises the signal once it has shut down;
    # with these handlers in place that second delivery is absorbed and the exit status is 0.
    stop = install_signal_handlers()
    try:
        bus = ZenohGatewayBus.open(
            BusSettings.from_args(args),
            instance=args.instance,
            services=tuple(dict.fromkeys((*DEFAULT_WATCHED_SERVICES, *required))),
            give_up_s=settings.ack_timeout_s,
        )
    except (BusConfigError, ValueError) as exc:
        raise CliError(str(exc)) from None
    try:
        if stop.is_set():
            return 0
        server = uvicorn.Server(
            uvicorn.Config(
                create_app(bus, settings),
                host=host,
                port=port,
                log_level=args.log_level,
                lifespan="on",
            )
        )
        server.run()
        return 0 if server.started else 1
    finally:
        bus.close()


DESCRIPTION = (
    "Serve the promptservo REST API: POST /v1/tasks sends a prompt to a robot, "
    "GET /v1/tasks/{id} follows it, DELETE cancels it; GET /v1/robots and /v1/services "
    "show what is on the bus; /docs has the OpenAPI documentation. Stops cleanly on "
    "SIGTERM or Ctrl-C. Never imports torch."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The flags of ``promptservo gateway`` and ``python -m services.gateway``."""
    from services.bus.session import add_bus_arguments

    p.add_argument(
        "--host",
        default=None,
        help=f"address to listen on (default {ENV_HOST} or {DEFAULT_HOST}; 0.0.0.0 for all)",
    )
    p.add_argument(
        "--port",
        type=_port,
        default=None,
        help=f"HTTP port (default {ENV_PORT} or {DEFAULT_PORT})",
    )
    p.add_argument(
        "--require",
        action="append",
        metavar="SERVICE",
        default=None,
        help="a service a task needs (repeatable; default: segmenter, composer, servo)",
    )
    p.add_argument(
        "--robot-timeout",
        type=float,
        default=3.0,
        metavar="SECONDS",
        help="a robot is connected while its last joint state is this recent (3)",
    )
    p.add_argument(
        "--ack-timeout",
        type=float,
        default=10.0,
        metavar="SECONDS",
        help="fail a task no servo acknowledges within this long (10)",
    )
    p.add_argument(
        "--status-timeout",
        type=float,
        default=30.0,
        metavar="SECONDS",
        help="fail an active task whose servo is silent this long; 0 waits forever (30)",
    )
    p.add_argument(
        "--instance",
        default=None,
        help="instance id of the liveliness token (default gw-<host>-<pid>)",
    )
    p.add_argument("--log-level", choices=LOG_LEVELS, default="info", help="log level (info)")
    add_bus_arguments(p)
    p.set_defaults(func=run)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "gateway",
        help="run the REST gateway (tasks, robots, services) on the bus",
        description=DESCRIPTION,
    )
    add_arguments(p)
