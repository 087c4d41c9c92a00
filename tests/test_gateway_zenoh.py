"""The gateway on a real Zenoh router on loopback, with a fake servo, robot and services."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import zenoh
from fastapi.testclient import TestClient

from services.bus import keys
from services.bus.messages import JointState, TaskSpec, TaskStatus
from services.bus.runtime import (
    FifoSubscriber,
    declare_liveliness,
    declare_publisher,
    live_instances,
    open_router,
    publish,
)
from services.bus.session import BusSettings, open_session
from services.gateway.app import create_app
from services.gateway.security import SecuritySettings
from services.gateway.settings import GatewaySettings
from services.gateway.zenoh_bus import ZenohGatewayBus

pytestmark = pytest.mark.timeout(60)

ROBOT = "arm-0"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def until(pred: Callable[[], Any], timeout: float = 5.0, every: float = 0.02) -> Any:
    deadline = time.monotonic() + timeout
    while True:
        got = pred()
        if got or time.monotonic() > deadline:
            return got
        time.sleep(every)


@pytest.fixture(scope="module")
def endpoint() -> Iterator[str]:
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = open_router([ep], multicast=False)
    yield ep
    router.close()


def settings_for(endpoint: str) -> BusSettings:
    return BusSettings(mode="client", connect=(endpoint,), multicast=False)


@pytest.fixture
def peer(endpoint: str) -> Iterator[zenoh.Session]:
    """The other side of the bus: robot, services and servo, in one client session."""
    session = open_session(settings_for(endpoint))
    yield session
    session.close()


@pytest.fixture
def robot(peer: zenoh.Session) -> Iterator[None]:
    """A robot publishing its joint state at 20 Hz."""
    stop = threading.Event()
    pub = declare_publisher(peer, ROBOT, "joints")

    def run() -> None:
        frame = 0
        while not stop.wait(0.05):
            pub.put(JointState(robot=ROBOT, frame_id=frame, q=np.array([0.0, 0.5, -0.5])))
            frame += 1

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    yield
    stop.set()
    thread.join(2)
    pub.close()


@pytest.fixture
def client(endpoint: str) -> Iterator[TestClient]:
    bus = ZenohGatewayBus.open(
        settings_for(endpoint), instance="gw-test", republish_interval_s=0.1, give_up_s=5.0
    )
    app = create_app(
        bus,
        GatewaySettings(robot_timeout_s=1.0, ack_timeout_s=5.0),
        security=SecuritySettings.disabled(rate_limit=None),
    )
    try:
        with TestClient(app) as c:
            yield c
    finally:
        bus.close()  # idempotent; covers a failed startup


class FakeServo:
    """Receives the task specs of ROBOT and answers with TaskStatus messages."""

    def __init__(self, session: zenoh.Session) -> None:
        self.session = session
        self.sub = FifoSubscriber(session, keys.task_key(ROBOT), TaskSpec)

    def next_spec(self, action: str, timeout: float = 3.0) -> TaskSpec:
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            spec = self.sub.recv(timeout=left)
            if spec is not None and spec.action == action:
                return spec
        raise AssertionError(f"no {action} TaskSpec reached the servo within {timeout} s")

    def drain(self) -> list[TaskSpec]:
        out = []
        while (spec := self.sub.try_recv()) is not None:
            out.append(spec)
        return out

    def report(self, spec: TaskSpec, state: str, **kw: Any) -> None:
        publish(
            self.session,
            TaskStatus(robot=ROBOT, frame_id=0, task_id=spec.task_id, state=state, **kw),  # type: ignore[arg-type]
        )

    def close(self) -> None:
        self.sub.close()


def report_until(
    client: TestClient, servo: FakeServo, spec: TaskSpec, state: str, **kw: Any
) -> dict[str, Any]:
    """Publish a status until the gateway shows it (a first put right after a peer's
    subscription appears may be lost, as with task specs)."""

    def shown() -> dict[str, Any] | None:
        servo.report(spec, state, **kw)
        got = client.get(f"/v1/tasks/{spec.task_id}").json()
        return got if got["state"] == state else None

    got = until(shown, timeout=3.0, every=0.05)
    assert got, f"the gateway never showed {state} for {spec.task_id}"
    return got


def test_tasks_travel_over_the_bus(client: TestClient, peer: zenoh.Session, robot: None) -> None:
    assert until(lambda: any(r["connected"] for r in client.get("/v1/robots").json()))
    r = client.post("/v1/tasks", json={"prompt": "grasp the yellow banana"})
    assert r.status_code == 503
    assert r.json()["detail"].startswith("no live instance of segmenter, composer, servo:")

    tokens = [
        declare_liveliness(peer, "segmenter", "seg-1"),
        declare_liveliness(peer, "composer", "comp-1"),
        declare_liveliness(peer, "servo", "servo-1"),
        declare_liveliness(peer, "sim", "sim-1"),
    ]
    assert until(lambda: client.get("/v1/services").json()["ready"])
    services = client.get("/v1/services").json()["services"]
    assert services["segmenter"] == ["seg-1"] and services["sim"] == ["sim-1"]
    assert services["gateway"] == ["gw-test"]  # the gateway announces itself too

    servo = FakeServo(peer)
    try:
        # robot omitted: exactly one is connected
        r = client.post("/v1/tasks", json={"prompt": "grasp the yellow banana"})
        assert r.status_code == 202, r.text
        task_id = r.json()["id"]
        spec = servo.next_spec("start")
        assert spec.task_id == task_id and spec.prompt == "grasp the yellow banana"
        assert spec.constraints == ("p2p", "par") and spec.grasp is True

        got = report_until(client, servo, spec, "probing", reason="probing")
        assert got["started"] is not None
        time.sleep(0.15)  # let a put already on its way land
        servo.drain()
        time.sleep(0.4)  # republished every 0.1 s until acknowledged, then never again
        assert servo.drain() == []
        history = np.array([[0, 30.0], [1, 12.0], [2, 2.5]])
        got = report_until(client, servo, spec, "servoing", step=2, history=history)
        assert got["history"] == history.tolist() and got["error_norm"] == 2.5
        got = report_until(client, servo, spec, "succeeded", step=2, reason="grasped banana-0")
        assert got["finished"] is not None and got["reason"] == "grasped banana-0"
        robots = client.get("/v1/robots").json()
        assert robots[0]["id"] == ROBOT and robots[0]["busy"] is False

        # cancel: the servo gets a cancel spec, holds the arm, and confirms
        r = client.post("/v1/tasks", json={"robot": ROBOT, "prompt": "the red mug"})
        assert r.status_code == 202, r.text
        spec = servo.next_spec("start")
        report_until(client, servo, spec, "servoing", step=1)
        r = client.delete(f"/v1/tasks/{spec.task_id}")
        assert r.status_code == 202 and r.json()["cancel_requested"] is True
        cancel = servo.next_spec("cancel")
        assert cancel.task_id == spec.task_id and cancel.frame_id > spec.frame_id
        got = report_until(client, servo, cancel, "cancelled", reason="cancelled; arm held")
        assert got["reason"] == "cancelled; arm held"

        # a service that goes away brings the 503 back, naming it
        tokens.pop(2).undeclare()
        assert until(lambda: client.get("/v1/services").json()["missing"] == ["servo"])
        r = client.post("/v1/tasks", json={"prompt": "the mug"})
        assert r.status_code == 503 and "no live instance of servo:" in r.json()["detail"]
    finally:
        servo.close()
        for token in tokens:
            token.undeclare()


def test_the_command_serves_and_stops_cleanly_on_sigterm(
    endpoint: str, peer: zenoh.Session, tmp_path: Path
) -> None:
    port = free_port()
    key = "zenoh-test-" + "k" * 24
    (tmp_path / "keys").write_text(f"{key}\n")
    cmd = [
        sys.executable,
        "-m",
        "services.gateway",
        "--port",
        str(port),
        "--instance",
        "gw-proc",
        "--log-level",
        "info",  # with uvicorn's access log, which must not show the key
        "--api-keys-file",
        str(tmp_path / "keys"),
        "--db",
        str(tmp_path / "gateway.sqlite3"),
        "--mode",
        "client",
        "--connect",
        endpoint,
        "--no-multicast",
    ]
    env = {k: v for k, v in os.environ.items() if not k.startswith("PROMPTSERVO_")}
    env["PYTHONUNBUFFERED"] = "1"
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:

        def healthy() -> bool:
            try:
                return httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=0.5).status_code == 200
            except httpx.HTTPError:
                return proc.poll() is not None  # stop waiting if it died

        assert until(healthy, timeout=15.0, every=0.1) and proc.poll() is None, proc.stderr
        assert until(lambda: live_instances(peer, "gateway") == ["gw-proc"], timeout=3.0)
        base = f"http://127.0.0.1:{port}"
        assert httpx.get(f"{base}/v1/tasks", timeout=2).status_code == 401
        assert httpx.get(f"{base}/v1/tasks?token={key}&limit=3", timeout=2).status_code == 200
        auth = {"Authorization": f"Bearer {key}"}
        assert httpx.get(f"{base}/v1/robots", headers=auth, timeout=2).status_code == 200
        assert "promptservo_gateway_http_requests_total" in httpx.get(f"{base}/metrics").text
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=10)
        assert proc.returncode == 0, err
        assert "Traceback" not in err
        assert "GET /v1/tasks?limit=3 HTTP/1.1" in out + err  # logged, without the token
        assert key not in out + err
        assert (tmp_path / "gateway.sqlite3").is_file()
        assert until(lambda: live_instances(peer, "gateway", timeout=0.3) == [], timeout=3.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
def test_a_dead_consumer_thread_shows_in_healthz_and_is_restarted(endpoint: str) -> None:
    """D8: a gateway thread that dies (here: its loop is made to raise an exception no handler
    catches) makes /healthz unavailable, naming it, until the watchdog has restarted it; an
    ordinary exception in a handler is logged and counted, and the thread goes on."""
    bus = ZenohGatewayBus.open(settings_for(endpoint), instance="gw-d8")
    seen: list[TaskStatus] = []
    calls = {"n": 0}

    def on_status(status: TaskStatus) -> None:
        calls["n"] += 1
        if status.task_id == "boom":
            raise RuntimeError("a handler bug")
        if status.task_id == "die":
            raise SystemExit("the thread dies")  # not an Exception: escapes every handler
        seen.append(status)

    bus.start(on_status)
    peer = open_session(settings_for(endpoint))
    try:
        assert bus.health().ok
        for tid in ("boom", "ok-1"):
            publish(peer, TaskStatus(robot=ROBOT, frame_id=0, task_id=tid, state="queued"))
        assert until(lambda: [s.task_id for s in seen] == ["ok-1"], 5)
        assert bus.consumer_errors == 1 and bus.health().ok
        states: list[str] = []
        orig = bus._threads["gateway:status"].check  # noqa: SLF001

        def slow_check() -> bool:  # record /healthz while the thread is down, then restart it
            if not bus._threads["gateway:status"].alive:  # noqa: SLF001
                states.append(bus.health().detail)
            return orig()

        bus._threads["gateway:status"].check = slow_check  # type: ignore[method-assign]  # noqa: SLF001
        publish(peer, TaskStatus(robot=ROBOT, frame_id=0, task_id="die", state="queued"))
        assert until(lambda: bus.thread_states()["gateway:status"]["restarts"] == 1, 5)
        assert states and "not running: gateway:status" in states[0]
        assert until(lambda: bus.health().ok, 5)
        assert "restarted threads: gateway:status x1" in bus.health().detail
        publish(peer, TaskStatus(robot=ROBOT, frame_id=0, task_id="ok-2", state="queued"))
        assert until(lambda: [s.task_id for s in seen] == ["ok-1", "ok-2"], 5)
    finally:
        peer.close()
        bus.close()
