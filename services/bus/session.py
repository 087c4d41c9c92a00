"""Opening a Zenoh session from CLI flags and environment, the same way in every service.

Precedence, per setting: command-line flag, then environment variable, then the json5 file of
``--zenoh-config``, then Zenoh's own default (peer mode, multicast scouting on).

=============================  ==================================  ==========================
flag                           environment                         Zenoh config key
=============================  ==================================  ==========================
``--connect EP`` (repeatable)  ``PROMPTSERVO_ZENOH_CONNECT``       ``connect/endpoints``
``--listen EP`` (repeatable)   ``PROMPTSERVO_ZENOH_LISTEN``        ``listen/endpoints``
``--mode peer|client|router``  ``PROMPTSERVO_ZENOH_MODE``          ``mode``
``--zenoh-config FILE``        ``PROMPTSERVO_ZENOH_CONFIG``        (the base configuration)
``--no-multicast``             ``PROMPTSERVO_ZENOH_MULTICAST=0``   ``scouting/multicast/enabled``
``--connect-wait SECONDS``     ``PROMPTSERVO_ZENOH_CONNECT_WAIT``  (retries while no router)
=============================  ==================================  ==========================

Environment lists are comma- or space-separated (``tcp/router:7447,tcp/backup:7447``). In
containers, turn multicast off and connect to the router explicitly: multicast does not cross
Docker networks.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import zenoh

__all__ = [
    "ENV_CONFIG",
    "ENV_CONNECT",
    "ENV_CONNECT_WAIT",
    "ENV_LISTEN",
    "ENV_MODE",
    "ENV_MULTICAST",
    "MODES",
    "BusConfigError",
    "BusSettings",
    "add_bus_arguments",
    "open_session",
]

MODES: Final = ("peer", "client", "router")
ENV_CONNECT: Final = "PROMPTSERVO_ZENOH_CONNECT"
ENV_LISTEN: Final = "PROMPTSERVO_ZENOH_LISTEN"
ENV_MODE: Final = "PROMPTSERVO_ZENOH_MODE"
ENV_CONFIG: Final = "PROMPTSERVO_ZENOH_CONFIG"
ENV_MULTICAST: Final = "PROMPTSERVO_ZENOH_MULTICAST"
ENV_CONNECT_WAIT: Final = "PROMPTSERVO_ZENOH_CONNECT_WAIT"
_TRUE: Final = frozenset({"1", "true", "yes", "on"})
_FALSE: Final = frozenset({"0", "false", "no", "off"})


class BusConfigError(ValueError):
    """Bus settings that cannot work (bad mode, endpoint, file), or a session that won't open."""


def _endpoint(value: str, where: str) -> str:
    ep = value.strip()
    proto, sep, address = ep.partition("/")
    if not sep or not proto or not address:
        raise BusConfigError(
            f"{where}: endpoint {value!r} is not of the form <protocol>/<address>, "
            "e.g. tcp/127.0.0.1:7447 or tcp/router:7447"
        )
    return ep


def _split(value: str) -> list[str]:
    return [p for p in value.replace(",", " ").split() if p]


_CONFIG_FILES: Final = (
    "transport/link/tls/root_ca_certificate",
    "transport/link/tls/listen_certificate",
    "transport/link/tls/listen_private_key",
    "transport/link/tls/connect_certificate",
    "transport/link/tls/connect_private_key",
    "transport/auth/usrpwd/dictionary_file",
)


def _check_config_files(config: zenoh.Config, source: str | None) -> None:
    """Name a missing certificate, key or password file: Zenoh itself only reports a client's
    missing file as "Unable to connect", which reads like a network fault."""
    missing = []
    for key in _CONFIG_FILES:
        value = json.loads(config.get_json(key))
        if isinstance(value, str) and value and not Path(value).is_file():
            missing.append(f"{key.rsplit('/', 1)[-1]} {value!r}")
    if missing:
        raise BusConfigError(
            f"zenoh config {source or '(flags)'!r} names files that do not exist: "
            f"{'; '.join(missing)}. Relative paths are read from the working directory "
            f"({os.getcwd()}); make the files with deploy/zenoh/make-certs.sh, or run from the "
            "folder they are relative to (see deploy/zenoh/README.md)"
        )


@dataclass(frozen=True)
class BusSettings:
    """How to join the bus. ``None`` means: leave it to the config file or Zenoh's default."""

    mode: str | None = None
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: str | None = None
    multicast: bool | None = None
    connect_wait_s: float = 0.0
    """Keep retrying for this long when the session cannot open yet (e.g. in client mode while
    the router is still starting); 0 fails at once."""

    def __post_init__(self) -> None:
        if self.mode is not None and self.mode not in MODES:
            raise BusConfigError(f"zenoh mode {self.mode!r} is not one of {', '.join(MODES)}")
        object.__setattr__(self, "connect", tuple(_endpoint(e, "connect") for e in self.connect))
        object.__setattr__(self, "listen", tuple(_endpoint(e, "listen") for e in self.listen))
        if self.connect_wait_s < 0:
            raise BusConfigError(f"connect wait must be >= 0 s, got {self.connect_wait_s}")

    @classmethod
    def from_args(
        cls, args: argparse.Namespace, env: Mapping[str, str] | None = None
    ) -> BusSettings:
        """Settings from :func:`add_bus_arguments` flags, falling back to the environment."""
        env = os.environ if env is None else env
        base = cls.from_env(env)
        connect = getattr(args, "connect", None)
        listen = getattr(args, "listen", None)
        mode = getattr(args, "mode", None)
        config = getattr(args, "zenoh_config", None)
        wait = getattr(args, "connect_wait", None)
        return cls(
            mode=mode if mode is not None else base.mode,
            connect=tuple(connect) if connect else base.connect,
            listen=tuple(listen) if listen else base.listen,
            config_file=config if config is not None else base.config_file,
            multicast=False if getattr(args, "no_multicast", False) else base.multicast,
            connect_wait_s=float(wait) if wait is not None else base.connect_wait_s,
        )

    @classmethod
    def from_env(cls, env: Mapping[str, str] | None = None) -> BusSettings:
        """Settings from ``PROMPTSERVO_ZENOH_*`` variables only."""
        env = os.environ if env is None else env
        multicast: bool | None = None
        raw = env.get(ENV_MULTICAST, "").strip().lower()
        if raw in _TRUE:
            multicast = True
        elif raw in _FALSE:
            multicast = False
        elif raw:
            raise BusConfigError(f"{ENV_MULTICAST}={raw!r}: use 1/0, true/false, yes/no, on/off")
        wait_raw = env.get(ENV_CONNECT_WAIT, "").strip()
        try:
            wait = float(wait_raw) if wait_raw else 0.0
        except ValueError:
            raise BusConfigError(f"{ENV_CONNECT_WAIT}={wait_raw!r} is not seconds") from None
        return cls(
            mode=env.get(ENV_MODE, "").strip() or None,
            connect=tuple(_split(env.get(ENV_CONNECT, ""))),
            listen=tuple(_split(env.get(ENV_LISTEN, ""))),
            config_file=env.get(ENV_CONFIG, "").strip() or None,
            multicast=multicast,
            connect_wait_s=wait,
        )

    def _load_file(self) -> zenoh.Config:
        if self.config_file is None:
            return zenoh.Config()
        path = Path(self.config_file)
        if not path.is_file():
            raise BusConfigError(f"zenoh config file {str(path)!r} does not exist")
        try:
            return zenoh.Config.from_file(str(path))
        except zenoh.ZError as exc:
            raise BusConfigError(f"zenoh config file {str(path)!r} is invalid: {exc}") from None

    def file_setting(self, key: str) -> object:
        """The config file's value of ``key`` (e.g. ``listen/endpoints``), decoded; None when
        there is no file or it leaves ``key`` at Zenoh's default."""
        if self.config_file is None:
            return None
        value = json.loads(self._load_file().get_json(key))
        return None if value == json.loads(zenoh.Config().get_json(key)) else value

    def to_config(self) -> zenoh.Config:
        """The ``zenoh.Config`` these settings describe."""
        config = self._load_file()
        entries: list[tuple[str, object]] = []
        if self.mode is not None:
            entries.append(("mode", self.mode))
        if self.connect:
            entries.append(("connect/endpoints", list(self.connect)))
        if self.listen:
            entries.append(("listen/endpoints", list(self.listen)))
        if self.multicast is not None:
            entries.append(("scouting/multicast/enabled", self.multicast))
        for key, value in entries:
            try:
                config.insert_json5(key, json.dumps(value))
            except zenoh.ZError as exc:
                raise BusConfigError(f"zenoh rejects {key} = {value!r}: {exc}") from None
        _check_config_files(config, self.config_file)
        return config

    def describe(self) -> str:
        """One line for logs: how this process joins the bus."""
        parts = [f"mode={self.mode or 'default(peer)'}"]
        if self.connect:
            parts.append(f"connect={','.join(self.connect)}")
        if self.listen:
            parts.append(f"listen={','.join(self.listen)}")
        if self.multicast is not None:
            parts.append(f"multicast={'on' if self.multicast else 'off'}")
        if self.config_file:
            parts.append(f"config={self.config_file}")
        return " ".join(parts)


def add_bus_arguments(parser: argparse.ArgumentParser) -> argparse._ArgumentGroup:
    """Add the Zenoh flags every service shares (read back with :meth:`BusSettings.from_args`)."""
    g = parser.add_argument_group(
        "bus (Zenoh)",
        f"how to join the bus; each flag falls back to {ENV_CONNECT}, {ENV_LISTEN}, {ENV_MODE}, "
        f"{ENV_CONFIG}, {ENV_MULTICAST}, {ENV_CONNECT_WAIT}",
    )
    g.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        default=None,
        help="endpoint to connect to, e.g. tcp/router:7447 (repeatable)",
    )
    g.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        default=None,
        help="endpoint to listen on, e.g. tcp/0.0.0.0:7448 (repeatable)",
    )
    g.add_argument(
        "--mode",
        choices=MODES,
        default=None,
        help="zenoh mode (default: peer; use client behind a router)",
    )
    g.add_argument(
        "--zenoh-config",
        metavar="FILE",
        default=None,
        help="json5 zenoh config used as the base (TLS, auth, access control)",
    )
    g.add_argument(
        "--no-multicast",
        action="store_true",
        help="turn multicast scouting off (it does not cross Docker networks)",
    )
    g.add_argument(
        "--connect-wait",
        type=float,
        metavar="SECONDS",
        default=None,
        help="keep retrying this long while the session cannot open (default 0)",
    )
    return g


def open_session(
    settings: BusSettings | None = None, *, retry_interval_s: float = 0.25
) -> zenoh.Session:
    """Open a Zenoh session; a clear ``BusConfigError`` when it cannot."""
    settings = settings if settings is not None else BusSettings.from_env()
    deadline = time.monotonic() + settings.connect_wait_s
    while True:
        try:
            return zenoh.open(settings.to_config())
        except zenoh.ZError as exc:
            left = deadline - time.monotonic()
            if left > 0:
                time.sleep(min(retry_interval_s, left))
                continue
            hint = (
                " Is a router listening there? Start one with `promptservo router --listen "
                f"{settings.connect[0]}`, or give --connect-wait to wait for it."
                if settings.connect
                else ""
            )
            waited = f" after {settings.connect_wait_s:g} s" if settings.connect_wait_s else ""
            raise BusConfigError(
                f"cannot open a Zenoh session ({settings.describe()}){waited}: {exc}.{hint}"
            ) from None
