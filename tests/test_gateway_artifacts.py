"""GET /v1/tasks/{id}/artifacts: a task's video, plot and report, and nothing else."""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from services.bus.messages import JointState
from services.gateway.app import create_app
from services.gateway.artifacts import ENV_ARTIFACTS
from services.gateway.bus import InMemoryBus
from services.gateway.security import SecuritySettings

KEY = "k" * 32


@pytest.fixture
def bus() -> InMemoryBus:
    bus = InMemoryBus()
    for service in ("segmenter", "composer", "servo"):
        bus.set_instances(service, f"{service}-1")
    bus.see_joints(JointState(robot="arm-0", frame_id=1, q=np.array([0.1, -0.2, 0.3])))
    return bus


@pytest.fixture
def runs(tmp_path: Path) -> Path:
    root = tmp_path / "runs" / "sim"
    root.mkdir(parents=True)
    return root


@pytest.fixture
def client(bus: InMemoryBus, runs: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[TestClient]:
    monkeypatch.setenv(ENV_ARTIFACTS, str(runs))
    security = SecuritySettings(api_keys=[KEY], rate_limit=None)
    with TestClient(create_app(bus, security=security)) as c:
        c.headers["Authorization"] = f"Bearer {KEY}"
        yield c


def new_task(client: TestClient) -> dict[str, Any]:
    r = client.post("/v1/tasks", json={"prompt": "grasp the yellow banana", "robot": "arm-0"})
    assert r.status_code == 202, r.text
    return r.json()


def write_run(runs: Path, task: dict[str, Any]) -> Path:
    """What the sim service writes for a task (services/sim/service.py)."""
    folder = runs / task["robot"] / task["id"]
    folder.mkdir(parents=True)
    (folder / "video.mp4").write_bytes(b"\x00\x00\x00\x18ftypmp42" + bytes(100))
    (folder / "error.png").write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(20))
    (folder / "report.json").write_text(json.dumps({"grasped": True}))
    return folder


def test_lists_and_downloads_what_the_sim_wrote(client: TestClient, runs: Path) -> None:
    task = new_task(client)
    empty = client.get(f"/v1/tasks/{task['id']}/artifacts")
    assert empty.status_code == 200 and empty.json()["artifacts"] == []
    write_run(runs, task)
    listing = client.get(f"/v1/tasks/{task['id']}/artifacts").json()
    assert listing["task"] == task["id"] and listing["robot"] == "arm-0"
    names = {a["name"]: a for a in listing["artifacts"]}
    assert sorted(names) == ["error.png", "report.json", "video.mp4"]
    assert names["video.mp4"]["media_type"] == "video/mp4" and names["video.mp4"]["bytes"] == 112
    report = client.get(names["report.json"]["url"])
    assert report.status_code == 200 and report.json() == {"grasped": True}
    assert report.headers["content-type"].startswith("application/json")
    video = client.get(f"/v1/tasks/{task['id']}/artifacts/video.mp4")
    assert video.content.startswith(b"\x00\x00\x00\x18ftyp")


def test_needs_the_api_key(client: TestClient, runs: Path) -> None:
    task = new_task(client)
    write_run(runs, task)
    anon = TestClient(client.app)
    assert anon.get(f"/v1/tasks/{task['id']}/artifacts").status_code == 401
    assert anon.get(f"/v1/tasks/{task['id']}/artifacts/report.json").status_code == 401
    wrong = {"Authorization": "Bearer " + "x" * 32}
    assert anon.get(f"/v1/tasks/{task['id']}/artifacts", headers=wrong).status_code == 401


def test_unknown_task_is_404(client: TestClient) -> None:
    r = client.get("/v1/tasks/nope/artifacts")
    assert r.status_code == 404 and "no task" in r.json()["detail"]
    assert client.get("/v1/tasks/nope/artifacts/report.json").status_code == 404


HOSTILE = [
    "../report.json",
    "..%2Freport.json",
    "%2e%2e%2f%2e%2e%2fsecret.txt",
    "..",
    ".",
    "%2Fetc%2Fpasswd",
    "/etc/passwd",
    "report.json%00.png",
    "report.json%00",
    "r\u00e9port.json",
    "\u202ereport.json",
    "..\\..\\secret.txt",
    ".hidden",
    "link.json",
    "sub",
    "a" * 300,
]


@pytest.mark.parametrize("name", HOSTILE)
def test_hostile_names_reach_no_file(client: TestClient, runs: Path, name: str) -> None:
    task = new_task(client)
    folder = write_run(runs, task)
    secret = runs.parent / "secret.txt"
    secret.write_text("do not serve")
    (runs / task["robot"] / "secret.txt").write_text("nor this")
    (folder / ".hidden").write_text("hidden")
    (folder / "sub").mkdir()
    (folder / "sub" / "x.json").write_text("{}")
    os.symlink(secret, folder / "link.json")
    (folder / "r\u00e9port.json").write_text("{}")
    r = client.get(f"/v1/tasks/{task['id']}/artifacts/{name}")
    if name in (".", ".."):
        # the client resolves dot segments itself: the request is for the task or its listing
        assert r.headers["content-type"].startswith("application/json"), r.headers
        assert "content-disposition" not in r.headers
    else:
        assert r.status_code in (404, 400, 422), (name, r.status_code)
    assert b"do not serve" not in r.content and b"nor this" not in r.content
    listed = [
        a["name"] for a in client.get(f"/v1/tasks/{task['id']}/artifacts").json()["artifacts"]
    ]
    assert listed == ["error.png", "report.json", "video.mp4"]


def test_a_task_folder_linked_elsewhere_is_not_followed(client: TestClient, runs: Path) -> None:
    task = new_task(client)
    elsewhere = runs.parent / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "report.json").write_text('{"leak": true}')
    (runs / task["robot"]).mkdir()
    os.symlink(elsewhere, runs / task["robot"] / task["id"])
    assert client.get(f"/v1/tasks/{task['id']}/artifacts").json()["artifacts"] == []
    assert client.get(f"/v1/tasks/{task['id']}/artifacts/report.json").status_code == 404


def test_another_tasks_files_are_not_served(
    client: TestClient, bus: InMemoryBus, runs: Path
) -> None:
    first = new_task(client)
    write_run(runs, first)
    # a second robot's task, with no files of its own
    bus.see_joints(JointState(robot="arm-1", frame_id=1, q=np.array([0.1, -0.2, 0.3])))
    r = client.post("/v1/tasks", json={"prompt": "grasp the red cup", "robot": "arm-1"})
    second = r.json()
    assert client.get(f"/v1/tasks/{second['id']}/artifacts").json()["artifacts"] == []
    assert client.get(f"/v1/tasks/{second['id']}/artifacts/report.json").status_code == 404


@pytest.mark.parametrize(
    ("robot", "task_id"),
    [
        ("..", "t1"),
        ("arm-0", ".."),
        ("../x", "t1"),
        ("arm-0", "/etc"),
        ("arm-0", "t\x00"),
        ("é", "t"),
    ],
)
def test_task_folder_refuses_unsafe_ids(runs: Path, robot: str, task_id: str) -> None:
    from dataclasses import replace

    from services.gateway.artifacts import list_files, task_folder
    from services.gateway.registry import TaskRecord

    base = TaskRecord(
        id="t1", robot="arm-0", prompt="p", constraints=("p2p",), grasp=True,
        created_ns=0, updated_ns=0,
    )  # fmt: skip
    assert task_folder(runs, base) == (runs / "arm-0" / "t1").resolve()
    assert task_folder(runs, replace(base, robot=robot, id=task_id)) is None
    assert list_files(None) == []
