"""Every subscriber loop survives any message: refused or failed messages are counted and logged,
and the loop goes on (issue 14, D1 and D2, over a real Zenoh router on loopback)."""

from __future__ import annotations

import argparse
import logging
import socket
import threading
import time
import urllib.request
from collections.abc import Iterator

import numpy as np
import pytest
import zenoh
from hostile_frames import all_hostile

from services.bus import keys
from services.bus.messages import JointCommand, JointState, TaskSpec
from services.bus.observability import MessageFailures, ServiceMetrics, topic_of
from services.bus.runtime import FifoSubscriber, open_router, publish
from services.bus.session import BusSettings, open_session

pytestmark = pytest.mark.timeout(120)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def bus() -> Iterator[tuple[str, zenoh.Session]]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_router([endpoint])
    session = open_session(BusSettings(mode="client", connect=(endpoint,), multicast=False))
    try:
        yield endpoint, session
    finally:
        session.close()
        router.close()


def failures_of(metrics: ServiceMetrics) -> dict[tuple[str, str], float]:
    out = {}
    for family in metrics.registry.collect():
        if family.name == "promptservo_message_failures":
            for s in family.samples:
                if s.name.endswith("_total"):
                    out[(s.labels["topic"], s.labels["stage"])] = s.value
    return out


def test_topic_labels_stay_few() -> None:
    assert topic_of("promptservo/robots/robot-7/command") == "command"
    assert topic_of("promptservo/robots/*/mask") == "mask"
    assert topic_of("promptservo/segment/seg-0") == "promptservo/segment"


def test_guard_counts_logs_and_swallows(caplog: pytest.LogCaptureFixture) -> None:
    metrics = ServiceMetrics("test", "t0")
    failures = MessageFailures(metrics)
    with caplog.at_level(logging.WARNING, "promptservo.observability"):
        for _ in range(50):
            with failures.guard("task", "a task"):
                raise RecursionError("deep")
        with failures.guard("task"):
            pass
    assert failures_of(metrics) == {("task", "handle"): 50}
    lines = [r for r in caplog.records if "handling a task failed" in r.getMessage()]
    assert 1 <= len(lines) <= 3  # rate-limited: a flood of bad messages is not a flood of logs
    failures.refused("command", "refused a joint target")
    assert failures_of(metrics)[("command", "refused")] == 1


def test_subscriber_skips_every_hostile_payload_and_counts_it(
    bus: tuple[str, zenoh.Session],
) -> None:
    _, session = bus
    metrics = ServiceMetrics("test", "t0")
    failures = MessageFailures(metrics)
    key = keys.robot_key("robot-0", "task")
    sub = FifoSubscriber(session, keys.all_robots_key("task"), TaskSpec, capacity=1024)
    failures.watch(sub)
    seen: list[str] = []
    boom = threading.Event()

    def consume(spec: TaskSpec) -> None:
        if not boom.is_set():
            boom.set()
            raise ValueError("the first good message makes the consumer fail once")
        seen.append(spec.task_id)

    thread = sub.run_in_thread(consume)
    time.sleep(0.5)  # the subscription reaches the router
    hostile = all_hostile()["task"]
    for payload in hostile.values():
        session.put(key, payload)
    for tid in ("first", "second"):
        publish(session, TaskSpec(robot="robot-0", frame_id=0, task_id=tid, prompt="the apple"))
    deadline = time.monotonic() + 20
    while seen != ["second"] and time.monotonic() < deadline:
        time.sleep(0.05)
    try:
        assert seen == ["second"] and thread.is_alive()
        counts = failures_of(metrics)
        assert counts[("task", "decode")] == len(hostile) == sub.rejected
        assert counts[("task", "handle")] == 1
    finally:
        sub.close()


def sim_args(endpoint: str, tmp: str, metrics_port: int) -> argparse.Namespace:
    from services.sim.service import add_arguments

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return parser.parse_args(
        ["--instance", "sim-guard", "--no-video", "--out", tmp, "--rate", "20"]
        + ["--mode", "client", "--connect", endpoint, "--no-multicast"]
        + ["--metrics-port", str(metrics_port), "--metrics-host", "127.0.0.1"]
    )


def test_the_sim_refuses_bad_commands_and_keeps_running(
    bus: tuple[str, zenoh.Session], tmp_path: object
) -> None:
    """D2: NaN, out-of-limits and malformed commands on the command key neither move nor kill
    the sim; it goes on publishing joint states, and counts each refusal."""
    from services.sim.service import run

    endpoint, session = bus
    port = free_port()
    stop = threading.Event()
    result: list[int] = []
    sim = threading.Thread(
        target=lambda: result.append(run(sim_args(endpoint, str(tmp_path), port), stop)),
        daemon=True,
    )
    sim.start()
    joints = FifoSubscriber(session, keys.joints_key("robot-0"), JointState, capacity=4096)
    try:
        first = joints.recv(timeout=60)
        assert first is not None, "the sim published no joint state"
        q0 = first.q.copy()
        key = keys.command_key("robot-0")
        for payload in all_hostile()["command"].values():
            session.put(key, payload)  # NaN and inf q_target among them
        for bad in ([9.0, 9.0, 9.0], [0.0, 0.0]):  # out of limits; wrong joint count
            publish(session, JointCommand(robot="robot-0", frame_id=1, q_target=np.array(bad)))
        time.sleep(1.0)
        while joints.try_recv() is not None:
            pass
        later = joints.recv(timeout=10)
        assert sim.is_alive() and later is not None, "the sim stopped publishing"
        assert np.all(np.isfinite(later.q)) and np.allclose(later.q, q0, atol=1e-3)
        text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5).read()
        text = text.decode()
        refused = [ln for ln in text.splitlines() if ln.startswith("promptservo_message_fail")]
        assert any('stage="refused"' in ln and 'topic="command"' in ln for ln in refused), text
        assert any('stage="decode"' in ln and 'topic="command"' in ln for ln in refused), text
    finally:
        joints.close()
        stop.set()
        sim.join(30)
    assert result == [0]
