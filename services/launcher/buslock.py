"""The closed local bus of ``promptservo up``: per-service passwords and the router's access
control, written under ``OUT/bus`` (folder mode 700, files 600) at every start.

Every identity of :data:`services.bus.access.GRANTS` gets a fresh random password (so a
password from an earlier run, or read from an old folder, stops working when ``up`` starts
again), the router a user/password dictionary and the access control, each service a client
config that logs in with its own identity. Zenoh reads these files itself; the services get
them with ``--zenoh-config``.
"""

from __future__ import annotations

import json
import os
import secrets
from dataclasses import dataclass
from pathlib import Path

from services.bus.access import GRANTS, client_auth_config, router_auth_config

__all__ = ["BUS_FOLDER", "BusFiles", "write_bus_files"]

BUS_FOLDER = "bus"
"""Folder of the credentials inside ``--out``."""


@dataclass(frozen=True)
class BusFiles:
    """Where ``up`` wrote the router's and each identity's config."""

    folder: Path
    router: Path
    clients: dict[str, Path]

    def client(self, identity: str) -> Path:
        return self.clients[identity]


def _write_private(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(text)
    os.replace(tmp, path)


def write_bus_files(out: Path, listen: str, connect: str) -> BusFiles:
    """Fresh credentials and configs for a router on ``listen`` that clients reach at
    ``connect``; returns their paths (absolute: Zenoh resolves paths from the working
    directory)."""
    folder = (Path(out) / BUS_FOLDER).resolve()
    folder.mkdir(parents=True, exist_ok=True)
    os.chmod(folder, 0o700)
    passwords = {name: secrets.token_urlsafe(24) for name in GRANTS}
    dictionary = folder / "usrpwd.txt"
    _write_private(dictionary, "".join(f"{u}:{p}\n" for u, p in passwords.items()))
    router = folder / "router.json5"
    _write_private(router, json.dumps(router_auth_config([listen], str(dictionary)), indent=2))
    clients: dict[str, Path] = {}
    for name, password in passwords.items():
        path = folder / f"client-{name}.json5"
        _write_private(path, json.dumps(client_auth_config([connect], name, password), indent=2))
        clients[name] = path
    return BusFiles(folder, router, clients)
