"""The servo service: constraints + joint states -> joint commands and task status, per robot.

Bus wiring only; the lifecycle (gating, watchdog, grasp sequence) is
:class:`services.servo.runner.TaskRunner`, the control law
:class:`services.servo.controller.UIBVSController`.

* subscribes ``promptservo/robots/*/task`` (FIFO, every start/cancel in order);
* subscribes ``promptservo/robots/*/joints`` and ``.../constraints`` (FIFO: the runner matches
  each constraint to the joint state of its frame, so none may be dropped silently);
* publishes ``promptservo/robots/<robot>/command`` and ``.../status``;
* liveliness ``promptservo/alive/servo/<instance>``.

All messages are handled in one service thread in arrival order per subscriber; a watchdog tick
runs every ``--tick`` seconds. One servo instance serves every robot.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import threading
import time
from collections.abc import Sequence

from services.bus import keys
from services.bus.messages import (
    Constraints,
    FrameCounter,
    JointState,
    TaskSpec,
)
from services.bus.runtime import (
    FifoSubscriber,
    MessagePublisher,
    ShutdownFlag,
    declare_liveliness,
    declare_publisher,
    default_instance_id,
    install_signal_handlers,
    local_service_info,
    query_info,
    serve_info,
)
from services.bus.session import BusSettings, add_bus_arguments, open_session
from services.servo.controller import ControllerConfig
from services.servo.runner import Outputs, RunnerConfig, TaskRunner

__all__ = ["SERVICE", "add_arguments", "main", "run", "serve"]

SERVICE = "servo"
log = logging.getLogger("promptservo.servo")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--instance", default=None, help="instance id (default: servo-HOST-PID)")
    parser.add_argument(
        "--stale-hold",
        type=float,
        default=RunnerConfig.stale_hold_s,
        metavar="S",
        help="hold the arm when constraints are older than this (%(default)s s)",
    )
    parser.add_argument(
        "--stale-fail",
        type=float,
        default=RunnerConfig.stale_fail_s,
        metavar="S",
        help="fail the task when constraints stay stale this long (%(default)s s)",
    )
    parser.add_argument(
        "--gripper-timeout",
        type=float,
        default=RunnerConfig.gripper_timeout_s,
        metavar="S",
        help="each grasp step must be confirmed within this long (%(default)s s)",
    )
    parser.add_argument(
        "--max-steps",
        type=int,
        default=150,
        help="controller step budget per task (%(default)s, as `sim run`; a task's options "
        "may override)",
    )
    parser.add_argument(
        "--settle",
        action="store_true",
        help="step only on frames showing the arm settled (robots streaming at their own rate)",
    )

    parser.add_argument("--tick", type=float, default=0.1, help="watchdog period (0.1 s)")
    parser.add_argument("--log-level", default="INFO", help="logging level (INFO)")
    add_bus_arguments(parser)


class _Shell:
    """Runners per robot and their publishers."""

    def __init__(self, session: object, config: RunnerConfig, controller: ControllerConfig):
        self.session = session
        self.config = config
        self.controller = controller
        self.counter = FrameCounter()
        self.runners: dict[str, TaskRunner] = {}
        self.pubs: dict[tuple[str, str], MessagePublisher] = {}
        self.limits_known: set[str] = set()

    def runner(self, robot: str) -> TaskRunner:
        r = self.runners.get(robot)
        if r is None:
            r = self.runners[robot] = TaskRunner(robot, self.counter, self.config, self.controller)
        return r

    def learn_limits(self, robot: str) -> None:
        """Joint limits of ``robot`` from the ServiceInfo of the robot's driver (the sim serves
        them), so commands are clamped and pinned joints left out as in the in-process loop.
        Asked once per robot, at its first task; without an answer the controller runs
        unclamped (the robot clips targets itself)."""
        if robot in self.limits_known:
            return
        self.limits_known.add(robot)
        for info in query_info(self.session, None, timeout=0.5):  # type: ignore[arg-type]
            lim = info.details.get("joint_limits", {}).get(robot)
            if isinstance(lim, dict) and "q_min" in lim and "q_max" in lim:
                try:
                    cfg = dataclasses.replace(
                        self.controller,
                        q_min=tuple(float(v) for v in lim["q_min"]),
                        q_max=tuple(float(v) for v in lim["q_max"]),
                    )
                except (TypeError, ValueError) as exc:
                    log.warning(
                        "ignoring joint limits of %s from %s: %s", robot, info.instance, exc
                    )
                    return
                self.runner(robot).base_controller = cfg
                log.info("%s joint limits from %s: %s .. %s", robot, info.instance,
                         cfg.q_min, cfg.q_max)  # fmt: skip
                return
        log.info("%s: no joint limits served; commands are not clamped", robot)

    def publish(self, robot: str, out: Outputs) -> None:
        for cmd in out.commands:
            self._pub(robot, "command").put(cmd)
        for status in out.statuses:
            self._pub(robot, "status").put(status)
            log.info(
                "%s task %s: %s%s (step %d)",
                robot,
                status.task_id,
                status.state,
                f" - {status.reason}" if status.reason else "",
                status.step,
            )

    def _pub(self, robot: str, topic: str) -> MessagePublisher:
        pub = self.pubs.get((robot, topic))
        if pub is None:
            pub = self.pubs[(robot, topic)] = declare_publisher(self.session, robot, topic)  # type: ignore[arg-type]
        return pub


def run(args: argparse.Namespace, stop: ShutdownFlag | threading.Event) -> int:
    settings = BusSettings.from_args(args)
    instance = args.instance or default_instance_id(SERVICE)
    config = RunnerConfig(
        stale_hold_s=args.stale_hold,
        stale_fail_s=args.stale_fail,
        gripper_timeout_s=args.gripper_timeout,
        settle=args.settle,
    )
    controller = ControllerConfig(max_steps=args.max_steps)
    session = open_session(settings)
    shell = _Shell(session, config, controller)
    tasks = FifoSubscriber(session, keys.all_robots_key("task"), TaskSpec)
    joints = FifoSubscriber(session, keys.all_robots_key("joints"), JointState, capacity=1024)
    constraints = FifoSubscriber(
        session, keys.all_robots_key("constraints"), Constraints, capacity=1024
    )
    info = serve_info(
        session,
        local_service_info(
            SERVICE,
            instance,
        ),
    )
    token = declare_liveliness(session, SERVICE, instance)
    log.info("servo %s up (%s)", instance, settings.describe())
    next_tick = time.monotonic()
    try:
        while not stop.is_set():
            busy = False
            while (spec := tasks.try_recv()) is not None:
                busy = True
                log.info("%s task %s: %s %r", spec.robot, spec.task_id, spec.action, spec.prompt)
                if spec.action == "start":
                    shell.learn_limits(spec.robot)
                shell.publish(spec.robot, shell.runner(spec.robot).on_task(spec, time.time_ns()))
            while (js := joints.try_recv()) is not None:
                busy = True
                shell.publish(js.robot, shell.runner(js.robot).on_joints(js, time.time_ns()))
            while (c := constraints.try_recv()) is not None:
                busy = True
                shell.publish(c.robot, shell.runner(c.robot).on_constraints(c, time.time_ns()))
            if time.monotonic() >= next_tick:
                next_tick = time.monotonic() + args.tick
                now = time.time_ns()
                for robot, runner in list(shell.runners.items()):
                    shell.publish(robot, runner.tick(now))
            if not busy:
                time.sleep(0.001)  # three channels, no joint wait: poll at 1 kHz when idle
    finally:
        log.info("servo %s stopping", instance)
        token.undeclare()
        for closable in (tasks, joints, constraints, info, *shell.pubs.values()):
            closable.close()
        session.close()
    return 0


def serve(args: argparse.Namespace) -> int:
    """Entry point of ``promptservo servo``: logging, signals, run."""
    logging.basicConfig(
        level=getattr(logging, str(args.log_level).upper(), logging.INFO),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    return run(args, install_signal_handlers())


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m services.servo", description="constraints -> joint commands"
    )
    add_arguments(parser)
    return serve(parser.parse_args(argv))
