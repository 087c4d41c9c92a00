"""Commands of the bus room. Arguments only: the handler imports Zenoh when it runs."""

from __future__ import annotations

import argparse

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def _router(args: argparse.Namespace) -> int:
    import os

    from services.bus.runtime import run_router
    from services.bus.session import BusConfigError, BusSettings
    from services.cli import CliError

    try:
        listen = args.listen or list(BusSettings.from_env(os.environ).listen) or [DEFAULT_LISTEN]
        return run_router(
            listen,
            connect=args.connect or (),
            config_file=args.zenoh_config,
            multicast=not args.no_multicast,
        )
    except BusConfigError as exc:
        raise CliError(str(exc)) from None


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "router",
        help="run a Zenoh router that the services connect to",
        description=(
            "Run a Zenoh router in this process until SIGTERM or Ctrl-C, and print the endpoints "
            "it listens on. Services join it with `--mode client --connect ENDPOINT`. Listen on "
            "tcp/0.0.0.0:7447 to accept other hosts or containers."
        ),
    )
    p.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        default=None,
        help=f"endpoint to listen on (repeatable; default PROMPTSERVO_ZENOH_LISTEN or "
        f"{DEFAULT_LISTEN})",
    )
    p.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        default=None,
        help="another router to mesh with (repeatable)",
    )
    p.add_argument(
        "--zenoh-config",
        metavar="FILE",
        default=None,
        help="json5 zenoh config used as the base (TLS, auth, access control)",
    )
    p.add_argument(
        "--no-multicast",
        action="store_true",
        help="turn multicast scouting off (it does not cross Docker networks)",
    )
    p.set_defaults(func=_router)
