"""A gateway restart loses no task: the registry's reconciliation rules, two apps over one
database file, and the real command restarted mid-task on a real Zenoh router."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient

from services.bus.messages import JointState, TaskStatus
from services.gateway.app import create_app
from services.gateway.bus import InMemoryBus
from services.gateway.registry import TaskRecord, TaskRegistry
from services.gateway.security import SecuritySettings
from services.gateway.settings import GatewaySettings
from services.gateway.store import TaskStore

S = 1_000_000_000
KEY = "persist-" + "k" * 30
OPEN = SecuritySettings.disabled(rate_limit=None)


class Clock:
    def __init__(self) -> None:
        self.t = 1_760_000_000 * S

    def __call__(self) -> int:
        return self.t

    def advance(self, seconds: float) -> None:
        self.t += int(seconds * S)


def status(record: TaskRecord | dict[str, Any], state: str, **kw: Any) -> TaskStatus:
    get = record.get if isinstance(record, dict) else lambda k: getattr(record, k)
    return TaskStatus(robot=get("robot"), frame_id=0, task_id=get("id"), state=state, **kw)  # type: ignore[arg-type]


# ------------------------------------------------------------------------------------ rules


def registry_on(clock: Clock) -> TaskRegistry:
    return TaskRegistry(ack_timeout_s=5.0, status_timeout_s=20.0, clock=clock)


def test_restore_reconciles_the_tasks_that_were_active() -> None:
    clock = Clock()
    before = registry_on(clock)
    done = before.create(robot="r0", prompt="a", constraints=("p2p",), grasp=True)
    before.apply_status(status(done, "succeeded", reason="grasped"))
    running = before.create(robot="r1", prompt="b", constraints=("p2p",), grasp=True)
    before.apply_status(status(running, "servoing", step=4, history=np.array([[4, 2.0]])))
    unseen = before.create(robot="r2", prompt="c", constraints=("p2p",), grasp=True)
    stopping = before.create(robot="r3", prompt="d", constraints=("p2p",), grasp=True)
    before.apply_status(status(stopping, "probing"))
    before.request_cancel(stopping.id)
    saved = before.tasks()[::-1]  # oldest first, as the store loads them

    clock.advance(60)  # the gateway was down a minute
    after = registry_on(clock)
    seen: list[TaskRecord] = []
    after.add_listener(seen.append)
    to_cancel = after.restore(saved)
    assert [r.id for r in after.tasks()][::-1] == [r.id for r in saved]
    assert after.get(done.id).state == "succeeded" and done.id not in {r.id for r in seen}
    failed = after.get(unseen.id)
    assert failed.state == "failed" and "before a servo acknowledged" in failed.reason
    follow = after.get(running.id)
    assert follow.state == "servoing" and follow.restored_ns == clock.t
    assert "gateway restarted" in follow.reason and follow.history.tolist() == [[4, 2.0]]
    assert {r.id for r in to_cancel} == {unseen.id, stopping.id}
    assert set(after.active_tasks()) == {"r1", "r3"}
    assert after.expire() == []  # not at once: the restart gives the servos ack_timeout

    after.apply_status(status(running, "servoing", step=5, history=np.array([[5, 1.0]])))
    clock.advance(6)  # past ack_timeout since the restart: r1 reported, r3 did not confirm
    (ended,) = after.expire()
    assert ended.id == stopping.id and ended.state == "cancelled"
    assert after.get(running.id).history.tolist() == [[4, 2.0], [5, 1.0]]
    clock.advance(15)  # r1 silent for 21 s > status_timeout: the ordinary rule again
    (late,) = after.expire()
    assert late.id == running.id and "no status from the servo for 20 s" in late.reason
    with pytest.raises(RuntimeError, match="empty"):
        after.restore(saved)


def test_a_restored_task_nobody_reports_on_fails_with_the_restart_as_reason() -> None:
    clock = Clock()
    before = registry_on(clock)
    t = before.create(robot="r1", prompt="b", constraints=("p2p",), grasp=True)
    before.apply_status(status(t, "grasping"))
    after = registry_on(clock)
    after.restore(before.tasks())
    clock.advance(5.5)
    (ended,) = after.expire()
    assert ended.state == "failed"
    assert ended.reason.startswith("the gateway restarted while the task was grasping")


# ------------------------------------------------------------------------------------ two apps


def test_a_second_app_over_the_same_file_reads_every_task_back(tmp_path: Path) -> None:
    db = tmp_path / "runs" / "gateway.sqlite3"
    clock = Clock()
    settings = GatewaySettings(ack_timeout_s=5.0, status_timeout_s=20.0)

    def bus() -> InMemoryBus:
        b = InMemoryBus(clock=clock)
        for service in ("segmenter", "composer", "servo"):
            b.set_instances(service, f"{service}-1")
        for robot in ("r0", "r1", "r2", "r3"):
            b.see_joints(JointState(robot=robot, frame_id=1, q=np.zeros(3)))
        return b

    first = bus()
    app = create_app(first, settings, clock=clock, security=OPEN, db=db)
    with TestClient(app) as c:
        ids = {}
        for robot in ("r0", "r1", "r2", "r3"):
            r = c.post("/v1/tasks", json={"robot": robot, "prompt": f"the mug on {robot}"})
            assert r.status_code == 202, r.text
            ids[robot] = r.json()["id"]
        history = np.array([[0, 9.0], [1, 4.0], [2, 0.5]])
        first.emit_status(status(c.get(f"/v1/tasks/{ids['r0']}").json(), "probing"))
        first.emit_status(
            status({"robot": "r0", "id": ids["r0"]}, "succeeded", step=2, history=history,
                   reason="grasped mug-0", error=np.array([0.1, 0.2]))
        )  # fmt: skip
        first.emit_status(status({"robot": "r1", "id": ids["r1"]}, "servoing", step=7))
        first.emit_status(status({"robot": "r3", "id": ids["r3"]}, "probing"))
        assert c.delete(f"/v1/tasks/{ids['r3']}").status_code == 202
        before = {t["id"]: t for t in c.get("/v1/tasks").json()}
        full_r0 = c.get(f"/v1/tasks/{ids['r0']}").json()
    assert first.closed  # the app's shutdown closed the bus, then flushed and closed the store

    clock.advance(3)
    second = bus()
    app2 = create_app(second, settings, clock=clock, security=OPEN, db=db)
    with TestClient(app2) as c:
        after = c.get("/v1/tasks").json()
        assert [t["id"] for t in after] == [t["id"] for t in before.values()]  # newest first
        assert c.get(f"/v1/tasks/{ids['r0']}").json() == full_r0  # history, events, all
        by_id = {t["id"]: t for t in after}
        assert by_id[ids["r2"]]["state"] == "failed"
        assert "restarted before a servo acknowledged" in by_id[ids["r2"]]["reason"]
        assert by_id[ids["r1"]]["state"] == "servoing" and by_id[ids["r1"]]["step"] == 7
        assert by_id[ids["r3"]]["cancel_requested"] is True
        # the restart told the servos: a cancel for the unacknowledged task and the pending one
        assert sorted((s.task_id, s.action) for s in second.sent) == sorted(
            [(ids["r2"], "cancel"), (ids["r3"], "cancel")]
        )
        # the servo still runs r1: its next reports are followed as if nothing happened
        r = c.post("/v1/tasks", json={"robot": "r1", "prompt": "another"})
        assert r.status_code == 409  # the restored task still holds its robot
        second.emit_status(status(by_id[ids["r1"]], "succeeded", step=9, reason="grasped"))
        second.emit_status(status(by_id[ids["r3"]], "cancelled", reason="held"))
        got = c.get(f"/v1/tasks/{ids['r1']}").json()
        assert got["state"] == "succeeded" and got["reason"] == "grasped"
        states = [e["state"] for e in got["events"]]
        assert states == ["queued", "servoing", "servoing", "succeeded"]  # restart noted
        assert c.get(f"/v1/tasks/{ids['r3']}").json()["state"] == "cancelled"
        metrics = c.get("/metrics").text
        assert "promptservo_gateway_tasks_restored_total 4.0" in metrics
        assert 'promptservo_gateway_task_outcomes_total{state="failed"} 1.0' in metrics
    # and a third start sees the outcomes of the second
    with TestClient(create_app(bus(), settings, clock=clock, security=OPEN, db=db)) as c:
        states = {t["id"]: t["state"] for t in c.get("/v1/tasks").json()}
        assert states == {
            ids["r0"]: "succeeded",
            ids["r1"]: "succeeded",
            ids["r2"]: "failed",
            ids["r3"]: "cancelled",
        }


def test_without_a_db_nothing_is_written(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    with TestClient(create_app(InMemoryBus(), security=OPEN)) as c:
        assert c.get("/v1/tasks").json() == []
    assert list(tmp_path.iterdir()) == []


def test_store_outlives_a_crash_without_shutdown(tmp_path: Path) -> None:
    """No lifespan exit (as if killed): what was flushed is there, tasks read back."""
    db = tmp_path / "gw.sqlite3"
    clock = Clock()
    bus = InMemoryBus(clock=clock)
    for service in ("segmenter", "composer", "servo"):
        bus.set_instances(service, "x")
    bus.see_joints(JointState(robot="r0", frame_id=1, q=np.zeros(3)))
    app = create_app(bus, clock=clock, security=OPEN, db=db)
    client = TestClient(app)
    client.__enter__()
    tid = client.post("/v1/tasks", json={"prompt": "the cup"}).json()["id"]
    bus.emit_status(status({"robot": "r0", "id": tid}, "servoing", step=3))
    store: TaskStore = app.state.gateway.store
    assert store.flush()
    with TaskStore(db) as reader:  # a second reader while the first still has it open (WAL)
        (back,) = reader.load()
        assert back.id == tid and back.state == "servoing" and back.step == 3
    client.__exit__(None, None, None)


# ------------------------------------------------------------------------------------ process


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def until(pred: Callable[[], Any], timeout: float = 10.0, every: float = 0.05) -> Any:
    deadline = time.monotonic() + timeout
    while True:
        got = pred()
        if got or time.monotonic() > deadline:
            return got
        time.sleep(every)


@pytest.fixture
def router_endpoint() -> Iterator[str]:
    from services.bus.runtime import open_router

    ep = f"tcp/127.0.0.1:{free_port()}"
    router = open_router([ep], multicast=False)
    yield ep
    router.close()


@pytest.mark.timeout(90)
def test_the_command_restarted_mid_task_keeps_every_task(
    tmp_path: Path, router_endpoint: str
) -> None:
    import zenoh  # noqa: F401  (the real bus; the gateway's own dependency)

    from services.bus.runtime import declare_liveliness, declare_publisher, publish
    from services.bus.session import BusSettings, open_session

    keyfile = tmp_path / "keys"
    keyfile.write_text(f"# test key\n{KEY}\n")
    db = tmp_path / "state" / "gateway.sqlite3"
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    headers = {"Authorization": f"Bearer {KEY}"}
    cmd = [
        sys.executable, "-m", "services.gateway", "--port", str(port), "--instance", "gw-p",
        "--api-keys-file", str(keyfile), "--db", str(db), "--log-level", "info",
        "--log-format", "json", "--ack-timeout", "20", "--mode", "client", "--connect",
        router_endpoint, "--no-multicast",
    ]  # fmt: skip
    env = {k: v for k, v in os.environ.items() if not k.startswith("PROMPTSERVO_")}
    env["PYTHONUNBUFFERED"] = "1"

    def start() -> subprocess.Popen[str]:
        proc = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env
        )

        def up() -> bool:
            try:
                return httpx.get(f"{base}/healthz", timeout=0.5).status_code == 200
            except httpx.HTTPError:
                return proc.poll() is not None

        assert until(up, timeout=20) and proc.poll() is None, proc.communicate()[1]
        return proc

    def stop(proc: subprocess.Popen[str]) -> str:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=15)
        assert proc.returncode == 0, err
        return err

    def get(path: str) -> Any:
        r = httpx.get(f"{base}{path}", headers=headers, timeout=3)
        assert r.status_code == 200, r.text
        return r.json()

    peer = open_session(BusSettings(mode="client", connect=(router_endpoint,), multicast=False))
    tokens = [declare_liveliness(peer, s, f"{s}-1") for s in ("segmenter", "composer", "servo")]
    joints = {r: declare_publisher(peer, r, "joints") for r in ("r0", "r1")}
    procs: list[subprocess.Popen[str]] = []

    def see_robots() -> bool:
        for robot, pub in joints.items():
            pub.put(JointState(robot=robot, frame_id=1, q=np.zeros(3)))
        return all(r["connected"] for r in get("/v1/robots")) and len(get("/v1/robots")) == 2

    def report_until(tid: str, robot: str, state: str, **kw: Any) -> dict[str, Any]:
        def shown() -> dict[str, Any] | None:
            publish(peer, TaskStatus(robot=robot, frame_id=0, task_id=tid, state=state, **kw))  # type: ignore[arg-type]
            got = get(f"/v1/tasks/{tid}")
            return got if got["state"] == state and got["step"] == kw.get("step", 0) else None

        got = until(shown, timeout=10, every=0.1)
        assert got, f"the gateway never showed {state} for {tid}"
        return got  # type: ignore[no-any-return]

    try:
        procs.append(start())
        assert httpx.get(f"{base}/v1/tasks", timeout=3).status_code == 401
        assert until(lambda: get("/v1/services")["ready"] and see_robots(), timeout=15)
        posted = {}
        for robot in ("r0", "r1"):
            r = httpx.post(f"{base}/v1/tasks", json={"robot": robot, "prompt": "the mug"},
                           headers=headers, timeout=3)  # fmt: skip
            assert r.status_code == 202, r.text
            posted[robot] = r.json()["id"]
        report_until(posted["r0"], "r0", "succeeded", step=3, reason="grasped mug-0",
                     history=np.array([[1, 5.0], [2, 2.0], [3, 0.5]]))  # fmt: skip
        mid = report_until(posted["r1"], "r1", "servoing", step=2,
                           history=np.array([[1, 8.0], [2, 6.0]]))  # fmt: skip
        before = get("/v1/tasks")

        log = stop(procs.pop())  # the restart, mid-task on r1
        assert KEY not in log
        lines = [ln for ln in log.splitlines() if ln.startswith("{")]
        assert lines and all('"service": "gateway"' in ln for ln in lines)
        assert any(f'"task": "{posted["r1"]}"' in ln for ln in lines)  # JSON logs carry ids
        procs.append(start())

        after = get("/v1/tasks")
        assert [t["id"] for t in after] == [t["id"] for t in before]
        assert get(f"/v1/tasks/{posted['r0']}")["history"] == [[1, 5.0], [2, 2.0], [3, 0.5]]
        restored = get(f"/v1/tasks/{posted['r1']}")
        assert restored["state"] == "servoing" and restored["history"] == mid["history"]
        # the servo carries on; the new gateway follows the task to its end
        assert until(see_robots, timeout=10)
        done = report_until(posted["r1"], "r1", "succeeded", step=4, reason="grasped",
                            history=np.array([[3, 1.0], [4, 0.1]]))  # fmt: skip
        assert done["history"] == [[1, 8.0], [2, 6.0], [3, 1.0], [4, 0.1]]
        metrics = httpx.get(f"{base}/metrics", timeout=3).text
        assert "promptservo_gateway_tasks_restored_total 2.0" in metrics
        stop(procs.pop())
    finally:
        for proc in procs:
            proc.kill()
            proc.communicate()
        for pub in joints.values():
            pub.close()
        for token in tokens:
            token.undeclare()
        peer.close()
