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
        env = BusSettings.from_env(os.environ)
        config_file = args.zenoh_config
        listen = args.listen or list(env.listen)
        multicast = not args.no_multicast
        if config_file is not None:
            # The file decides what the flags leave open: its listen endpoints (a TLS-only
            # config refuses the tcp default) and its multicast setting.
            in_file = BusSettings(config_file=config_file)
            if not listen:
                eps = in_file.file_setting("listen/endpoints")
                eps = eps.get("router") if isinstance(eps, dict) else eps
                listen = [str(e) for e in eps] if isinstance(eps, list) else []
            file_multicast = in_file.file_setting("scouting/multicast/enabled")
            if multicast and isinstance(file_multicast, bool):
                multicast = file_multicast
        listen = listen or [DEFAULT_LISTEN]
        return run_router(
            listen,
            connect=args.connect or (),
            config_file=config_file,
            multicast=multicast,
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
        help=f"endpoint to listen on (repeatable; default PROMPTSERVO_ZENOH_LISTEN, else the "
        f"config file's, else {DEFAULT_LISTEN})",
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
        help="json5 zenoh config used as the base (TLS, auth, access control; see "
        "deploy/zenoh/); its listen endpoints and multicast setting apply unless --listen / "
        "--no-multicast are given",
    )
    p.add_argument(
        "--no-multicast",
        action="store_true",
        help="turn multicast scouting off (it does not cross Docker networks)",
    )
    p.set_defaults(func=_router)
