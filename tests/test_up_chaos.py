"""`promptservo up` under fire, on loopback: one stack (`--oracle --segmenters 2 --robots 2`,
the default closed bus) for the whole module.

* an unauthenticated client cannot join the bus; a known identity's forged commands, tasks,
  status and liveliness tokens are dropped, and the stack keeps working;
* chaos: each service is killed with SIGKILL mid-task in turn: `up` restarts it, the arm holds,
  and the task resumes or fails with a reason within 15 s; killing the segmenter of a robot
  (of two) moves its masks to the other and the task succeeds;
* gateway restart: tasks finished before, and running when the gateway dies, all keep their
  true outcome (the sim's own judgement of each grasp): none lost.

Figures (printed with -s, reported in docs/reliability.md): hold latency after the last
constraints, mask failover time, time to each task's end. Bounds asserted here are generous (a
loaded 2-core CI machine); the targets are in the docs.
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
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import zenoh

from services.bus import keys
from services.bus.messages import (
    JointCommand,
    MaskFrame,
    TaskSpec,
    TaskStatus,
    decode,
    encode,
)
from services.launcher.deathsig import dying_with_this_process
from services.launcher.demo import DEMO_SCENE

pytestmark = [pytest.mark.slow, pytest.mark.timeout(420)]

TERMINAL = ("succeeded", "failed", "cancelled")
CHILDREN = ("router", "segmenter-0", "segmenter-1", "composer", "servo", "sim", "gateway")


PROMPTS = {"robot-0": "the banana", "robot-1": "the lemon"}
"""What each robot's start view shows: the demo scene seed:19 (a banana) and seed:20 (a lemon)."""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Trace:
    """What a monitor saw on robot-0's bus keys, with arrival times (monotonic)."""

    constraints: list[float] = field(default_factory=list)
    masks: list[tuple[float, str]] = field(default_factory=list)
    commands: list[tuple[float, bool]] = field(default_factory=list)
    """(arrival, is an arm hold)"""
    statuses: list[TaskStatus] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)


@dataclass
class Up:
    proc: subprocess.Popen[str]
    out: Path
    base: str
    key: str
    lines: list[str]
    monitor: zenoh.Session | None = None
    trace: Trace = field(default_factory=Trace)

    def http(self, method: str, path: str, **kw: Any) -> httpx.Response:
        headers = {"Authorization": f"Bearer {self.key}"}
        return httpx.request(method, self.base + path, headers=headers, timeout=10, **kw)

    def status_file(self) -> dict[str, dict[str, Any]]:
        doc = json.loads((self.out / "supervisor.json").read_text())
        return {p["name"]: p for p in doc["processes"]}

    def pid(self, name: str) -> int:
        return int(self.status_file()[name]["pid"])

    def wait_all_live(self, timeout: float = 90) -> None:
        def ok() -> bool:
            try:
                states = self.status_file()
                up = self.http("GET", "/healthz").json()
            except (OSError, ValueError, httpx.HTTPError):
                return False
            live = all(states[n]["state"] == "live" for n in CHILDREN)
            if not (live and up.get("ready") is True and up.get("status") == "ok"):
                return False
            robots = self.http("GET", "/v1/robots").json()
            return sorted(r["id"] for r in robots if r["connected"]) == ["robot-0", "robot-1"]

        assert until(ok, timeout), f"the stack did not come back:\n{self.tail()}"

    def post(self, robot: str, prompt: str | None = None) -> str:
        """Start a task (by default for what the robot's start view shows: robot-0 is on the
        demo scene, robot-1 on the next); while the sim closes another robot's recording
        (seconds on a loaded machine) its robots can look disconnected: try again for a while."""
        prompt = prompt or PROMPTS[robot]
        deadline = time.monotonic() + 30
        while True:
            r = self.http("POST", "/v1/tasks", json={"robot": robot, "prompt": prompt})
            # a robot that looks disconnected, or a 503 (Retry-After) while a restarted
            # service's liveliness token reaches the gateway: a client tries again
            again = "robot_" in r.text or r.status_code == 503
            if r.status_code == 202 or time.monotonic() > deadline or not again:
                break
            time.sleep(0.2)
        assert r.status_code == 202, r.text
        return str(r.json()["id"])

    def task(self, tid: str) -> dict[str, Any]:
        r = self.http("GET", f"/v1/tasks/{tid}")
        assert r.status_code == 200, r.text
        return dict(r.json())

    def wait_state(self, tid: str, states: tuple[str, ...], timeout: float) -> dict[str, Any]:
        got: dict[str, Any] = {}

        def reached() -> bool:
            nonlocal got
            try:
                got = self.task(tid)
            except (httpx.HTTPError, AssertionError):
                return False
            return got["state"] in states

        assert until(reached, timeout, every=0.05), f"{tid} not in {states}: {got}\n{self.tail()}"
        return got

    def tail(self, n: int = 60) -> str:
        return "\n".join(self.lines[-n:])


def until(pred: Callable[[], bool], timeout: float, every: float = 0.1) -> bool:
    deadline = time.monotonic() + timeout
    while True:
        if pred():
            return True
        if time.monotonic() > deadline:
            return False
        time.sleep(every)


def _monitor(stack: Up) -> zenoh.Session:
    session = zenoh.open(zenoh.Config.from_file(str(stack.out / "bus" / "client-monitor.json5")))
    t = stack.trace

    def on_constraints(sample: zenoh.Sample) -> None:
        with t.lock:
            t.constraints.append(time.monotonic())

    def on_mask(sample: zenoh.Sample) -> None:
        m = decode(sample.payload.to_bytes(), MaskFrame)
        with t.lock:
            t.masks.append((time.monotonic(), m.segmenter))

    def on_command(sample: zenoh.Sample) -> None:
        c = decode(sample.payload.to_bytes(), JointCommand)
        with t.lock:  # a hold of the arm (gripper steps are sent as holds too: not those)
            t.commands.append((time.monotonic(), bool(c.hold) and c.gripper == "none"))

    def on_status(sample: zenoh.Sample) -> None:
        s = decode(sample.payload.to_bytes(), TaskStatus)
        with t.lock:
            t.statuses.append(s)

    stack._subs = [  # type: ignore[attr-defined]
        session.declare_subscriber(keys.constraints_key("robot-0"), on_constraints),
        session.declare_subscriber(keys.mask_key("robot-0"), on_mask),
        session.declare_subscriber(keys.command_key("robot-0"), on_command),
        session.declare_subscriber(keys.all_robots_key("status"), on_status),
    ]
    return session


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Up]:
    out = tmp_path_factory.mktemp("up")
    port, gport = _free_port(), _free_port()
    cmd = [sys.executable, "-m", "services", "up", "--oracle", "--segmenters", "2",
           "--robots", "2", "--port", str(port), "--gateway-port", str(gport),
           "--out", str(out), "--startup-timeout", "120", "--rate-limit", "0",
           "--scene", DEMO_SCENE]  # fmt: skip
    proc = subprocess.Popen(  # dies with pytest, however pytest dies
        dying_with_this_process(cmd),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    lines: list[str] = []

    def pump() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.append(line.rstrip())

    threading.Thread(target=pump, daemon=True).start()
    try:
        assert until(lambda: any("processes are live" in ln for ln in lines), 150), "\n".join(
            lines[-60:]
        )
        key = (out / "gateway-api-key").read_text().strip().splitlines()[-1]
        up = Up(proc, out, f"http://127.0.0.1:{gport}", key, lines)
        up.wait_all_live()
        up.monitor = _monitor(up)
        yield up
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(40)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
        if "up" in locals() and up.monitor is not None:
            up.monitor.close()


def test_the_bus_is_closed_to_strangers_and_forgeries(stack: Up) -> None:
    assert any("the bus is closed" in ln for ln in stack.lines)
    ep = next(ln for ln in stack.lines if "connect=tcp/" in ln).split("connect=")[1].split()[0]
    # 1. no credentials: the router refuses the session itself
    anon = zenoh.Config()
    anon.insert_json5("mode", '"client"')
    anon.insert_json5("connect/endpoints", json.dumps([ep]))
    anon.insert_json5("scouting/multicast/enabled", "false")
    with pytest.raises(zenoh.ZError):
        zenoh.open(anon)
    # 2. a known identity (the composer's password) forging what is not its own
    rogue = zenoh.open(zenoh.Config.from_file(str(stack.out / "bus" / "client-composer.json5")))
    try:
        tid = stack.post("robot-1")
        stack.wait_state(tid, ("probing", "servoing", "grasping", *TERMINAL), 30)
        forged_task = TaskSpec(robot="robot-1", frame_id=1, task_id="f" * 32, prompt="forged")
        forged_status = TaskStatus(robot="robot-1", frame_id=1, task_id=tid, state="succeeded",
                                   step=999, reason="forged")  # fmt: skip
        forged_cmd = JointCommand(robot="robot-1", frame_id=1, q_target=np.array([2.0, 2.0, 2.0]))
        tokens = [
            rogue.liveliness().declare_token(keys.alive_key("servo", "forged")),
            rogue.liveliness().declare_token(keys.alive_key("segmenter", "forged")),
        ]
        for _ in range(10):
            rogue.put(keys.task_key("robot-1"), encode(forged_task))
            rogue.put(keys.status_key("robot-1"), encode(forged_status))
            rogue.put(keys.command_key("robot-1"), encode(forged_cmd))
            time.sleep(0.05)
        done = stack.wait_state(tid, TERMINAL, 60)
        assert done["step"] != 999 and "forged" not in done["reason"], done
        services = stack.http("GET", "/v1/services").json()["services"]
        assert all("forged" not in v for v in services.values()), services
        with stack.trace.lock:
            assert all(s.task_id != forged_task.task_id for s in stack.trace.statuses)
            assert all(s.step != 999 for s in stack.trace.statuses)
        for t in tokens:
            t.undeclare()
    finally:
        rogue.close()
    assert stack.proc.poll() is None
    assert all(p["restarts"] == 0 for p in stack.status_file().values())


def _hold_latency(stack: Up, killed_at: float) -> float | None:
    """Seconds from the last constraints before the first hold command after the kill to that
    hold (None: no hold came)."""
    with stack.trace.lock:
        hold = min((t for t, h in stack.trace.commands if h and t > killed_at), default=None)
        if hold is None:
            return None
        last = max((t for t in stack.trace.constraints if t <= hold), default=None)
    return None if last is None else hold - last


@pytest.mark.parametrize("victim", ["segmenter", "composer", "sim", "servo"])
def test_killing_a_service_mid_task_keeps_the_stack_up(stack: Up, victim: str) -> None:
    stack.wait_all_live()
    before = stack.status_file()
    tid = stack.post("robot-0")
    stack.wait_state(tid, ("servoing",), 30)
    time.sleep(0.05)  # into servoing: the servo converges within about 0.5 s on a quiet machine
    name = victim
    if victim == "segmenter":  # the one segmenting robot-0 now
        with stack.trace.lock:
            name = stack.trace.masks[-1][1]
    killed_at = time.monotonic()
    os.kill(stack.pid(name), signal.SIGKILL)
    task = stack.wait_state(tid, TERMINAL, 20)
    ended_in = time.monotonic() - killed_at
    hold = _hold_latency(stack, killed_at)
    with stack.trace.lock:
        masks_after = [t - killed_at for t, seg in stack.trace.masks if t > killed_at]
    failover = masks_after[0] if masks_after else None
    print(f"\nkill {name}: task {task['state']} in {ended_in:.2f} s ({task['reason']}); "
          f"hold {hold if hold is None else round(hold * 1000)} ms after the last constraints; "
          f"first mask {failover if failover is None else round(failover, 2)} s after")  # fmt: skip
    assert task["reason"], task
    assert ended_in <= 15.0, task
    with stack.trace.lock:
        gaps = np.diff([t for t in stack.trace.constraints if killed_at - 3 < t <= killed_at])
        holds = sum(1 for t, h in stack.trace.commands if h and killed_at - 3 < t <= killed_at)
    if gaps.size:
        p50, p90 = np.median(gaps) * 1000, np.percentile(gaps, 90) * 1000
        print(f"before the kill (3 s): constraints every {p50:.0f} ms (p90 {p90:.0f} ms), "
              f"{holds} watchdog hold(s)")  # fmt: skip
    if victim == "segmenter":
        assert task["state"] == "succeeded", task  # the other segmenter took robot-0 over
        assert failover is not None and failover <= 6.0
    elif victim == "servo":
        # the gateway saw the token gone for 1 s, or the restarted servo (faster than that)
        # ended the task it had lost: either way a failure with its reason
        why = task["reason"]
        assert task["state"] == "failed", task
        assert "no live servo" in why or "servo restarted" in why, task
    else:
        # the victim's token gone for 1 s fails the task with that reason; on a quiet machine
        # `up` restarts the victim within that second and the task resumes and succeeds
        assert task["state"] in ("failed", "succeeded"), task
        if task["state"] == "failed":
            assert f"no live {victim}" in task["reason"], task
        else:
            assert task["grasped"] and task["grasped"] == task["referent"], task
    if victim in ("composer", "sim"):  # constraints stop for good: the watchdog must hold
        assert hold is not None and hold <= 1.0, hold
    elif victim == "segmenter":  # masks resume; a hold only if the gap outlasted the threshold
        assert hold is None or hold <= 1.0, hold
    # (a dead servo sends nothing; the arm stays where its last command left it)
    stack.wait_all_live()
    after = stack.status_file()
    assert after[name]["restarts"] == before[name]["restarts"] + 1
    assert after[name]["last_exit_code"] == -signal.SIGKILL
    assert stack.proc.poll() is None
    listed = stack.http("GET", "/v1/services").json()["supervisor"]["processes"]
    assert {p["name"]: p["restarts"] for p in listed}[name] == after[name]["restarts"]


def _sim_verdict(stack: Up, robot: str, tid: str) -> bool | None:
    path = stack.out / robot / tid / "report.json"
    if not path.is_file():
        return None
    return bool(json.loads(path.read_text())["success"])


def test_a_gateway_restart_loses_no_task_and_keeps_true_outcomes(stack: Up) -> None:
    stack.wait_all_live()
    finished = stack.post("robot-0")
    stack.wait_state(finished, TERMINAL, 60)
    running = [stack.post("robot-0"), stack.post("robot-1")]
    for tid in running:
        stack.wait_state(tid, ("probing", "servoing", "grasping", *TERMINAL), 30)
    killed_at = time.monotonic()
    os.kill(stack.pid("gateway"), signal.SIGKILL)
    stack.wait_all_live()
    back = time.monotonic() - killed_at
    ends = {tid: stack.wait_state(tid, TERMINAL, 30) for tid in [finished, *running]}
    settled = time.monotonic() - killed_at
    listed = {t["id"] for t in stack.http("GET", "/v1/tasks", params={"limit": 100}).json()}
    assert {finished, *running} <= listed  # none lost
    for tid, task in ends.items():
        robot = task["robot"]
        assert until(lambda: _sim_verdict(stack, robot, tid) is not None, 20), tid  # noqa: B023
        verdict = _sim_verdict(stack, robot, tid)
        want = "succeeded" if verdict else "failed"
        assert task["state"] == want, (task, verdict)
    print(f"\ngateway back after {back:.2f} s; every task settled {settled:.2f} s after the kill: "
          + ", ".join(f"{t['state']} ({t['reason'][:60]})" for t in ends.values()))  # fmt: skip
    assert stack.proc.poll() is None


def test_a_task_that_ends_before_the_sim_starts_it_does_not_wedge_the_robot(stack: Up) -> None:
    """D3: start A, cancel it at step 3 (the sim then closes A's recording); start B and cancel
    it right after the servo acknowledges it, so B can end before the sim begins it; start C:
    C must run to its end."""
    stack.wait_all_live()
    a = stack.post("robot-1")
    until(lambda: stack.task(a)["step"] >= 3 or stack.task(a)["state"] in TERMINAL, 30, 0.02)
    assert stack.http("DELETE", f"/v1/tasks/{a}").status_code in (200, 202)
    stack.wait_state(a, TERMINAL, 20)
    b = stack.post("robot-1")

    def acknowledged() -> bool:
        return any("waiting for" in e["reason"] for e in stack.task(b)["events"])

    assert until(acknowledged, 20, 0.01)
    time.sleep(0.02)
    assert stack.http("DELETE", f"/v1/tasks/{b}").status_code in (200, 202)
    stack.wait_state(b, TERMINAL, 20)
    c = stack.post("robot-1")
    done = stack.wait_state(c, TERMINAL, 60)
    assert done["state"] == "succeeded", done


def test_a_router_restart_with_a_segmenter_dying_meanwhile_leaves_every_robot_served(
    stack: Up,
) -> None:
    """The router and one of two segmenters die together, so no router is left to tell the
    other segmenter that the dead one's liveliness token went away. After `up` has restarted
    both, each robot must be segmented by a live segmenter again: tasks on both succeed."""
    stack.wait_all_live()
    victims = ("router", "segmenter-1")
    before = {n: stack.status_file()[n]["restarts"] for n in victims}
    for name in victims:
        os.kill(stack.pid(name), signal.SIGKILL)
    # Until `up` has seen the deaths, the old view (all live, gateway ready) still holds:
    # wait for both restarts first, then for the stack to be whole again.
    restarted = until(
        lambda: all(stack.status_file()[n]["restarts"] > before[n] for n in victims), 60
    )
    assert restarted, f"up did not restart {victims}:\n{stack.tail()}"
    stack.wait_all_live(120)
    tids = [stack.post(robot) for robot in ("robot-0", "robot-1")]
    for tid in tids:
        task = stack.wait_state(tid, TERMINAL, 90)
        assert task["state"] == "succeeded", task
    assert stack.proc.poll() is None
