"""End to end: router, segmenter(s), composer, servo, sim and gateway as separate processes over
a real Zenoh router on loopback (free ports, multicast off), driven through the REST API.

* the grasp with the shipped model (skipped, with the reason, while models/tabletop-tiny does
  not exist);
* the same grasp with the segmenter in ``--oracle`` debug mode (ground-truth masks requested
  from the sim over the bus), which checks that the whole chain grasps the right object;
* killing the segmenter that serves the task mid-task: the survivor takes the robot over
  within seconds and the task succeeds; killing the last one: the servo holds the arm and
  fails the task with a reason that names the missing service, it never hangs;
* a tiny random checkpoint: masks, constraints and status updates flow with the task's id, and
  cancelling holds the task's end.

Every wait is bounded.
"""

from __future__ import annotations

import io
import json
import os
import signal
import socket
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from services.bus import keys
from services.bus.messages import CameraFrame, Constraints, JointCommand, MaskFrame
from services.bus.runtime import FifoSubscriber, LivelinessWatcher
from services.bus.session import BusSettings, open_session
from services.launcher.demo import DEMO_SCENE
from services.launcher.supervisor import ProcessSpec, Supervisor, port_open
from services.segmenter.inference import default_model_dir

pytestmark = pytest.mark.timeout(120)

PY = sys.executable
SCENE = DEMO_SCENE  # the demo's: its start view shows a yellow banana
PROMPT = "grasp the yellow banana"
ROBOTS = 3  # robot i on seed:S+i: the in-process comparison runs on a few scenes
TERMINAL = ("succeeded", "failed", "cancelled")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


API_KEY = "e2e-test-key-0123456789abcdef"  # the gateway runs with auth on, as deployed


def http(method: str, url: str, body: Any = None) -> tuple[int, Any]:
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(url, data=data, method=method)
    req.add_header("Authorization", f"Bearer {API_KEY}")
    req.add_header("Content-Type", "application/json")
    try:
        with urllib.request.urlopen(req, timeout=5) as resp:
            return resp.status, json.loads(resp.read() or b"null")
    except urllib.error.HTTPError as exc:
        return exc.code, json.loads(exc.read() or b"null")


@dataclass
class Stack:
    sup: Supervisor
    log: io.StringIO
    base: str
    session: Any
    out: Path
    bus: list[str]

    def wait_task(self, tid: str, timeout: float) -> dict[str, Any]:
        deadline = time.monotonic() + timeout
        while True:
            code, task = http("GET", f"{self.base}/v1/tasks/{tid}")
            assert code == 200, task
            if task["state"] in TERMINAL:
                return task
            if time.monotonic() > deadline:
                pytest.fail(f"task {tid} did not end within {timeout} s: {task}\n{self.tail()}")
            time.sleep(0.1)

    def post(self, prompt: str = PROMPT, **kw: Any) -> str:
        kw.setdefault("robot", "robot-0")
        code, task = http("POST", f"{self.base}/v1/tasks", {"prompt": prompt, **kw})
        assert code == 202, task
        return str(task["id"])

    def tail(self, n: int = 60) -> str:
        return "\n".join(self.log.getvalue().splitlines()[-n:])


def start_stack(
    tmp: Path,
    segmenters: list[list[str]],
    names: list[str],
    timeout: float = 90.0,
    robots: int = 1,
    sim_args: Sequence[str] = (),
    servo_args: Sequence[str] = (),
) -> Stack:
    port, gport = free_port(), free_port()
    bus = ["--mode", "client", "--connect", f"tcp/127.0.0.1:{port}", "--no-multicast"]
    bus += ["--connect-wait", "15"]
    log = io.StringIO()
    sup = Supervisor(log, grace_s=5.0)
    router = [PY, "-m", "services", "router", "--listen", f"tcp/127.0.0.1:{port}"]
    sup.start(
        ProcessSpec(
            "router", [*router, "--no-multicast"], ready=lambda: port_open("127.0.0.1", port)
        )
    )  # noqa: E501
    sup.wait_ready(30)
    session = open_session(
        BusSettings(mode="client", connect=(f"tcp/127.0.0.1:{port}",), multicast=False)
    )
    watchers = {
        s: LivelinessWatcher(session, s)
        for s in ("segmenter", "composer", "servo", "sim", "gateway")
    }  # noqa: E501

    def live(service: str, inst: str) -> Any:
        return lambda: inst in watchers[service].instances

    for name, extra in zip(names, segmenters, strict=True):
        argv = [PY, "-m", "services.segmenter", "--instance", name, *extra, *bus]
        sup.start(ProcessSpec(name, argv, ready=live("segmenter", name)))
    sup.start(
        ProcessSpec(
            "composer",
            [PY, "-m", "services.composer", "--instance", "comp-0", *bus],
            ready=live("composer", "comp-0"),
        )
    )  # noqa: E501
    sup.start(
        ProcessSpec(
            "servo",
            [
                PY,
                "-m",
                "services.servo",
                "--instance",
                "servo-0",
                "--stale-fail",
                "8",
                *servo_args,
                *bus,
            ],  # fmt: skip
            ready=live("servo", "servo-0"),
        )
    )  # noqa: E501
    sim = [PY, "-m", "services.sim", "--instance", "sim-0", "--scene", SCENE, "--out", str(tmp)]
    sim += ["--robots", str(robots), *sim_args]
    sup.start(ProcessSpec("sim", [*sim, "--no-video", *bus], ready=live("sim", "sim-0")))
    (tmp / "api-keys").write_text(f"# test key\n{API_KEY}\n")
    gw = [
        PY,
        "-m",
        "services.gateway",
        "--instance",
        "gw-0",
        "--port",
        str(gport),
        *bus,
        "--api-keys-file",
        str(tmp / "api-keys"),
        "--db",
        str(tmp / "gateway.sqlite3"),
    ]
    sup.start(
        ProcessSpec(
            "gateway", gw, ready=lambda: port_open("127.0.0.1", gport) and live("gateway", "gw-0")()
        )
    )  # noqa: E501
    base = f"http://127.0.0.1:{gport}"
    try:
        sup.wait_ready(timeout)
        deadline = time.monotonic() + 20
        while True:  # the gateway sees the robot once a joint state arrived
            code, robots = http("GET", f"{base}/v1/robots")
            if code == 200 and any(r["connected"] for r in robots):
                break
            assert time.monotonic() < deadline, f"no robot connected: {robots}"
            time.sleep(0.2)
    except BaseException:
        print(log.getvalue())
        for w in watchers.values():
            w.close()
        session.close()
        sup.stop()
        raise
    stack = Stack(sup, log, base, session, tmp, bus)
    stack._watchers = watchers  # type: ignore[attr-defined]
    return stack


def stop_stack(stack: Stack) -> None:
    for w in stack._watchers.values():  # type: ignore[attr-defined]
        w.close()
    stack.session.close()
    codes = stack.sup.stop()
    killed = {k: v for k, v in codes.items() if v not in (0, -signal.SIGKILL)}
    assert not killed, f"unclean exits {killed}\n{stack.tail()}"


def report(stack: Stack, tid: str, robot: str = "robot-0") -> dict[str, Any]:
    path = stack.out / robot / tid / "report.json"
    deadline = time.monotonic() + 10
    while not path.is_file():
        assert time.monotonic() < deadline, f"no sim report at {path}\n{stack.tail()}"
        time.sleep(0.1)
    return json.loads(path.read_text())


def assert_grasped_the_banana(stack: Stack, tid: str) -> None:
    task = stack.wait_task(tid, 60)
    assert task["state"] == "succeeded", f"{task}\n{stack.tail()}"
    assert "banana" in task["reason"]
    rep = report(stack, tid)
    assert rep["success"] and rep["correct"] is True, rep
    assert rep["referent"].startswith("banana-") and rep["grasped"] == rep["referent"]
    assert task["correct"] is True and task["grasped"] == rep["grasped"]
    _, robots = http("GET", f"{stack.base}/v1/robots")
    assert robots[0]["joints"]["grasped"].startswith("banana-")
    assert len(task["history"]) >= 5


# ---------------------------------------------------------------------------- oracle + kill


@pytest.fixture(scope="module")
def oracle_stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    tmp = tmp_path_factory.mktemp("oracle")
    stack = start_stack(tmp, [["--oracle"], ["--oracle"]], ["seg-a", "seg-b"], robots=ROBOTS)
    yield stack
    stop_stack(stack)


def test_the_bus_runs_what_the_in_process_harness_runs_on_a_few_scenes(oracle_stack: Stack) -> None:
    """Algorithm 1 exists once: the same scene and prompt give the same grasp over the bus (five
    processes, wall clock) as in ``sim run`` (one process, simulated time)."""
    from services.sim.batch import grasp_case
    from services.sim.loop import LoopConfig, OracleSegmenter, run_grasp

    seed0 = int(SCENE.split(":")[1])
    for i in range(ROBOTS):
        case = grasp_case(seed0 + i)
        prompt = PROMPT if i == 0 else case.prompt()
        ref = run_grasp(case.scene, OracleSegmenter(), LoopConfig(), prompt=prompt)
        robot = f"robot-{i}"
        tid = oracle_stack.post(prompt, robot=robot, constraints=["p2p", "par"], grasp=True)
        task = oracle_stack.wait_task(tid, 90)
        rep = report(oracle_stack, tid, robot)
        assert (rep["grasped"], rep["correct"]) == (ref.verdict.grasped, ref.correct), rep
        assert task["state"] == ("succeeded" if ref.success else "failed"), task
        assert rep["steps"] == ref.steps, (rep["steps"], ref.steps, prompt, oracle_stack.tail())


def test_a_free_running_sim_is_servoed_on_every_new_frame_and_grasps_the_target(
    tmp_path: Path,
) -> None:
    """``sim --camera-rate 30`` (physics on the wall clock, cameras at their own rate) with the
    servo's ``--settle probing``: the probes wait for the arm, servoing takes the newest frame,
    and the grasp still ends on the banana, decided by the masks alone."""
    stack = start_stack(
        tmp_path, [["--oracle"]], ["seg-free"], sim_args=["--camera-rate", "30"],
        servo_args=["--settle", "probing"],
    )  # fmt: skip
    stamps: list[int] = []  # camera frames' stamps (the frames themselves are not kept)
    moves: list[int] = []  # joint commands that move the arm
    stop = threading.Event()
    cams = FifoSubscriber(stack.session, keys.camera_key("robot-0"), CameraFrame)
    cmds = FifoSubscriber(stack.session, keys.command_key("robot-0"), JointCommand)
    cams.run_in_thread(lambda f: stamps.append(f.stamp_ns), stop=stop)  # type: ignore[arg-type]
    cmds.run_in_thread(
        lambda c: (
            moves.append(c.frame_id)  # type: ignore[arg-type]
            if c.q_target.size and not c.hold and c.gripper == "none"
            else None
        ),
        stop=stop,
    )
    try:
        tid = stack.post(constraints=["p2p", "par"], grasp=True)
        task = stack.wait_task(tid, 90)
    finally:
        stop.set()
        cams.close()
        cmds.close()
        stop_stack(stack)
    assert task["state"] == "succeeded", f"{task}\n{stack.tail()}"
    rep = report(stack, tid)
    assert rep["correct"] is True, rep
    # the camera kept its own rate, whatever the servo did: frames ~1/30 s apart throughout
    assert len(moves) > 5 and len(stamps) > len(moves), (len(stamps), len(moves))
    gaps = np.diff(np.asarray(stamps, dtype=np.int64)) / 1e9
    assert float(np.median(gaps)) < 0.06, float(np.median(gaps))
    assert "free-running, cameras at 30 Hz" in stack.log.getvalue()


def test_oracle_pipeline_grasps_the_target_through_the_gateway(oracle_stack: Stack) -> None:
    _, services = http("GET", f"{oracle_stack.base}/v1/services")
    assert sorted(services["services"]["segmenter"]) == ["seg-a", "seg-b"]
    tid = oracle_stack.post(constraints=["p2p", "par"], grasp=True)
    assert_grasped_the_banana(oracle_stack, tid)


def test_killing_the_serving_segmenter_mid_task_moves_the_robot(oracle_stack: Stack) -> None:
    masks = FifoSubscriber(oracle_stack.session, keys.mask_key("robot-0"), MaskFrame)
    try:
        tid = oracle_stack.post(constraints=["p2p", "par"], grasp=True)
        first = masks.recv(timeout=20)
        assert first is not None and first.task_id == tid, oracle_stack.tail()
        victim = first.segmenter
        survivor = {"seg-a": "seg-b", "seg-b": "seg-a"}[victim]
        os.killpg(oracle_stack.sup.pid(victim), signal.SIGKILL)
        t_kill = time.monotonic()
        takeover = None
        while takeover is None and time.monotonic() - t_kill < 10:
            m = masks.recv(timeout=0.1)
            if m is not None and m.segmenter == survivor:
                takeover = time.monotonic() - t_kill
        assert takeover is not None, f"{survivor} did not take over\n{oracle_stack.tail()}"
        assert takeover < 5.0
        task = oracle_stack.wait_task(tid, 60)
    finally:
        masks.close()
    assert task["state"] == "succeeded", f"{task}\n{oracle_stack.tail()}"
    _, services = http("GET", f"{oracle_stack.base}/v1/services")
    assert services["services"]["segmenter"] == [survivor]


def test_killing_the_last_segmenter_fails_the_task_with_a_reason(oracle_stack: Stack) -> None:
    masks = FifoSubscriber(oracle_stack.session, keys.mask_key("robot-0"), MaskFrame)
    try:
        tid = oracle_stack.post(constraints=["p2p", "par"], grasp=True)
        first = masks.recv(timeout=20)
        assert first is not None, oracle_stack.tail()
        for _ in range(3):  # the task has moved the arm (probing): there is something to hold
            assert masks.recv(timeout=20) is not None, oracle_stack.tail()
        os.killpg(oracle_stack.sup.pid(first.segmenter), signal.SIGKILL)
        task = oracle_stack.wait_task(tid, 30)  # the servo's --stale-fail is 8 s here
    finally:
        masks.close()
    assert task["state"] == "failed", task
    # the servo watches the segmenters' liveliness: the last one's token vanished, so the task
    # fails after --vanished-fail (1 s), long before --stale-fail of silence
    assert "no live segmenter" in task["reason"] and "vanished" in task["reason"], task
    reasons = [e.get("reason", "") for e in task.get("events", [])]
    assert any("holding the arm still" in r for r in reasons), reasons


def test_a_segmenter_started_mid_task_adopts_it_and_takes_its_share(oracle_stack: Stack) -> None:
    """seg-e wins robot-0 from seg-c by hashing: it must learn the running task from seg-c
    (else nobody would segment robot-0 and the task would stall)."""
    from services.bus.messages import TaskSpec, TaskStatus
    from services.bus.runtime import publish, rendezvous_owner

    assert rendezvous_owner("robot-0", ["seg-c", "seg-e"]) == "seg-e"
    watcher = oracle_stack._watchers["segmenter"]  # type: ignore[attr-defined]

    def start(name: str) -> None:
        argv = [PY, "-m", "services.segmenter", "--instance", name, "--oracle", *oracle_stack.bus]
        oracle_stack.sup.start(ProcessSpec(name, argv, ready=lambda: name in watcher.instances))
        oracle_stack.sup.wait_ready(30, [name])

    start("seg-c")
    masks = FifoSubscriber(oracle_stack.session, keys.mask_key("robot-0"), MaskFrame)
    statuses = FifoSubscriber(oracle_stack.session, keys.status_key("robot-0"), TaskStatus)
    # straight on the bus, with options that keep it servoing (a tolerance it cannot reach)
    spec = TaskSpec(
        robot="robot-0", frame_id=0, task_id="adopt-1", prompt=PROMPT, grasp=False,
        options={"tolerance": 1e-9, "stall_steps": 100000, "max_steps": 100000},
    )  # fmt: skip
    try:
        publish(oracle_stack.session, spec)
        first = masks.recv(timeout=20)
        assert first is not None and first.segmenter == "seg-c", oracle_stack.tail()
        start("seg-e")
        deadline = time.monotonic() + 10
        seen = None
        while time.monotonic() < deadline and seen is None:
            m = masks.recv(timeout=0.1)
            if m is not None and m.segmenter == "seg-e" and m.task_id == "adopt-1":
                seen = m
        assert seen is not None, oracle_stack.tail()
        assert "adopted 1 running task" in oracle_stack.log.getvalue()
        publish(oracle_stack.session, spec.replace(action="cancel"))
        deadline = time.monotonic() + 10
        end = None
        while time.monotonic() < deadline and end is None:
            st = statuses.recv(timeout=0.1)
            if st is not None and st.task_id == "adopt-1" and st.terminal:
                end = st
        assert end is not None and end.state == "cancelled", oracle_stack.tail()
    finally:
        masks.close()
        statuses.close()


# ---------------------------------------------------------------------------- the model


def test_shipped_model_pipeline_grasps_the_target(tmp_path: Path) -> None:
    model = default_model_dir()
    if not (model / "config.json").is_file():
        pytest.skip(f"the shipped model {model} does not exist yet (train it first)")
    stack = start_stack(tmp_path, [["--checkpoint", str(model)]], ["seg-model"], timeout=110)
    try:
        tid = stack.post(constraints=["p2p", "par"], grasp=True)
        assert_grasped_the_banana(stack, tid)
    finally:
        stop_stack(stack)


def test_tiny_checkpoint_plumbing_masks_constraints_status_cancel(tmp_path: Path) -> None:
    import torch

    from services.segmenter.checkpoint import save_checkpoint
    from services.segmenter.model.registry import build_model

    torch.manual_seed(0)
    # with a presence head whose threshold (0) lets every map through: its judgement travels
    model = build_model(
        "clipunetr", "tabletop-micro", input_size=64, presence=8, presence_threshold=0.0
    )
    ckpt = save_checkpoint(model, tmp_path / "m")
    stack = start_stack(tmp_path, [["--checkpoint", str(ckpt)]], ["seg-tiny"], timeout=110)
    masks = FifoSubscriber(stack.session, keys.mask_key("robot-0"), MaskFrame)
    cons = FifoSubscriber(stack.session, keys.constraints_key("robot-0"), Constraints)
    try:
        tid = stack.post("the red marker", constraints=["p2p"], grasp=False)
        got_m: list[MaskFrame] = []
        got_c: list[Constraints] = []
        deadline = time.monotonic() + 40
        while (len(got_m) < 3 or len(got_c) < 3) and time.monotonic() < deadline:
            if (m := masks.recv(timeout=0.1)) is not None:
                got_m.append(m)
            while (c := cons.try_recv()) is not None:
                got_c.append(c)
        assert len(got_m) >= 3 and len(got_c) >= 3, stack.tail()
        assert {m.task_id for m in got_m} == {tid} and {c.task_id for c in got_c} == {tid}
        assert got_m[0].prompt == "the red marker" and got_m[0].segmenter == "seg-tiny"
        assert got_m[0].prob.shape == (224, 224)
        assert all(m.presence is not None and 0.0 <= m.presence <= 1.0 for m in got_m)
        assert {m.presence_threshold for m in got_m} == {0.0}
        assert all(c.found or c.reason.startswith("target lost") for c in got_c)
        code, task = http("GET", f"{stack.base}/v1/tasks/{tid}")
        assert code == 200 and task["state"] != "queued"
        if task["state"] not in TERMINAL:
            code, _ = http("DELETE", f"{stack.base}/v1/tasks/{tid}")
            assert code in (200, 202)
        task = stack.wait_task(tid, 20)
        assert task["state"] in ("cancelled", "failed", "succeeded") and task["reason"]
    finally:
        masks.close()
        cons.close()
        stop_stack(stack)
