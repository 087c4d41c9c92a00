"""A bus fuzz test against a real `promptservo up` on loopback (issue 14, D1).

Garbage, truncated, deep-JSON, huge-integer, wrong-version, wrong-type and NaN-array payloads go
to every robot key (camera, joints, mask, constraints, command, task, status), to the segment,
oracle and info queryables, and a few well-formed but hostile messages follow (an out-of-limits
joint command, huge finite constraint errors and joint states, a status for no known task).
Afterwards every process of the stack is alive and a task through the gateway succeeds.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hostile_frames import all_hostile

from services.bus import keys
from services.bus.messages import Constraints, JointCommand, JointState, TaskStatus
from services.bus.runtime import LivelinessWatcher, publish
from services.bus.session import BusSettings, open_session
from services.cli import build_parser
from services.launcher.deathsig import dying_with_this_process
from services.launcher.demo import DEMO_SCENE

pytestmark = [pytest.mark.timeout(240), pytest.mark.slow]

ROBOT = "robot-0"
SERVICES = {
    "segmenter": "segmenter-0",
    "composer": "composer-0",
    "servo": "servo-0",
    "sim": "sim-0",
    "gateway": "gateway-0",
}
TOPICS = ("camera", "joints", "mask", "constraints", "command", "task", "status")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def http(method: str, url: str, body: Any = None) -> tuple[int, Any]:
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(url, data=data, method=method)
    req.add_header("Content-Type", "application/json")
    try:
        with urllib.request.urlopen(req, timeout=10) as resp:
            return resp.status, json.loads(resp.read() or b"null")
    except urllib.error.HTTPError as exc:
        return exc.code, json.loads(exc.read() or b"null")


def up_flags() -> list[str]:
    """``--insecure-bus`` where `up` has it: this test plays a peer that is allowed on the bus
    (the closed bus of issue 14 refuses an unauthenticated one before any payload is read)."""
    up = build_parser()._subparsers._group_actions[0].choices["up"]  # type: ignore[union-attr]
    return ["--insecure-bus"] if "--insecure-bus" in up._option_string_actions else []


class Up:
    """`promptservo up` in its own process group, its output collected by a reader thread."""

    def __init__(self, out: Path) -> None:
        self.port, self.gport = free_port(), free_port()
        argv = [sys.executable, "-m", "services", "up", "--port", str(self.port)]
        argv += ["--gateway-port", str(self.gport), "--out", str(out), "--oracle", "--no-auth"]
        argv += ["--scene", DEMO_SCENE, "--gateway-db", str(out / "gateway.sqlite3")]
        argv += ["--startup-timeout", "90", *up_flags()]
        self.proc = subprocess.Popen(  # dies with pytest, however pytest dies
            dying_with_this_process(argv),
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            start_new_session=True,
        )
        self.lines: list[str] = []
        self.live = threading.Event()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.rstrip())
            if "processes are live" in line:
                self.live.set()

    def tail(self, n: int = 80) -> str:
        return "\n".join(self.lines[-n:])

    def stop(self) -> int:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
        try:
            return self.proc.wait(timeout=40)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            return self.proc.wait(timeout=10)


def hostile_puts() -> list[tuple[str, bytes]]:
    """Every hostile variant of every type, on every robot key: wrong-type payloads included."""
    variants = [p for per_type in all_hostile(ROBOT).values() for p in per_type.values()]
    return [(keys.robot_key(ROBOT, t), p) for t in TOPICS for p in variants]


def hostile_messages() -> list[Any]:
    """Well-formed messages no honest peer sends: each must be refused or survived."""
    big = np.full(3, 1e300)
    return [
        JointCommand(robot=ROBOT, frame_id=1, q_target=np.array([9.0, -9.0, 9.0])),
        JointCommand(robot=ROBOT, frame_id=2, q_target=np.zeros(7)),
        Constraints(robot=ROBOT, frame_id=1, source_frame_id=1, found=True, error=big, raw=big),
        JointState(robot=ROBOT, frame_id=1, q=big, dq=big, ee_pose=big),
        TaskStatus(robot=ROBOT, frame_id=1, task_id="no-such-task", state="succeeded", step=999),
    ]


def join(up: Up) -> tuple[Any, list[LivelinessWatcher]]:
    """Wait for `up`, then a bus session beside it and a watcher per service, all live."""
    if not up.live.wait(120):
        pytest.fail(f"`up` did not come up\n{up.tail()}")
    session = open_session(
        BusSettings(mode="client", connect=(f"tcp/127.0.0.1:{up.port}",), multicast=False)
    )
    watchers = [LivelinessWatcher(session, s) for s in SERVICES]
    for w, inst in zip(watchers, SERVICES.values(), strict=True):
        assert w.wait_for(lambda live, i=inst: i in live, 20), f"{inst} not live\n{up.tail()}"
    return session, watchers


def test_garbage_on_every_key_leaves_the_stack_working(tmp_path: Path) -> None:
    up = Up(tmp_path)
    session = None
    watchers: list[LivelinessWatcher] = []
    try:
        session, watchers = join(up)
        time.sleep(0.5)

        t0 = time.monotonic()
        puts = hostile_puts()
        for key, payload in puts:
            session.put(key, payload)
        queryables = [
            keys.segment_key(SERVICES["segmenter"]),
            keys.oracle_key(ROBOT),
            *(keys.info_key(s, i) for s, i in SERVICES.items()),
        ]
        some = [p for per_type in all_hostile(ROBOT).values() for p in per_type.values()][:40]
        for key in queryables:
            for payload in some:
                for reply in session.get(key, payload=payload, timeout=2.0):
                    assert reply.ok is not None or reply.err is not None
            session.put(key, some[0])  # a put where only queries are answered
        for msg in hostile_messages():
            publish(session, msg)
        sent_s = time.monotonic() - t0
        time.sleep(2.0)  # let every consumer chew through its queue

        assert up.proc.poll() is None, f"`up` stopped\n{up.tail()}"
        for w, (service, inst) in zip(watchers, SERVICES.items(), strict=True):
            assert inst in w.instances, f"{service} died\n{up.tail()}"
        dead = [ln for ln in up.tail(400).splitlines() if "exited with status" in ln]
        assert not dead, "\n".join(dead)

        base = f"http://127.0.0.1:{up.gport}"
        deadline = time.monotonic() + 20
        while http("GET", f"{base}/v1/tasks?state=servoing")[1]:  # nothing left over
            assert time.monotonic() < deadline
            time.sleep(0.2)
        code, task = http("POST", f"{base}/v1/tasks", {"prompt": "grasp the yellow banana"})
        assert code == 202, task
        deadline = time.monotonic() + 90
        while task["state"] not in ("succeeded", "failed", "cancelled"):
            assert time.monotonic() < deadline, f"task did not end: {task}\n{up.tail()}"
            time.sleep(0.2)
            task = http("GET", f"{base}/v1/tasks/{task['id']}")[1]
        assert task["state"] == "succeeded", f"{task}\n{up.tail()}"
        print(f"fuzz: {len(puts)} puts, {len(queryables) * len(some)} queries in {sent_s:.1f} s")
    finally:
        for w in watchers:
            w.close()
        if session is not None:
            session.close()
        code = up.stop()
    assert code == 0, up.tail()
