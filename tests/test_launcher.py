"""The service shells' pure parts, their commands, and `promptservo up` as a whole."""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from services.bus.messages import (
    ContractError,
    MaskFrame,
    ServiceInfo,
    TaskSpec,
    TaskStatus,
    decode,
    encode,
)
from services.bus.runtime import rendezvous_owner
from services.cli import build_parser
from services.composer.constraints import Heuristics
from services.composer.tracking import ComposerCore
from services.composer.wire import to_message
from services.launcher.deathsig import dying_with_this_process
from services.launcher.up import build_specs
from services.segmenter.service import ActiveTasks, owned_robots
from services.sim.oracle import FrameCache, oracle_key
from services.sim.service import robot_ids, scene_spec

pytestmark = pytest.mark.timeout(90)


def spec(robot: str, tid: str, action: str = "start", **kw: object) -> TaskSpec:
    return TaskSpec(robot=robot, frame_id=0, task_id=tid, prompt="the red apple", action=action,
                    **kw)  # type: ignore[arg-type]  # fmt: skip


def test_active_tasks_follow_specs_and_terminal_statuses() -> None:
    table = ActiveTasks()
    table.on_task(spec("r1", "a"))
    table.on_task(spec("r1", "a"))  # the gateway re-sends: idempotent
    table.on_task(spec("r1", "b"))  # a second task waits behind the first
    table.on_task(spec("r2", "c"))
    assert table.robots == ["r1", "r2"] and table.get("r1").task_id == "a"  # type: ignore[union-attr]
    table.on_status(TaskStatus(robot="r1", frame_id=1, task_id="b", state="failed"))  # refused
    table.on_status(TaskStatus(robot="r1", frame_id=1, task_id="a", state="servoing"))
    assert table.get("r1").task_id == "a"  # type: ignore[union-attr]
    table.on_status(TaskStatus(robot="r1", frame_id=2, task_id="a", state="failed"))
    table.on_task(spec("r2", "c", action="cancel"))
    assert table.robots == []  # b ended while waiting: it does not start after a
    table.on_task(spec("r2", "c"))  # a late duplicate of an ended task does not revive it
    assert table.robots == []


def test_a_task_started_before_the_last_ones_end_is_read_still_gets_segmented() -> None:
    """The gateway starts the next task as soon as the last one ends; the segmenter may read
    the new start (task key) before the old end (status key). The robot must not be dropped."""
    table = ActiveTasks()
    table.on_task(spec("r1", "a"))
    table.on_task(spec("r1", "b"))
    table.on_task(spec("r1", "b"))  # re-sent while waiting: still one entry
    table.on_task(spec("r1", "c"))
    table.on_status(TaskStatus(robot="r1", frame_id=3, task_id="a", state="succeeded"))
    assert table.get("r1").task_id == "b"  # type: ignore[union-attr]
    assert table.snapshot() == {"r1": ("b", "the red apple")}
    table.on_task(spec("r1", "b", action="cancel"))
    assert table.get("r1").task_id == "c"  # type: ignore[union-attr]
    table.on_status(TaskStatus(robot="r1", frame_id=4, task_id="c", state="failed"))
    assert table.robots == []


def test_a_segmenter_that_missed_a_tasks_end_follows_the_servo_to_the_next_task() -> None:
    """The compose-test's router-restart failure: a segmenter cut off from the network while
    task a ended kept segmenting a (masks the servo drops), and the next task got none."""
    table = ActiveTasks()
    table.on_task(spec("r1", "a"))
    table.on_task(spec("r1", "b"))  # a's terminal status never arrived here
    table.on_status(TaskStatus(robot="r1", frame_id=5, task_id="b", state="queued"))
    assert table.get("r1").task_id == "b"  # type: ignore[union-attr]
    table.on_task(spec("r1", "a"))  # a late re-send of a does not bring it back
    table.on_status(TaskStatus(robot="r1", frame_id=6, task_id="b", state="servoing"))
    assert table.get("r1").task_id == "b"  # type: ignore[union-attr]
    # a live status of a task never seen here: the old one is over, nothing to segment
    table.on_status(TaskStatus(robot="r1", frame_id=7, task_id="zz", state="probing"))
    assert table.get("r1") is None


def test_robots_are_split_among_live_segmenters_and_move_when_one_dies() -> None:
    robots = [f"robot-{i}" for i in range(24)]
    live = frozenset({"seg-a", "seg-b", "seg-c"})
    shares = {me: owned_robots(robots, live, me) for me in live}
    assert sorted(r for s in shares.values() for r in s) == sorted(robots)  # each robot once
    assert all(shares.values())
    after = {me: owned_robots(robots, live - {"seg-b"}, me) for me in ("seg-a", "seg-c")}
    for r in robots:
        owner = rendezvous_owner(r, live - {"seg-b"})
        assert r in after[owner]  # type: ignore[index]
        if r not in shares["seg-b"]:
            assert r in shares[owner]  # type: ignore[index]  # only seg-b's robots moved
    assert owned_robots(robots, frozenset(), "solo") == robots  # alone: serve them all


def _mask(prob: np.ndarray, tid: str = "t1") -> MaskFrame:
    return MaskFrame(robot="r1", frame_id=1, source_frame_id=7, source_stamp_ns=5, prob=prob,
                     prompt="x", segmenter="s1", latency_ms=1.0, task_id=tid)  # fmt: skip


def test_composer_drops_line_constraints_for_round_targets_and_reports_lost() -> None:
    state = ComposerCore(Heuristics())
    state.on_task(TaskSpec(robot="r1", frame_id=0, task_id="t1", prompt="x",
                           constraints=("p2p", "par")))  # fmt: skip
    yy, xx = np.mgrid[:224, :224]
    disc = (((xx - 100) ** 2 + (yy - 90) ** 2) < 30**2).astype(np.uint8) * 255
    comp = state.compose(_mask(disc))
    assert comp.found and comp.constraints == ("p2p",)
    msg = to_message(_mask(disc), comp, 3)
    assert msg.found and msg.labels == ("p2p.x", "p2p.y") and msg.source_frame_id == 7
    assert msg.task_id == "t1" and msg.error.shape == (2,)
    lost = to_message(_mask(np.zeros_like(disc)), state.compose(_mask(np.zeros_like(disc))), 4)
    assert not lost.found and lost.reason.startswith("target lost") and lost.error.size == 0
    bar = ((abs(xx - 120) < 8) & (abs(yy - 100) < 50)).astype(np.uint8) * 255
    state.on_task(TaskSpec(robot="r1", frame_id=0, task_id="t2", prompt="x",
                           constraints=("p2p", "par")))  # fmt: skip
    assert state.compose(_mask(bar, "t2")).constraints == ("p2p", "par")


def test_frame_cache_keeps_the_newest() -> None:
    cache: FrameCache[int] = FrameCache(3)
    for i in range(5):
        cache.put(i, i * 10)
    assert cache.ids() == [2, 3, 4] and cache.get(4) == 40 and cache.get(1) is None
    assert oracle_key("robot-0") == "promptservo/oracle/robot-0"
    with pytest.raises(ValueError):
        oracle_key("a/b")


def test_sim_robot_ids_and_scenes() -> None:
    assert robot_ids(3) == ["robot-0", "robot-1", "robot-2"]
    assert scene_spec("seed:4", 2) == "seed:6" and scene_spec("s.json", 2) == "s.json"


def test_commands_are_registered() -> None:
    parser = build_parser()
    for argv in (
        ["segmenter", "--oracle"],
        ["composer"],
        ["servo", "--stale-fail", "5"],
        ["sim", "serve", "--robots", "2"],
        ["up", "--robots", "2", "--port", "7500"],
    ):
        args = parser.parse_args(argv)
        assert callable(args.func)


def test_up_builds_one_process_per_service_with_explicit_instances() -> None:
    args = build_parser().parse_args(["up", "--segmenters", "2", "--oracle", "--port", "7600"])
    specs = build_specs(args, live=lambda s, i: True, python="py")
    names = [s.name for s in specs]
    assert names == ["router", "segmenter-0", "segmenter-1", "composer", "servo", "sim", "gateway"]
    for s in specs[1:]:
        assert (
            "--connect" in s.argv and "tcp/127.0.0.1:7600" in s.argv and "--no-multicast" in s.argv
        )
    assert "--oracle" in specs[1].argv
    assert all(s.ready is not None for s in specs)
    by = {s.name: s.argv for s in specs}
    assert "--settle" not in by["servo"]  # lockstep by default: the first frame after counts
    args = build_parser().parse_args(["up", "--camera-rate", "30", "--port", "7600"])
    by = {s.name: s.argv for s in build_specs(args, live=lambda s, i: True, python="py")}
    i = by["sim"].index("--camera-rate")
    assert by["sim"][i + 1] == "30.0"
    j = by["servo"].index("--settle")
    assert by["servo"][j + 1] == "probing"  # free-running: probes settle, servoing streams


def _up(tmp: Path, *extra: str) -> subprocess.Popen[str]:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cmd = [sys.executable, "-m", "services", "up", "--port", str(port), "--out", str(tmp)]
    return subprocess.Popen(  # dies with pytest, however pytest dies
        dying_with_this_process([*cmd, "--no-gateway", "--startup-timeout", "60", *extra]),
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True,
    )  # fmt: skip


def test_up_starts_everything_and_stops_it_all_on_sigterm(tmp_path: Path) -> None:
    proc = _up(tmp_path, "--oracle")
    lines: list[str] = []
    assert proc.stdout is not None
    deadline = time.monotonic() + 75
    for line in proc.stdout:
        lines.append(line.rstrip())
        if "processes are live" in line or time.monotonic() > deadline:
            break
    assert any("all 5 processes are live" in ln for ln in lines), "\n".join(lines[-40:])
    assert any(ln.startswith("[sim] ") for ln in lines)
    assert any(ln.startswith("[segmenter] ") for ln in lines)
    os.killpg(proc.pid, signal.SIGTERM)
    out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 0, out
    assert "stopped: router=0, segmenter=0, composer=0, servo=0, sim=0" in out


def test_up_names_the_service_that_does_not_come_up(tmp_path: Path) -> None:
    proc = _up(tmp_path, "--checkpoint", str(tmp_path / "no-such-model"))
    out, _ = proc.communicate(timeout=80)
    assert proc.returncode == 1, out
    assert "segmenter exited with status" in out and "no model at" in out


@pytest.mark.parametrize("argv", [["up", "--robots", "0"]])
def test_up_rejects_bad_counts(argv: list[str]) -> None:
    from services.launcher.up import run_up

    args = build_parser().parse_args(argv)
    assert isinstance(args, argparse.Namespace)
    assert run_up(args) == 2


def test_a_newcomer_adopts_the_running_tasks_of_its_peers() -> None:
    peer = ActiveTasks()
    peer.on_task(spec("r1", "a"))
    peer.on_task(spec("r2", "b"))
    mine = ActiveTasks()
    mine.on_task(spec("r2", "z"))  # already seen here: kept
    mine.on_status(TaskStatus(robot="r1", frame_id=0, task_id="a", state="failed"))
    assert mine.adopt(peer.snapshot()) == 0  # r1's task ended meanwhile, r2 is known
    fresh = ActiveTasks()
    assert fresh.adopt(peer.snapshot()) == 2 and fresh.get("r1").prompt == "the red apple"  # type: ignore[union-attr]
    # the snapshot travels as ServiceInfo.active_tasks, typed and validated on the wire
    info = ServiceInfo(service="segmenter", instance="seg-1", active_tasks=peer.snapshot())
    back = decode(encode(info), ServiceInfo)
    assert ActiveTasks().adopt(back.active_tasks) == 2
    with pytest.raises(ContractError):
        ServiceInfo(service="segmenter", instance="seg-1", active_tasks={"r3": "junk"})


def test_up_closes_the_bus_per_identity_unless_told_not_to(tmp_path: Path) -> None:
    from services.launcher.buslock import write_bus_files

    args = build_parser().parse_args(
        ["up", "--oracle", "--port", "7601", "--out", str(tmp_path), "--rate-limit", "5/s"]
    )
    files = write_bus_files(tmp_path, "tcp/127.0.0.1:7601", "tcp/127.0.0.1:7601")
    specs = {s.name: s for s in build_specs(args, live=lambda s, i: True, python="py",
                                            bus_files=files)}  # fmt: skip
    names = ("segmenter", "servo", "composer", "sim", "gateway")
    for name, identity in [("router", None), *((n, n) for n in names)]:
        argv = list(specs[name].argv)
        cfg = argv[argv.index("--zenoh-config") + 1]
        want = files.router if identity is None else files.client(identity)
        assert cfg == str(want), name
    gw = list(specs["gateway"].argv)
    assert gw[gw.index("--db") + 1] == str(tmp_path / "gateway.sqlite3")  # under --out
    assert gw[gw.index("--rate-limit") + 1] == "5/s"
    assert specs["gateway"].env["PROMPTSERVO_SUPERVISOR_STATUS"].endswith("supervisor.json")
    open_args = build_parser().parse_args(["up", "--insecure-bus", "--out", str(tmp_path)])
    assert all("--zenoh-config" not in s.argv for s in build_specs(open_args, lambda s, i: True))


def test_up_keeps_its_api_key_across_starts(tmp_path: Path) -> None:
    from services.launcher.up import ensure_key

    path = tmp_path / "gateway-api-key"
    key, reused = ensure_key(path)
    assert not reused and path.stat().st_mode & 0o777 == 0o600
    assert ensure_key(path) == (key, True)
    path.chmod(0o644)  # readable by others: not trusted, replaced
    key2, reused = ensure_key(path)
    assert not reused and key2 != key and path.stat().st_mode & 0o777 == 0o600
    path.write_text("# nothing here\n")
    path.chmod(0o600)
    assert ensure_key(path)[1] is False


def test_the_demo_scene_shows_its_banana_from_the_start() -> None:
    from services.launcher.demo import DEMO_SCENE, shows

    assert shows(DEMO_SCENE, "banana", "yellow")
    assert not shows(DEMO_SCENE, "banana", "green")
