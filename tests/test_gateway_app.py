"""The REST API on the in-memory bus: every endpoint and every error it promises."""

from __future__ import annotations

import argparse
import subprocess
import sys
from collections.abc import Iterator
from datetime import datetime
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from services.bus.messages import JointState, TaskSpec, TaskStatus
from services.gateway.app import create_app
from services.gateway.bus import InMemoryBus
from services.gateway.security import SecuritySettings
from services.gateway.settings import MAX_PROMPT_LENGTH, GatewaySettings

OPEN = SecuritySettings.disabled(rate_limit=None)
"""These tests are about the API itself: no keys, no rate limit (tests/test_gateway_security.py
covers both)."""

S = 1_000_000_000


class Clock:
    def __init__(self) -> None:
        self.t = 1_760_000_000 * S

    def __call__(self) -> int:
        return self.t

    def advance(self, seconds: float) -> None:
        self.t += int(seconds * S)


@pytest.fixture
def clock() -> Clock:
    return Clock()


@pytest.fixture
def bus(clock: Clock) -> InMemoryBus:
    bus = InMemoryBus(clock=clock)
    for service in ("segmenter", "composer", "servo"):
        bus.set_instances(service, f"{service}-1")
    return bus


@pytest.fixture
def client(bus: InMemoryBus, clock: Clock) -> Iterator[TestClient]:
    settings = GatewaySettings(robot_timeout_s=3.0, ack_timeout_s=5.0, status_timeout_s=20.0)
    with TestClient(create_app(bus, settings, clock=clock, security=OPEN)) as c:
        yield c


def see(bus: InMemoryBus, robot: str = "arm-0", **kw: Any) -> None:
    bus.see_joints(JointState(robot=robot, frame_id=1, q=np.array([0.1, -0.2, 0.3]), **kw))


def report(bus: InMemoryBus, task: dict[str, Any], state: str, **kw: Any) -> None:
    bus.emit_status(
        TaskStatus(robot=task["robot"], frame_id=0, task_id=task["id"], state=state, **kw)
    )


def post(client: TestClient, **body: Any) -> Any:
    return client.post("/v1/tasks", json={"prompt": "grasp the yellow banana", **body})


def only_error(response: Any, status: int = 422) -> dict[str, Any]:
    assert response.status_code == status, response.text
    (error,) = response.json()["detail"]
    return error


# ------------------------------------------------------------------------------------ POST


def test_post_queues_and_publishes_the_task(client: TestClient, bus: InMemoryBus) -> None:
    see(bus, "arm-0")
    r = post(client, robot="arm-0", constraints=["p2p", "p2l"], grasp=False)
    assert r.status_code == 202, r.text
    task = r.json()
    assert r.headers["location"] == f"/v1/tasks/{task['id']}"
    assert task["state"] == "queued" and task["robot"] == "arm-0"
    assert task["constraints"] == ["p2p", "p2l"] and task["grasp"] is False
    assert task["created"] and task["started"] is None and task["finished"] is None
    (spec,) = bus.sent
    assert isinstance(spec, TaskSpec) and spec.key == "promptservo/robots/arm-0/task"
    assert (spec.task_id, spec.action, spec.prompt) == (
        task["id"],
        "start",
        "grasp the yellow banana",
    )
    assert spec.constraints == ("p2p", "p2l") and spec.grasp is False


def test_post_defaults_and_the_one_connected_robot(client: TestClient, bus: InMemoryBus) -> None:
    see(bus, "solo")
    r = client.post("/v1/tasks", json={"prompt": "  the red mug  "})
    assert r.status_code == 202, r.text
    task = r.json()
    assert task["robot"] == "solo" and task["prompt"] == "the red mug"
    assert task["constraints"] == ["p2p", "par"] and task["grasp"] is True


def test_robot_omitted_without_exactly_one_connected(
    client: TestClient, bus: InMemoryBus, clock: Clock
) -> None:
    err = only_error(post(client))
    assert err["loc"] == ["body", "robot"] and "no robot is connected" in err["msg"]
    assert err["type"] == "robot_none"
    see(bus, "arm-0")
    see(bus, "arm-1")
    err = only_error(post(client))
    assert err["loc"] == ["body", "robot"]
    assert "2 robots are connected (arm-0, arm-1): name one in 'robot'" in err["msg"]
    assert err["type"] == "robot_ambiguous"
    clock.advance(5)  # both go quiet; one comes back
    see(bus, "arm-1")
    assert post(client).json()["robot"] == "arm-1"


def test_unknown_or_silent_robot_lists_the_connected_ones(
    client: TestClient, bus: InMemoryBus, clock: Clock
) -> None:
    see(bus, "arm-0")
    clock.advance(10)
    see(bus, "arm-1")
    err = only_error(post(client, robot="arm-9"))
    assert err["loc"] == ["body", "robot"] and err["input"] == "arm-9"
    assert err["msg"] == "robot 'arm-9' is unknown; connected robots: arm-1"
    assert err["type"] == "robot_unknown"
    err = only_error(post(client, robot="arm-0"))
    assert err["msg"] == "robot 'arm-0' sent no joint state for 10.0 s; connected robots: arm-1"
    err = only_error(post(client, robot="arm/0"))  # cannot even be a key
    assert err["loc"] == ["body", "robot"] and "'/'" in err["msg"]
    assert err["type"] == "robot_id_invalid"
    assert bus.sent == []


def test_unknown_constraints_are_named_with_the_valid_ones(
    client: TestClient, bus: InMemoryBus
) -> None:
    see(bus)
    err = only_error(post(client, constraints=["p2p", "p2x"]))
    assert err["loc"] == ["body", "constraints", 1]
    assert err["msg"] == "Input should be 'p2p', 'p2l', 'l2l' or 'par'"
    err = only_error(post(client, constraints=[]))
    assert err["loc"] == ["body", "constraints"] and "at least 1 item" in err["msg"]
    err = only_error(post(client, constraints=["par", "par"]))
    assert err["loc"] == ["body", "constraints"] and err["type"] == "constraint_repeated"
    assert err["msg"] == "constraint(s) par given more than once; name each once"
    assert bus.sent == []


@pytest.mark.parametrize(
    ("prompt", "kind", "fragment"),
    [
        ("", "prompt_empty", "prompt is empty"),
        ("  \u3000 ", "prompt_empty", "prompt is empty"),
        ("  \t ", "prompt_invalid", "control character U+0009"),
        (
            "x" * (MAX_PROMPT_LENGTH + 1),
            "prompt_too_long",
            f"prompt has {MAX_PROMPT_LENGTH + 1} characters; at most {MAX_PROMPT_LENGTH} are",
        ),
        (12, "string_type", "valid string"),
    ],
)
def test_bad_prompts(
    client: TestClient, bus: InMemoryBus, prompt: Any, kind: str, fragment: str
) -> None:
    see(bus)
    err = only_error(client.post("/v1/tasks", json={"robot": "arm-0", "prompt": prompt}))
    assert err["loc"] == ["body", "prompt"] and err["type"] == kind and fragment in err["msg"]


def test_longest_prompt_missing_prompt_and_unexpected_fields(
    client: TestClient, bus: InMemoryBus
) -> None:
    see(bus)
    assert post(client, prompt="x" * MAX_PROMPT_LENGTH).status_code == 202
    err = only_error(client.post("/v1/tasks", json={"robot": "arm-0"}))
    assert err["loc"] == ["body", "prompt"] and err["type"] == "missing"
    err = only_error(post(client, robot="arm-0", constraint=["p2p"]))
    assert err["loc"] == ["body", "constraint"] and err["type"] == "extra_forbidden"


def test_503_names_each_missing_service(client: TestClient, bus: InMemoryBus) -> None:
    see(bus)
    bus.set_instances("segmenter")
    bus.set_instances("servo")
    r = post(client)
    assert r.status_code == 503 and r.headers["retry-after"] == "2"
    detail = r.json()["detail"]
    assert detail.startswith("no live instance of segmenter, servo:") and "composer" in detail
    assert bus.sent == []
    bus.set_instances("segmenter", "seg-a", "seg-b")
    bus.set_instances("servo", "servo-1")
    assert post(client).status_code == 202


def test_409_while_the_robot_is_busy(client: TestClient, bus: InMemoryBus) -> None:
    see(bus, "arm-0")
    see(bus, "arm-1")
    first = post(client, robot="arm-0").json()
    r = post(client, robot="arm-0", prompt="the mug")
    assert r.status_code == 409
    assert r.json()["detail"] == (
        f"robot 'arm-0' is busy with task {first['id']} (queued); wait for it to finish or "
        f"cancel it with DELETE /v1/tasks/{first['id']}"
    )
    assert post(client, robot="arm-1").status_code == 202
    report(bus, first, "failed", reason="target lost")
    assert post(client, robot="arm-0").status_code == 202


# ------------------------------------------------------------------------------------ GET


def test_get_follows_the_servo_reports(client: TestClient, bus: InMemoryBus, clock: Clock) -> None:
    see(bus)
    task = post(client).json()
    clock.advance(0.5)
    report(bus, task, "probing", reason="estimating the Jacobian", started_ns=clock.t)
    got = client.get(f"/v1/tasks/{task['id']}").json()
    assert got["state"] == "probing" and got["reason"] == "estimating the Jacobian"
    assert got["started"] is not None
    clock.advance(1)
    hist = np.array([[0, 40.0], [1, 25.0], [2, 9.0]])
    report(bus, task, "servoing", step=2, history=hist, error=np.array([3.0, 8.0, 0.1]))
    got = client.get(f"/v1/tasks/{task['id']}").json()
    assert got["state"] == "servoing" and got["step"] == 2
    assert got["history"] == [[0, 40.0], [1, 25.0], [2, 9.0]] and got["error_norm"] == 9.0
    assert got["error"] == [3.0, 8.0, 0.1]
    clock.advance(1)
    report(bus, task, "grasping", step=3, history=np.array([[3, 0.8]]))
    report(bus, task, "succeeded", step=3, reason="grasped banana-0")
    got = client.get(f"/v1/tasks/{task['id']}").json()
    assert got["state"] == "succeeded" and got["finished"] is not None
    at = {k: datetime.fromisoformat(got[k]) for k in ("created", "started", "updated", "finished")}
    assert at["created"] < at["started"] < at["finished"] == at["updated"]
    assert (at["finished"] - at["created"]).total_seconds() == 2.5
    assert [e["state"] for e in got["events"]] == [
        "queued",
        "probing",
        "servoing",
        "grasping",
        "succeeded",
    ]
    assert got["history"][-1] == [3, 0.8]


def test_unknown_task_is_404(client: TestClient) -> None:
    for r in (client.get("/v1/tasks/deadbeef"), client.delete("/v1/tasks/deadbeef")):
        assert r.status_code == 404
        assert r.json() == {"detail": "no task with id 'deadbeef'; list tasks with GET /v1/tasks"}


def test_list_is_newest_first_and_filters(
    client: TestClient, bus: InMemoryBus, clock: Clock
) -> None:
    see(bus, "arm-0")
    see(bus, "arm-1")
    a = post(client, robot="arm-0").json()
    clock.advance(1)
    b = post(client, robot="arm-1").json()
    report(bus, a, "succeeded")
    clock.advance(1)
    c = post(client, robot="arm-0").json()

    def ids(query: str = "") -> list[str]:
        r = client.get(f"/v1/tasks{query}")
        assert r.status_code == 200, r.text
        return [t["id"] for t in r.json()]

    assert ids() == [c["id"], b["id"], a["id"]]
    assert ids("?robot=arm-0") == [c["id"], a["id"]]
    assert ids("?state=succeeded") == [a["id"]]
    assert ids("?robot=arm-1&state=queued") == [b["id"]]
    assert ids("?limit=2") == [c["id"], b["id"]]
    assert "history" not in client.get("/v1/tasks").json()[0]
    err = only_error(client.get("/v1/tasks?state=done"))
    assert err["loc"] == ["query", "state"] and "'queued', 'probing'" in err["msg"]


# ------------------------------------------------------------------------------------ DELETE


def test_cancel_before_a_servo_picked_it_up(client: TestClient, bus: InMemoryBus) -> None:
    see(bus)
    task = post(client).json()
    r = client.delete(f"/v1/tasks/{task['id']}")
    assert r.status_code == 200 and r.json()["state"] == "cancelled"
    assert r.json()["cancel_requested"] is True
    start, cancel = bus.sent
    assert (start.action, cancel.action, cancel.task_id) == ("start", "cancel", task["id"])
    assert post(client).status_code == 202  # the robot is free again


def test_cancel_a_running_task_waits_for_the_servo(client: TestClient, bus: InMemoryBus) -> None:
    see(bus)
    task = post(client).json()
    report(bus, task, "servoing", step=4)
    r = client.delete(f"/v1/tasks/{task['id']}")
    assert r.status_code == 202
    assert r.json()["state"] == "servoing" and r.json()["cancel_requested"] is True
    assert bus.sent[-1].action == "cancel"
    assert post(client).status_code == 409  # still held until the servo confirms
    robots = client.get("/v1/robots").json()
    assert robots[0]["busy"] is True and robots[0]["active_task"] == task["id"]
    report(bus, task, "cancelled", reason="cancelled: arm held still")
    got = client.get(f"/v1/tasks/{task['id']}").json()
    assert got["state"] == "cancelled" and got["reason"] == "cancelled: arm held still"
    n = len(bus.sent)
    r = client.delete(f"/v1/tasks/{task['id']}")  # already over: nothing more to send
    assert r.status_code == 200 and r.json()["state"] == "cancelled" and len(bus.sent) == n


def test_timeouts_fail_the_task_and_cancel_it_on_the_bus(
    client: TestClient, bus: InMemoryBus, clock: Clock
) -> None:
    see(bus)
    task = post(client).json()
    clock.advance(5.5)
    got = client.get(f"/v1/tasks/{task['id']}").json()
    assert got["state"] == "failed" and "no servo acknowledged the task within 5 s" in got["reason"]
    assert [s.action for s in bus.sent] == ["start", "cancel"]


# ------------------------------------------------------------------------------------ others


def test_robots_show_last_state_and_busy(
    client: TestClient, bus: InMemoryBus, clock: Clock
) -> None:
    assert client.get("/v1/robots").json() == []
    see(bus, "arm-1", gripper_opening=0.04, grasped=None, ee_pose=np.array([0.3, 0.2, 1.57]))
    clock.advance(4)
    see(bus, "arm-0")
    task = post(client, robot="arm-0").json()
    clock.advance(1)
    arm0, arm1 = client.get("/v1/robots").json()
    assert arm0["id"] == "arm-0" and arm0["connected"] and arm0["busy"]
    assert arm0["active_task"] == task["id"] and arm0["active_state"] == "queued"
    assert arm0["seen_ago_s"] == 1.0 and arm0["joints"]["q"] == [0.1, -0.2, 0.3]
    assert arm1["connected"] is False and arm1["busy"] is False and arm1["active_task"] is None
    assert arm1["joints"]["gripper_opening"] == 0.04
    assert arm1["joints"]["ee_pose"] == [0.3, 0.2, 1.57] and arm1["joints"]["dq"] is None


def test_services_lists_live_instances(client: TestClient, bus: InMemoryBus) -> None:
    bus.set_instances("segmenter", "seg-b", "seg-a")
    bus.set_instances("servo")
    got = client.get("/v1/services").json()
    assert got["services"]["segmenter"] == ["seg-a", "seg-b"]
    assert got["services"]["sim"] == [] and got["services"]["composer"] == ["composer-1"]
    assert got["required"] == ["segmenter", "composer", "servo"]
    assert got["missing"] == ["servo"] and got["ready"] is False


def test_healthz(client: TestClient, bus: InMemoryBus) -> None:
    r = client.get("/healthz")
    assert r.status_code == 200
    body = r.json()
    assert body["status"] == "ok" and body["ready"] is True and body["missing_services"] == []
    assert body["robots_connected"] == 0 and body["tasks_active"] == 0
    bus.healthy = False
    r = client.get("/healthz")
    assert r.status_code == 503 and r.json()["status"] == "unavailable"


def test_openapi_docs(client: TestClient) -> None:
    assert client.get("/docs").status_code == 200
    spec = client.get("/openapi.json").json()
    assert set(spec["paths"]) >= {
        "/v1/tasks",
        "/v1/tasks/{task_id}",
        "/v1/robots",
        "/v1/services",
        "/healthz",
    }
    body = spec["components"]["schemas"]["TaskCreate"]["properties"]
    assert body["constraints"]["items"]["enum"] == ["p2p", "p2l", "l2l", "par"]
    assert body["prompt"]["maxLength"] == MAX_PROMPT_LENGTH


def test_lifespan_starts_and_closes_the_bus(bus: InMemoryBus) -> None:
    app = create_app(bus, security=OPEN)
    assert not bus.started
    with TestClient(app):
        assert bus.started and not bus.closed
    assert bus.closed


def test_gateway_never_imports_torch() -> None:
    code = (
        "import sys\n"
        "import services.gateway.app as app\n"
        "from services.gateway.bus import InMemoryBus\n"
        "from services.gateway.security import SecuritySettings\n"
        "import services.gateway.zenoh_bus, services.gateway.cli, services.gateway.store\n"
        "app.create_app(InMemoryBus(), security=SecuritySettings.disabled(), db=':memory:')\n"
        "print('torch' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_cli_declares_the_gateway_and_bus_flags(monkeypatch: pytest.MonkeyPatch) -> None:
    from services.cli import CliError
    from services.gateway import cli

    parser = argparse.ArgumentParser()
    cli.register(parser.add_subparsers(dest="command"))
    argv = ["gateway", "--port", "8123", "--require", "servo", "--mode", "client"]
    args = parser.parse_args([*argv, "--connect", "tcp/router:7447", "--no-multicast"])
    assert (args.port, args.require, args.connect, args.mode) == (
        8123,
        ["servo"],
        ["tcp/router:7447"],
        "client",
    )
    assert args.func is cli.run and args.ack_timeout == 10.0
    with pytest.raises(SystemExit):
        parser.parse_args(["gateway", "--port", "70000"])
    monkeypatch.setenv("PROMPTSERVO_GATEWAY_HOST", "0.0.0.0")
    monkeypatch.setenv("PROMPTSERVO_GATEWAY_PORT", "9001")
    assert cli._address(parser.parse_args(["gateway"])) == ("0.0.0.0", 9001)
    assert cli._address(parser.parse_args(["gateway", "--port", "9002"])) == ("0.0.0.0", 9002)
    monkeypatch.setenv("PROMPTSERVO_GATEWAY_PORT", "http")
    with pytest.raises(CliError, match="PROMPTSERVO_GATEWAY_PORT"):
        cli._address(parser.parse_args(["gateway"]))
