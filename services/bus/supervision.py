"""The process status file ``promptservo up`` keeps and the gateway serves in ``/v1/services``.

``up`` rewrites ``OUT/supervisor.json`` (atomically) whenever a child exits, restarts or comes
back, and tells the gateway where it is with :data:`ENV_SUPERVISOR_STATUS`. A file rather than
a bus key: ``up`` and its gateway always share one machine, and a status the bus carried would
need one more identity allowed to publish it. The format::

    {"version": 1, "supervisor_pid": 123, "updated_ns": ..., "bus": "closed",
     "processes": [{"name": "servo", "pid": 456, "state": "live", "restarts": 1,
                    "started_ns": ..., "last_exit_code": -9, "last_exit_ns": ...,
                    "next_start_in_s": null}, ...]}

``state``: ``running`` (started, not ready yet), ``live``, ``restarting`` (dead, waiting out
its backoff), ``stopped`` (``up`` is shutting down).
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any, Final, Protocol

__all__ = ["ENV_SUPERVISOR_STATUS", "MAX_STATUS_BYTES", "read_status", "write_status"]

ENV_SUPERVISOR_STATUS: Final = "PROMPTSERVO_SUPERVISOR_STATUS"
MAX_STATUS_BYTES: Final = 1 << 20
VERSION: Final = 1


class _Status(Protocol):
    def to_json(self) -> dict[str, object]: ...


def write_status(path: Path, processes: Iterable[_Status], *, bus: str) -> None:
    """Replace ``path`` with the current states (write to a temporary file, then rename, so a
    reader never sees half a file)."""
    doc = {
        "version": VERSION,
        "supervisor_pid": os.getpid(),
        "updated_ns": time.time_ns(),
        "bus": bus,
        "processes": [p.to_json() for p in processes],
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
    os.replace(tmp, path)


def read_status(path: str | Path) -> dict[str, Any] | None:
    """The status document, or None when there is none or it is not one (never raises)."""
    try:
        p = Path(path)
        if p.stat().st_size > MAX_STATUS_BYTES:
            return None
        doc = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(doc, dict) or doc.get("version") != VERSION:
        return None
    if not isinstance(doc.get("processes"), list):
        return None
    return doc
