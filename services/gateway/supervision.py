"""``GET /v1/services`` with the supervisor's view: each process ``promptservo up`` runs, its
state, restarts and last exit (read from the file named by
:data:`~services.bus.supervision.ENV_SUPERVISOR_STATUS`; absent when the gateway runs on its
own, in compose, or under another supervisor)."""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Literal

from pydantic import BaseModel, Field

from services.bus.supervision import ENV_SUPERVISOR_STATUS, read_status
from services.gateway.models import ServicesView

__all__ = ["ProcessView", "SupervisedServicesView", "SupervisorView", "supervisor_view"]


class ProcessView(BaseModel):
    name: str = Field(description="The process's name in `promptservo up`'s log (its prefix).")
    pid: int
    state: Literal["running", "live", "restarting", "stopped"] = Field(
        description="running: started, not ready yet; live: ready; restarting: it died and "
        "waits out its backoff; stopped: `up` is shutting down."
    )
    restarts: int = Field(description="Times `up` restarted it since its own start.")
    started_ns: int = Field(description="When its current run started (Unix ns).")
    last_exit_code: int | None = Field(
        description="Exit status of its last death (negative: killed by that signal)."
    )
    last_exit_ns: int | None = Field(description="When it last died (Unix ns).")
    next_start_in_s: float | None = Field(description="While restarting: seconds to its start.")


class SupervisorView(BaseModel):
    supervisor_pid: int
    updated_ns: int = Field(description="When `up` last wrote the states (Unix ns).")
    bus: Literal["closed", "open"] = Field(
        description="closed: per-service passwords and access control; open: --insecure-bus."
    )
    processes: list[ProcessView]


class SupervisedServicesView(ServicesView):
    supervisor: SupervisorView | None = Field(
        default=None,
        description="The processes of `promptservo up`, when it started this gateway.",
    )


def supervisor_view(env: Mapping[str, str] | None = None) -> SupervisorView | None:
    """The supervisor's states, or None (no file named, none there, or not readable)."""
    env = os.environ if env is None else env
    path = env.get(ENV_SUPERVISOR_STATUS, "").strip()
    doc = read_status(path) if path else None
    if doc is None:
        return None
    try:
        return SupervisorView.model_validate(doc)
    except ValueError:
        return None
