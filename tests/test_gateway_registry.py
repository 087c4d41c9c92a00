"""The gateway's task registry and delivery outbox: pure, on a fake clock."""

from __future__ import annotations

import threading
from collections.abc import Iterable

import numpy as np
import pytest

from services.bus.messages import TaskSpec, TaskStatus
from services.gateway.bus import Outbox
from services.gateway.registry import (
    MAX_EVENTS,
    RobotBusyError,
    TaskRecord,
    TaskRegistry,
    UnknownTaskError,
)

S = 1_000_000_000  # ns per second


class Clock:
    def __init__(self, t: int = 1_700_000_000 * S) -> None:
        self.t = t

    def __call__(self) -> int:
        return self.t

    def advance(self, seconds: float) -> None:
        self.t += int(seconds * S)


@pytest.fixture
def clock() -> Clock:
    return Clock()


@pytest.fixture
def registry(clock: Clock) -> TaskRegistry:
    ids = iter(f"t{i}" for i in range(1000))
    return TaskRegistry(
        ack_timeout_s=5.0,
        status_timeout_s=20.0,
        max_history=50,
        clock=clock,
        id_factory=lambda: next(ids),
    )


def make(registry: TaskRegistry, robot: str = "arm-0", prompt: str = "the banana") -> TaskRecord:
    return registry.create(robot=robot, prompt=prompt, constraints=("p2p", "par"), grasp=True)


def status(
    task: TaskRecord,
    state: str,
    *,
    step: int = 0,
    history: Iterable[tuple[float, float]] = (),
    robot: str | None = None,
    **kw: object,
) -> TaskStatus:
    rows = np.array(list(history), dtype=float).reshape(-1, 2)
    return TaskStatus(
        robot=robot or task.robot,
        frame_id=step,
        task_id=task.id,
        state=state,  # type: ignore[arg-type]
        step=step,
        history=rows,
        **kw,  # type: ignore[arg-type]
    )


def test_a_task_runs_through_the_servo_states(registry: TaskRegistry, clock: Clock) -> None:
    task = make(registry)
    assert (task.state, task.revision, task.acknowledged_ns, task.started_ns) == (
        "queued",
        0,
        None,
        None,
    )
    assert registry.active_task("arm-0") == task
    clock.advance(0.1)
    started = clock.t - S // 20  # the servo's own stamp wins over the receipt time
    got = registry.apply_status(
        status(task, "probing", reason="probing the Jacobian", started_ns=started)
    )
    assert got is not None and got.state == "probing" and got.started_ns == started
    assert got.acknowledged_ns == clock.t and got.revision == 1
    clock.advance(1)
    rows = [(s, 10.0 - s) for s in range(5)]
    got = registry.apply_status(
        status(task, "servoing", step=4, history=rows, error=np.array([3.0, 4.0]))
    )
    assert got is not None and got.step == 4 and got.error == (3.0, 4.0)
    assert got.error_norm == 6.0  # the history row wins over |error|
    registry.apply_status(status(task, "grasping", step=5, history=[(5, 0.5)]))
    clock.advance(2)
    done = registry.apply_status(status(task, "succeeded", step=5, reason="grasped banana-1"))
    assert done is not None and done.terminal and done.finished_ns == clock.t
    assert done.history.tolist() == [[s, 10.0 - s] for s in range(5)] + [[5, 0.5]]
    assert [(e.state, e.reason) for e in done.events] == [
        ("queued", ""),
        ("probing", "probing the Jacobian"),
        ("servoing", ""),
        ("grasping", ""),
        ("succeeded", "grasped banana-1"),
    ]
    assert registry.active_task("arm-0") is None
    assert done.started_ns == started  # set once
    # final: a late status changes nothing and is counted
    assert registry.apply_status(status(task, "servoing", step=9)) is None
    assert registry.get(task.id).state == "succeeded" and registry.ignored_statuses == 1


def test_servo_may_go_back_to_probing_and_queued_acknowledges(registry: TaskRegistry) -> None:
    task = make(registry)
    got = registry.apply_status(status(task, "queued"))
    assert got is not None and got.acknowledged_ns is not None and got.started_ns is None
    registry.apply_status(status(task, "servoing", step=3))
    back = registry.apply_status(status(task, "probing", step=4, reason="target lost, re-probing"))
    assert back is not None and back.state == "probing" and back.active


def test_statuses_that_do_not_fit_are_ignored(registry: TaskRegistry) -> None:
    task = make(registry)
    other = TaskStatus(robot="arm-0", frame_id=0, task_id="nobody", state="servoing")
    assert registry.apply_status(other) is None
    assert registry.apply_status(status(task, "servoing", robot="arm-9")) is None
    assert registry.get(task.id).state == "queued" and registry.ignored_statuses == 2


def test_history_merges_full_or_incremental_reports(registry: TaskRegistry) -> None:
    full, delta = make(registry, "arm-0"), make(registry, "arm-1")
    rows = [(s, 100.0 / (s + 1)) for s in range(30)]
    for k in range(1, 31):
        registry.apply_status(status(full, "servoing", step=k, history=rows[:k]))
        registry.apply_status(status(delta, "servoing", step=k, history=rows[k - 1 : k]))
    a, b = registry.get(full.id).history, registry.get(delta.id).history
    assert a.tolist() == b.tolist() == [list(r) for r in rows]
    # a resent overlapping tail replaces the stored rows from its first step on
    registry.apply_status(status(delta, "servoing", step=31, history=[(28, 1.0), (29, 0.9)]))
    assert registry.get(delta.id).history[-3:].tolist() == [[27, 100 / 28], [28, 1.0], [29, 0.9]]
    assert not registry.get(full.id).history.flags.writeable


def test_history_and_events_are_capped(registry: TaskRegistry) -> None:
    task = make(registry)
    for k in range(120):
        registry.apply_status(status(task, "servoing", step=k, history=[(k, 1.0)], reason=f"r{k}"))
    got = registry.get(task.id)
    assert len(got.history) == 50 and got.history[0, 0] == 70 and got.history[-1, 0] == 119
    for k in range(300):
        registry.apply_status(status(task, "servoing", step=200 + k, reason=f"again {k}"))
    events = registry.get(task.id).events
    assert len(events) == MAX_EVENTS and events[0].state == "queued"
    assert events[-1].reason == "again 299"


def test_one_active_task_per_robot(registry: TaskRegistry) -> None:
    first = make(registry)
    with pytest.raises(RobotBusyError, match=rf"busy with task {first.id} \(queued\).*DELETE"):
        make(registry)
    make(registry, robot="arm-1")  # another robot is free
    registry.apply_status(status(first, "failed", reason="target lost"))
    assert make(registry).id != first.id


def test_concurrent_creates_on_one_robot_have_one_winner(clock: Clock) -> None:
    registry = TaskRegistry(clock=clock)
    barrier = threading.Barrier(8)
    won: list[str] = []
    lost: list[str] = []

    def attempt() -> None:
        barrier.wait()
        try:
            won.append(make(registry).id)
        except RobotBusyError as exc:
            lost.append(exc.active.id)

    threads = [threading.Thread(target=attempt) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(won) == 1 and len(lost) == 7 and set(lost) == set(won)


def test_cancel_outcomes(registry: TaskRegistry) -> None:
    queued = make(registry, "arm-0")
    out = registry.request_cancel(queued.id)
    assert out.kind == "local" and out.record.state == "cancelled"
    assert "before a servo" in out.record.reason and out.record.finished_ns is not None
    assert registry.active_task("arm-0") is None

    running = make(registry, "arm-1")
    registry.apply_status(status(running, "servoing", step=2))
    out = registry.request_cancel(running.id)
    assert out.kind == "requested" and out.record.state == "servoing"
    assert out.record.cancel_requested_ns is not None and registry.active_task("arm-1") is not None
    again = registry.request_cancel(running.id)
    assert again.kind == "requested" and again.record.revision == out.record.revision
    registry.apply_status(status(running, "cancelled", reason="cancelled; arm held"))
    out = registry.request_cancel(running.id)
    assert out.kind == "finished" and out.record.reason == "cancelled; arm held"
    with pytest.raises(UnknownTaskError, match="no task with id 'nope'"):
        registry.request_cancel("nope")
    with pytest.raises(UnknownTaskError):
        registry.get("nope")


def test_timeouts(registry: TaskRegistry, clock: Clock) -> None:
    silent = make(registry, "arm-0")  # no servo ever answers
    stalled = make(registry, "arm-1")  # the servo stops reporting
    cancelled = make(registry, "arm-2")  # the cancel is never confirmed
    registry.apply_status(status(stalled, "servoing"))
    registry.apply_status(status(cancelled, "servoing"))
    registry.request_cancel(cancelled.id)
    clock.advance(5.0)
    assert registry.expire() == []  # not past the limits yet
    clock.advance(0.1)
    ended = {r.id: r for r in registry.expire()}
    assert set(ended) == {silent.id, cancelled.id}
    assert ended[silent.id].state == "failed" and "no servo acknowledged" in ended[silent.id].reason
    assert "'arm-0'" in ended[silent.id].reason
    assert ended[cancelled.id].state == "cancelled"
    assert "did not confirm the cancel" in ended[cancelled.id].reason
    registry.apply_status(status(stalled, "servoing", step=1))  # still talking: keeps it alive
    clock.advance(19.9)
    assert registry.expire() == []
    clock.advance(0.2)
    (gone,) = registry.expire()
    assert gone.id == stalled.id and gone.state == "failed"
    assert "no status from the servo for 20 s while servoing" in gone.reason
    assert registry.active_tasks() == {} and registry.expire() == []


def test_status_timeout_zero_waits_forever(clock: Clock) -> None:
    registry = TaskRegistry(status_timeout_s=0, clock=clock)
    task = make(registry)
    registry.apply_status(status(task, "servoing"))
    clock.advance(3600)
    assert registry.expire() == [] and registry.get(task.id).state == "servoing"


def test_listing_is_newest_first_with_filters(registry: TaskRegistry, clock: Clock) -> None:
    a = make(registry, "arm-0")
    clock.advance(1)
    b = make(registry, "arm-1")
    registry.apply_status(status(a, "succeeded"))
    clock.advance(1)
    c = make(registry, "arm-0")
    assert [r.id for r in registry.tasks()] == [c.id, b.id, a.id]
    assert [r.id for r in registry.tasks(robot="arm-0")] == [c.id, a.id]
    assert [r.id for r in registry.tasks(state="queued")] == [c.id, b.id]
    assert [r.id for r in registry.tasks(robot="arm-0", state="succeeded")] == [a.id]
    assert [r.id for r in registry.tasks(limit=1)] == [c.id]


def test_listeners_see_every_revision_and_cannot_break_it(registry: TaskRegistry) -> None:
    seen: list[tuple[str, int, str]] = []
    registry.add_listener(lambda r: seen.append((r.id, r.revision, r.state)))
    registry.add_listener(lambda r: 1 / 0)  # logged, not raised
    task = make(registry)
    registry.apply_status(status(task, "probing"))
    registry.request_cancel(task.id)
    registry.apply_status(status(task, "cancelled"))
    assert seen == [
        (task.id, 0, "queued"),
        (task.id, 1, "probing"),
        (task.id, 2, "probing"),
        (task.id, 3, "cancelled"),
    ]


def test_oldest_finished_tasks_are_forgotten_first(clock: Clock) -> None:
    registry = TaskRegistry(max_tasks=3, clock=clock)
    keep = make(registry, "arm-0")  # active: never evicted
    done = []
    for i in range(4):
        t = make(registry, f"arm-{i + 1}")
        registry.apply_status(status(t, "failed"))
        done.append(t)
    assert len(registry) == 3
    assert {r.id for r in registry.tasks()} == {keep.id, done[2].id, done[3].id}


def test_record_to_spec(registry: TaskRegistry) -> None:
    task = make(registry)
    start, cancel = task.to_spec("start"), task.to_spec("cancel")
    assert isinstance(start, TaskSpec) and start.key == "promptservo/robots/arm-0/task"
    assert (start.task_id, start.prompt, start.constraints, start.grasp, start.action) == (
        task.id,
        "the banana",
        ("p2p", "par"),
        True,
        "start",
    )
    assert cancel.action == "cancel" and cancel.task_id == task.id


# ------------------------------------------------------------------------------------ outbox


def spec(task_id: str, action: str = "start", robot: str = "arm-0") -> TaskSpec:
    return TaskSpec(robot=robot, frame_id=0, task_id=task_id, prompt="x", action=action)  # type: ignore[arg-type]


def test_outbox_republishes_until_acknowledged(clock: Clock) -> None:
    box = Outbox(interval_s=0.25, give_up_s=2.0, clock=clock)
    box.add(spec("a"))
    assert [s.task_id for s in box.due()] == ["a"]
    assert box.due() == [] and box.next_due_s() == pytest.approx(0.25)
    clock.advance(0.25)
    assert [s.task_id for s in box.due()] == ["a"]
    # a status of another robot's task with the same id is not an acknowledgement
    assert not box.acknowledge(TaskStatus(robot="arm-7", frame_id=0, task_id="a", state="probing"))
    assert box.acknowledge(TaskStatus(robot="arm-0", frame_id=0, task_id="a", state="queued"))
    clock.advance(1)
    assert box.due() == [] and len(box) == 0 and box.next_due_s(default=1.5) == 1.5


def test_outbox_cancel_supersedes_start_and_needs_a_terminal_status(clock: Clock) -> None:
    box = Outbox(interval_s=0.25, give_up_s=2.0, clock=clock)
    box.add(spec("a"))
    box.add(spec("a", "cancel"))
    (only,) = box.due()
    assert only.action == "cancel"  # the start is never sent again after the cancel
    assert not box.acknowledge(TaskStatus(robot="arm-0", frame_id=0, task_id="a", state="servoing"))
    assert box.acknowledge(TaskStatus(robot="arm-0", frame_id=1, task_id="a", state="cancelled"))
    assert len(box) == 0


def test_outbox_gives_up(clock: Clock) -> None:
    box = Outbox(interval_s=0.5, give_up_s=2.0, clock=clock)
    box.add(spec("a"))
    sent = 0
    for _ in range(10):
        sent += len(box.due())
        clock.advance(0.5)
    assert sent == 5 and len(box) == 0 and [s.task_id for s in box.abandoned] == ["a"]


# ------------------------------------------------------------- liveliness and true outcomes


def test_a_vanished_servo_fails_acknowledged_tasks_after_the_grace(
    registry: TaskRegistry, clock: Clock
) -> None:
    running = make(registry, "arm-0")
    queued = make(registry, "arm-1")
    registry.apply_status(status(running, "servoing", step=3))
    assert registry.expire(servo_live=True) == []
    assert registry.expire(servo_live=False) == []  # gone since now
    clock.advance(0.9)
    assert registry.expire(servo_live=False) == []
    clock.advance(0.2)
    ended = registry.expire(servo_live=False)
    assert [r.id for r in ended] == [running.id]
    assert ended[0].state == "failed" and "no live servo for 1.1 s" in ended[0].reason
    assert registry.get(queued.id).state == "queued"  # a new servo may still pick it up
    # a servo that comes back resets the clock
    registry.expire(servo_live=True)
    clock.advance(0.5)
    assert registry.expire(servo_live=None) == []


def test_the_servos_true_outcome_replaces_an_end_the_gateway_recorded(
    registry: TaskRegistry, clock: Clock
) -> None:
    """D7: the gateway gave up on a task (a timeout, a vanished servo) that the servo in fact
    ran to its end: the servo's terminal status, however late, is the record."""
    task = make(registry)
    registry.apply_status(status(task, "servoing", step=3, started_ns=clock.t))
    registry.expire(servo_live=False)
    clock.advance(1.5)
    (failed,) = registry.expire(servo_live=False)
    assert failed.state == "failed"
    late = registry.apply_status(
        status(task, "succeeded", step=12, started_ns=clock.t - S, finished_ns=clock.t)
    )
    assert late is not None and late.state == "succeeded" and late.step == 12
    assert "the gateway had recorded" in late.reason
    # once corrected it is final like any other end
    assert registry.apply_status(status(task, "failed", step=13, started_ns=clock.t)) is None


def test_a_servo_that_never_ran_the_task_does_not_overwrite_the_gateways_end(
    registry: TaskRegistry, clock: Clock
) -> None:
    """A restarted servo answers the gateway's cancel with "cancelled before the servo started
    it": that is not how the task ended."""
    task = make(registry)
    registry.apply_status(status(task, "servoing", step=3, started_ns=clock.t))
    registry.expire(servo_live=False)
    clock.advance(1.5)
    registry.expire(servo_live=False)
    assert registry.apply_status(status(task, "cancelled")) is None
    assert registry.get(task.id).state == "failed"


def test_an_end_the_servo_reported_is_never_overwritten(registry: TaskRegistry) -> None:
    task = make(registry)
    registry.apply_status(status(task, "succeeded", step=9, started_ns=1))
    assert registry.apply_status(status(task, "failed", step=10, started_ns=1)) is None
    assert registry.get(task.id).state == "succeeded"


def test_a_task_failed_at_restart_is_corrected_by_its_servo(clock: Clock) -> None:
    """Restored while queued and unacknowledged: failed at once; if a servo ran it after all,
    its terminal status is the record."""
    first = TaskRegistry(clock=clock)
    task = first.create(robot="arm-0", prompt="p", constraints=("p2p",), grasp=False)
    second = TaskRegistry(clock=clock)
    (cancel,) = second.restore([first.get(task.id)])
    assert cancel.state == "failed"
    got = second.apply_status(status(task, "succeeded", step=4, started_ns=clock.t))
    assert got is not None and got.state == "succeeded"
