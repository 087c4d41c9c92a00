"""A task's results over REST: the video, error plot and report the sim wrote for it.

The sim service writes each task's ``video.mp4``, ``error.png`` and ``report.json`` to
``<out>/<robot>/<task id>/`` (``services/sim/service.py``, ``--out``, default ``runs/sim``).
The gateway reads that same folder, the *artifacts root*: ``app.state.artifacts_root`` when
set, else ``$PROMPTSERVO_ARTIFACTS``, else ``runs/sim`` (the sim's default) from the working
directory. It shares a filesystem with the sim (one machine, or a shared volume).

* ``GET /v1/tasks/{id}/artifacts`` lists the task's files (name, bytes, media type, URL);
* ``GET /v1/tasks/{id}/artifacts/{name}`` downloads one.

Both sit under ``/v1/``, so they need the API key like every task route. Nothing from the
request is joined into a path unchecked: the task must be known to the registry (its robot
comes from there), the robot and task ids must be bus-key safe, the folder must resolve
inside the root, and a download is served only for a name that the listing itself produced
(a regular file, not a link, directly in the task's folder).
"""

from __future__ import annotations

import os
import re
import stat
from pathlib import Path
from typing import Annotated

from fastapi import APIRouter, HTTPException, Request, status
from fastapi import Path as PathParam
from fastapi.responses import FileResponse
from pydantic import BaseModel, Field

from services.gateway.registry import TaskRecord, TaskRegistry

ENV_ARTIFACTS = "PROMPTSERVO_ARTIFACTS"
DEFAULT_ROOT = Path("runs") / "sim"

_SAFE_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,127}")
_SAFE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,127}")
MEDIA_TYPES = {
    ".mp4": "video/mp4",
    ".png": "image/png",
    ".jpg": "image/jpeg",
    ".json": "application/json",
    ".csv": "text/csv",
    ".txt": "text/plain",
}

router = APIRouter()


class Artifact(BaseModel):
    name: str = Field(description="File name, e.g. video.mp4, error.png, report.json")
    bytes: int = Field(description="Size in bytes")
    media_type: str
    url: str = Field(description="Where to GET it (needs the API key)")


class ArtifactList(BaseModel):
    task: str
    robot: str
    artifacts: list[Artifact] = Field(
        description="Files the sim wrote for this task; empty while it has written none"
    )


def artifacts_root(request: Request) -> Path:
    root = getattr(request.app.state, "artifacts_root", None)
    if root is None:
        root = os.environ.get(ENV_ARTIFACTS) or DEFAULT_ROOT
    return Path(root)


def task_folder(root: Path, record: TaskRecord) -> Path | None:
    """``root/<robot>/<task id>`` if both ids are safe and it resolves inside ``root``."""
    if not (_SAFE_ID.fullmatch(record.robot) and _SAFE_ID.fullmatch(record.id)):
        return None
    if record.robot in (".", "..") or record.id in (".", ".."):
        return None
    base = root.resolve()
    folder = (base / record.robot / record.id).resolve()
    if folder.parent.parent != base:
        return None  # a link inside the root pointing elsewhere
    return folder


def list_files(folder: Path | None) -> list[tuple[str, int, Path]]:
    """(name, bytes, path) of the regular files directly in ``folder``, by name; no links."""
    if folder is None or not folder.is_dir():
        return []
    out = []
    for entry in os.scandir(folder):
        if not _SAFE_NAME.fullmatch(entry.name):
            continue
        st = entry.stat(follow_symlinks=False)
        if stat.S_ISREG(st.st_mode):
            out.append((entry.name, int(st.st_size), Path(entry.path)))
    return sorted(out)


def _record(request: Request, task_id: str) -> TaskRecord:
    registry: TaskRegistry = request.app.state.gateway.registry
    return registry.get(task_id)  # UnknownTaskError -> 404 (the app's handler)


def _media_type(name: str) -> str:
    return MEDIA_TYPES.get(Path(name).suffix.lower(), "application/octet-stream")


TaskId = Annotated[str, PathParam(description="Task id, as POST /v1/tasks returned it.")]


@router.get(
    "/v1/tasks/{task_id}/artifacts",
    tags=["tasks"],
    summary="List a task's video, plot and report",
    response_model=ArtifactList,
    responses={404: {"description": "No task with that id"}},
)
def get_artifacts(request: Request, task_id: TaskId) -> ArtifactList:
    """The files the sim wrote for the task (``video.mp4``, ``error.png``, ``report.json``);
    an empty list while it has written none, e.g. before the task ends."""
    record = _record(request, task_id)
    folder = task_folder(artifacts_root(request), record)
    return ArtifactList(
        task=record.id,
        robot=record.robot,
        artifacts=[
            Artifact(
                name=name,
                bytes=size,
                media_type=_media_type(name),
                url=f"/v1/tasks/{record.id}/artifacts/{name}",
            )
            for name, size, _ in list_files(folder)
        ],
    )


@router.get(
    "/v1/tasks/{task_id}/artifacts/{name}",
    tags=["tasks"],
    summary="Download one of a task's files",
    response_class=FileResponse,
    responses={404: {"description": "No such task, or it has no file of that name"}},
)
def get_artifact(
    request: Request,
    task_id: TaskId,
    name: Annotated[str, PathParam(description="A name from GET /v1/tasks/{id}/artifacts.")],
) -> FileResponse:
    record = _record(request, task_id)
    folder = task_folder(artifacts_root(request), record)
    for listed, _, path in list_files(folder):
        if listed == name:
            return FileResponse(path, media_type=_media_type(name), filename=name)
    available = ", ".join(n for n, _, _ in list_files(folder)) or "none yet"
    raise HTTPException(
        status.HTTP_404_NOT_FOUND,
        detail=f"task {record.id} has no file {name!r} (it has: {available})",
    )
