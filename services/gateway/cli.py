"""``promptservo gateway``: the REST gateway on the bus. Registration declares arguments only;
the handler imports FastAPI, uvicorn and Zenoh when it runs (and never torch).

It refuses to start without API keys unless told ``--no-auth`` (or ``PROMPTSERVO_AUTH=off``),
and keeps its tasks in SQLite (``--db``, ``PROMPTSERVO_DB``, default ``runs/gateway.sqlite3``).
"""

from __future__ import annotations

import argparse
import os

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8000
ENV_HOST = "PROMPTSERVO_GATEWAY_HOST"
ENV_PORT = "PROMPTSERVO_GATEWAY_PORT"
LOG_LEVELS = ("critical", "error", "warning", "info", "debug")
LOOPBACK_HOSTS = ("127.0.0.1", "::1", "localhost")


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


def _db_path(args: argparse.Namespace) -> str:
    from services.gateway.settings import DEFAULT_DB, ENV_DB

    return args.db or os.environ.get(ENV_DB, "").strip() or DEFAULT_DB


def _security(args: argparse.Namespace) -> object:
    """The :class:`~services.gateway.security.SecuritySettings` the flags and environment ask
    for; CliError with what to fix."""
    from services.cli import CliError
    from services.gateway.security import (
        SecurityConfigError,
        SecuritySettings,
        parse_rate_limit,
    )

    try:
        return SecuritySettings.from_sources(
            keys_file=args.api_keys_file,
            no_auth=args.no_auth,
            max_body_bytes=args.max_body_bytes,
            rate_limit=parse_rate_limit(args.rate_limit, args.rate_burst),
            cors_origins=tuple(args.cors_origin or ()),
        )
    except SecurityConfigError as exc:
        raise CliError(str(exc)) from None


def run(args: argparse.Namespace) -> int:
    """Serve until SIGTERM/SIGINT; 0 after a clean shutdown, 1 if the server could not start."""
    import logging

    import uvicorn

    from services.bus.observability import (
        ObservabilityConfigError,
        ObservabilitySettings,
        configure_logging,
        start_metrics,
    )
    from services.bus.runtime import default_instance_id, install_signal_handlers
    from services.bus.session import BusConfigError, BusSettings
    from services.cli import CliError
    from services.gateway.app import create_app
    from services.gateway.metrics import GatewayMetrics
    from services.gateway.security import RedactTokenFilter
    from services.gateway.settings import (
        DEFAULT_REQUIRED_SERVICES,
        DEFAULT_WATCHED_SERVICES,
        GatewaySettings,
    )
    from services.gateway.store import StoreError
    from services.gateway.zenoh_bus import ZenohGatewayBus

    host, port = _address(args)
    security = _security(args)  # before anything else: no keys, no gateway
    instance = args.instance or default_instance_id("gw")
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
    try:
        observability = ObservabilitySettings.from_args(args)
        configure_logging("gateway", instance, observability.log_format, args.log_level)
    except ObservabilityConfigError as exc:
        raise CliError(str(exc)) from None
    log = logging.getLogger("promptservo.gateway")
    if not security.auth and host not in LOOPBACK_HOSTS:  # type: ignore[attr-defined]
        log.warning(
            "auth is off and the gateway listens on %s: anyone who reaches port %d can drive "
            "the robots (use API keys off this machine)",
            host,
            port,
        )
    # uvicorn handles SIGTERM/SIGINT itself, then re-raises the signal once it has shut down;
    # with these handlers in place that second delivery is absorbed and the exit status is 0.
    stop = install_signal_handlers()
    try:
        bus = ZenohGatewayBus.open(
            BusSettings.from_args(args),
            instance=instance,
            services=tuple(dict.fromkeys((*DEFAULT_WATCHED_SERVICES, *required))),
            give_up_s=settings.ack_timeout_s,
        )
    except (BusConfigError, ValueError) as exc:
        raise CliError(str(exc)) from None
    exporter = None
    try:
        if stop.is_set():
            return 0
        metrics = GatewayMetrics(instance=instance)
        try:
            app = create_app(
                bus,
                settings,
                security=security,  # type: ignore[arg-type]
                db=_db_path(args),
                metrics=metrics,
            )
            exporter = start_metrics(metrics.base, observability)
        except (StoreError, ObservabilityConfigError) as exc:
            raise CliError(str(exc)) from None
        json_logs = observability.log_format == "json"
        config = uvicorn.Config(
            app,
            host=host,
            port=port,
            log_level=args.log_level,
            lifespan="on",
            # An open dashboard stream would otherwise hold shutdown for up to its max_s (30 s),
            # past Docker's 10 s stop timeout.
            timeout_graceful_shutdown=2,
            # JSON: uvicorn's loggers go through the root handler (one JSON object a line)
            log_config=None if json_logs else uvicorn.config.LOGGING_CONFIG,
        )
        logging.getLogger("uvicorn.access").addFilter(RedactTokenFilter())
        server = uvicorn.Server(config)
        server.run()
        return 0 if server.started else 1
    finally:
        if exporter is not None:
            exporter.close()
        bus.close()


DESCRIPTION = (
    "Serve the promptservo REST API: POST /v1/tasks sends a prompt to a robot, "
    "GET /v1/tasks/{id} follows it, DELETE cancels it; GET /v1/robots and /v1/services "
    "show what is on the bus; /docs has the OpenAPI documentation, /metrics the Prometheus "
    "metrics. Every /v1/ endpoint needs an API key (Authorization: Bearer KEY): the gateway "
    "refuses to start without keys unless --no-auth. Tasks are kept in SQLite (--db), so a "
    "restart loses no history. Stops cleanly on SIGTERM or Ctrl-C. Never imports torch."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The flags of ``promptservo gateway`` and ``python -m services.gateway``."""
    from services.bus.observability import add_observability_arguments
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
    _add_security_arguments(p)
    add_observability_arguments(p)
    add_bus_arguments(p)
    p.set_defaults(func=run)


def _byte_count(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number of bytes") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"{n} bytes: must be >= 1")
    return n


def _add_security_arguments(p: argparse.ArgumentParser) -> None:
    from services.gateway.security import (
        DEFAULT_MAX_BODY_BYTES,
        DEFAULT_RATE_LIMIT,
        ENV_API_KEYS,
        ENV_API_KEYS_FILE,
        ENV_AUTH,
    )
    from services.gateway.settings import DEFAULT_DB, ENV_DB

    g = p.add_argument_group(
        "security and persistence",
        f"API keys: --api-keys-file and/or {ENV_API_KEYS}=KEY1,KEY2 (both add up). Without "
        f"any, the gateway refuses to start unless --no-auth (or {ENV_AUTH}=off).",
    )
    g.add_argument(
        "--api-keys-file",
        metavar="FILE",
        default=None,
        help=f"API keys, one a line, # comments (default {ENV_API_KEYS_FILE})",
    )
    g.add_argument(
        "--no-auth",
        action="store_true",
        help=f"serve /v1/ without API keys: local use only (same as {ENV_AUTH}=off)",
    )
    g.add_argument(
        "--max-body-bytes",
        type=_byte_count,
        default=DEFAULT_MAX_BODY_BYTES,
        metavar="N",
        help=f"refuse larger request bodies with 413 ({DEFAULT_MAX_BODY_BYTES}: 8 MiB)",
    )
    g.add_argument(
        "--rate-limit",
        default=DEFAULT_RATE_LIMIT,
        metavar="N/s",
        help=f"requests per API key to /v1/, as N/s, N/min or N/h; 0 turns it off "
        f"({DEFAULT_RATE_LIMIT})",
    )
    g.add_argument(
        "--rate-burst",
        type=float,
        default=None,
        metavar="N",
        help="requests a key may send at once before the rate applies (one second's worth)",
    )
    g.add_argument(
        "--cors-origin",
        action="append",
        default=None,
        metavar="ORIGIN",
        help="let browser pages from ORIGIN (e.g. http://localhost:3000) call the API "
        "(repeatable; default: CORS off)",
    )
    g.add_argument(
        "--db",
        default=None,
        metavar="PATH",
        help=f"SQLite file of the tasks, created with its folder (default {ENV_DB} or "
        f"{DEFAULT_DB}; :memory: keeps nothing)",
    )


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "gateway",
        help="run the REST gateway (tasks, robots, services) on the bus",
        description=DESCRIPTION,
    )
    add_arguments(p)
