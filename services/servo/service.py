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

Liveliness: the servo watches the segmenter, composer and sim tokens, and a running task fails
``--vanished-fail`` seconds after the last instance of any of them vanished (rather than after
``--stale-fail`` of silence). It also watches the gateway's: whenever a gateway instance
appears (a restarted gateway, or a second one), the servo re-publishes the status of its active
tasks and of those that ended in the last ten minutes, so the gateway records the true outcome
of a task that finished while it was down.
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
    TERMINAL_STATES,
    Constraints,
    FrameCounter,
    JointState,
    TaskSpec,
)
from services.bus.observability import (
    ObservabilitySettings,
    ServiceMetrics,
    add_observability_arguments,
    configure_logging_from_args,
    log_ids,
    start_metrics,
)
from services.bus.runtime import (
    FifoSubscriber,
    LivelinessWatcher,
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

__all__ = ["SERVICE", "ServoMetrics", "add_arguments", "main", "run", "serve"]

SERVICE = "servo"
log = logging.getLogger("promptservo.servo")

NEEDED_SERVICES = ("segmenter", "composer", "sim")
"""Services a running task needs; their liveliness is watched. One never seen live is not
counted missing (a real robot's driver need not be the sim; the stale-constraints watchdog
still applies)."""


class MissingServices:
    """Since when each needed service has had no live instance (pure; fed what the watchers
    see at each tick). Only a service seen live before counts: missing means vanished."""

    def __init__(self) -> None:
        self._since: dict[str, int] = {}
        self._seen: set[str] = set()

    def update(self, live: dict[str, bool], now_ns: int) -> dict[str, int]:
        """``{service: missing since (ns)}`` for every service in ``live`` that is not."""
        for name, alive in live.items():
            if alive:
                self._seen.add(name)
                self._since.pop(name, None)
            elif name in self._seen:
                self._since.setdefault(name, now_ns)
        return dict(self._since)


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
        "--stale-hold-max",
        type=float,
        default=RunnerConfig.stale_hold_max_s,
        metavar="S",
        help="while the pipeline runs slower, hold after --hold-factor times its median "
        "constraint interval, but at most this long (%(default)s s; = --stale-hold: fixed)",
    )
    parser.add_argument(
        "--hold-factor",
        type=float,
        default=RunnerConfig.hold_factor,
        metavar="K",
        help="see --stale-hold-max (%(default)s)",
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
        nargs="?",
        choices=("off", "probing", "always"),
        const="always",
        default="off",
        help="for robots streaming at their own rate (`sim --camera-rate`): step only on frames "
        "showing the arm settled, always, or only while probing (a probe measures the whole "
        "motion it commanded; servoing then steps on every new frame); off: the first frame "
        "after each command counts, right for the lockstep sim (off; --settle alone: always)",
    )

    parser.add_argument(
        "--vanished-fail",
        type=float,
        default=RunnerConfig.vanished_fail_s,
        metavar="S",
        help="fail a running task when no segmenter or composer has been live this long "
        "(%(default)s s)",
    )
    parser.add_argument("--tick", type=float, default=0.025, help="watchdog period (0.025 s)")
    parser.add_argument("--log-level", default="INFO", help="logging level (INFO)")
    add_bus_arguments(parser)
    add_observability_arguments(parser)


PERIOD_BUCKETS = (0.01, 0.025, 0.05, 0.1, 0.2, 0.3, 0.5, 0.75, 1.0, 1.5, 2.5, 5.0, 10.0)


class ServoMetrics:
    """The servo's Prometheus metrics (listed in docs/architecture.md, "Metrics and logs"),
    fed from what the runners return, in the service thread."""

    def __init__(self, instance: str, remember: int = 4096) -> None:
        m = self.base = ServiceMetrics(SERVICE, instance)
        self.constraints_in = m.counter(
            "promptservo_constraints_in_total", "constraint messages received", ["robot"]
        )
        self.joints_in = m.counter(
            "promptservo_joint_states_in_total", "joint states received", ["robot"]
        )
        self.tasks_in = m.counter(
            "promptservo_task_messages_in_total",
            "task specs received, by action (the gateway re-sends one until it is acknowledged)",
            ["action"],
        )
        self.commands_out = m.counter(
            "promptservo_commands_out_total",
            "joint commands published, by kind: move (a controller step), hold, gripper",
            ["robot", "kind"],
        )
        self.loop_period = m.histogram(
            "promptservo_control_period_seconds",
            "wall time between two controller steps of one task (1 / the loop rate)",
            buckets=PERIOD_BUCKETS,
        )
        self.loop_rate = m.gauge(
            "promptservo_control_rate_hz",
            "controller steps per second of the robot's task, from its last period (0: idle)",
            ["robot"],
        )
        self.outcomes = m.counter(
            "promptservo_task_outcomes_total",
            "tasks ended, by final state (each task once, however often its status is re-sent)",
            ["state"],
        )
        for state in sorted(TERMINAL_STATES):
            self.outcomes.labels(state)
        self.active = m.gauge("promptservo_tasks_active", "robots with a task running")
        self.watchdog_holds = m.counter(
            "promptservo_watchdog_holds_total",
            "times the watchdog held an arm still because its constraints went stale",
            ["robot"],
        )
        self._last_step: dict[str, float] = {}
        self._ended: dict[str, None] = {}
        self._remember = remember

    def on_outputs(self, robot: str, out: Outputs, active: int) -> None:
        """Count what is about to be published for ``robot``; ``active`` tasks run now."""
        now = time.monotonic()
        for cmd in out.commands:
            kind = "gripper" if cmd.gripper != "none" else "hold" if cmd.hold else "move"
            self.commands_out.labels(robot, kind).inc()
            if kind == "move":
                last = self._last_step.get(robot)
                if last is not None and now > last:
                    self.loop_period.observe(now - last)
                    self.loop_rate.labels(robot).set(1.0 / (now - last))
                self._last_step[robot] = now
        for status in out.statuses:
            if not status.terminal:
                continue
            self._last_step.pop(robot, None)
            self.loop_rate.labels(robot).set(0.0)
            if status.task_id not in self._ended:
                self._ended[status.task_id] = None
                while len(self._ended) > self._remember:
                    self._ended.pop(next(iter(self._ended)))
                self.outcomes.labels(status.state).inc()
        self.active.set(active)

    def on_tick(self, robot: str, out: Outputs) -> None:
        """A watchdog tick that holds the arm without ending the task is a stale-constraints
        hold (a hold that ends the task is a failure, counted as its outcome)."""
        if any(c.hold for c in out.commands) and not any(s.terminal for s in out.statuses):
            self.watchdog_holds.labels(robot).inc()


class _Shell:
    """Runners per robot and their publishers."""

    def __init__(
        self,
        session: object,
        config: RunnerConfig,
        controller: ControllerConfig,
        metrics: ServoMetrics,
    ):
        self.session = session
        self.config = config
        self.controller = controller
        self.metrics = metrics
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
        them; only the sim's keys are asked, so no other identity can answer for it), so
        commands are clamped and pinned joints left out as in the in-process loop.
        Asked once per robot, at its first task; without an answer the controller runs
        unclamped (the robot clips targets itself)."""
        if robot in self.limits_known:
            return
        self.limits_known.add(robot)
        for info in query_info(self.session, "sim", timeout=0.5):  # type: ignore[arg-type]
            lim = info.joint_limits.get(robot)
            if lim is not None:
                try:
                    cfg = dataclasses.replace(self.controller, q_min=lim[0], q_max=lim[1])
                except (TypeError, ValueError) as exc:
                    log.warning(
                        "ignoring joint limits of %s from %s: %s",
                        robot,
                        info.instance,
                        exc,
                        extra=log_ids(robot),
                    )
                    return
                self.runner(robot).base_controller = cfg
                log.info("%s joint limits from %s: %s .. %s", robot, info.instance,
                         cfg.q_min, cfg.q_max, extra=log_ids(robot))  # fmt: skip
                return
        log.info(
            "%s: no joint limits served; commands are not clamped", robot, extra=log_ids(robot)
        )

    def publish(self, robot: str, out: Outputs) -> None:
        active = sum(r.active is not None for r in self.runners.values())
        self.metrics.on_outputs(robot, out, active)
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
                extra=log_ids(robot, status.task_id),
            )

    def _pub(self, robot: str, topic: str) -> MessagePublisher:
        pub = self.pubs.get((robot, topic))
        if pub is None:
            pub = self.pubs[(robot, topic)] = declare_publisher(self.session, robot, topic)  # type: ignore[arg-type]
        return pub


def run(args: argparse.Namespace, stop: ShutdownFlag | threading.Event) -> int:
    settings = BusSettings.from_args(args)
    instance = args.instance or default_instance_id(SERVICE)
    obs = ObservabilitySettings.from_args(args)
    metrics = ServoMetrics(instance)
    config = RunnerConfig(
        stale_hold_s=args.stale_hold,
        stale_hold_max_s=args.stale_hold_max,
        hold_factor=args.hold_factor,
        stale_fail_s=args.stale_fail,
        gripper_timeout_s=args.gripper_timeout,
        settle=args.settle == "always",
        settle_probes=args.settle == "probing",
        vanished_fail_s=args.vanished_fail,
    )
    controller = ControllerConfig(max_steps=args.max_steps)
    session = open_session(settings)
    shell = _Shell(session, config, controller, metrics)
    tasks = FifoSubscriber(session, keys.all_robots_key("task"), TaskSpec)
    joints = FifoSubscriber(session, keys.all_robots_key("joints"), JointState, capacity=1024)
    constraints = FifoSubscriber(
        session, keys.all_robots_key("constraints"), Constraints, capacity=1024
    )
    failures = metrics.base.failures  # one bad message costs itself, never the loop
    failures.watch(tasks, joints, constraints)
    info = serve_info(
        session,
        local_service_info(
            SERVICE,
            instance,
        ),
    )
    token = declare_liveliness(session, SERVICE, instance)
    needed = {name: LivelinessWatcher(session, name) for name in NEEDED_SERVICES}
    missing = MissingServices()
    gateways_before: list[frozenset[str]] = [frozenset()]
    gateway_new = threading.Event()

    def on_gateways(instances: frozenset[str]) -> None:
        # a new token: a new gateway, or one that restarted with the same instance id
        if instances - gateways_before[0]:
            gateway_new.set()
        gateways_before[0] = instances

    gateways = LivelinessWatcher(session, "gateway", on_change=on_gateways)
    log.info("servo %s up (%s)", instance, settings.describe())
    next_tick = time.monotonic()
    exporter = None
    try:
        exporter = start_metrics(metrics.base, obs)
        while not stop.is_set():
            busy = False
            while (spec := tasks.try_recv()) is not None:
                busy = True
                metrics.tasks_in.labels(spec.action).inc()
                log.info("%s task %s: %s %r", spec.robot, spec.task_id, spec.action, spec.prompt,
                         extra=log_ids(spec.robot, spec.task_id))  # fmt: skip
                with failures.guard("task", f"task {spec.task_id} of {spec.robot}"):
                    if spec.action == "start":
                        shell.learn_limits(spec.robot)
                    out = shell.runner(spec.robot).on_task(spec, time.time_ns())
                    shell.publish(spec.robot, out)
            while (js := joints.try_recv()) is not None:
                busy = True
                metrics.joints_in.labels(js.robot).inc()
                with failures.guard("joints", f"joints of {js.robot}"):
                    shell.publish(js.robot, shell.runner(js.robot).on_joints(js, time.time_ns()))
            while (c := constraints.try_recv()) is not None:
                busy = True
                metrics.constraints_in.labels(c.robot).inc()
                with failures.guard("constraints", f"constraints of {c.robot}"):
                    out = shell.runner(c.robot).on_constraints(c, time.time_ns())
                    shell.publish(c.robot, out)
            if gateway_new.is_set():
                gateway_new.clear()
                now = time.time_ns()
                for robot, runner in list(shell.runners.items()):
                    recent = runner.recent_statuses(now)
                    if recent:
                        log.info("%s: a gateway appeared; re-publishing %d task status(es)",
                                 robot, len(recent), extra=log_ids(robot))  # fmt: skip
                        shell.publish(robot, Outputs(statuses=recent))
            if time.monotonic() >= next_tick:
                next_tick = time.monotonic() + args.tick
                now = time.time_ns()
                gone = missing.update({n: bool(w.instances) for n, w in needed.items()}, now)
                for robot, runner in list(shell.runners.items()):
                    with failures.guard("tick", f"tick of {robot}"):
                        out = runner.tick(now, gone)
                        metrics.on_tick(robot, out)
                        shell.publish(robot, out)
            if not busy:
                time.sleep(0.001)  # three channels, no joint wait: poll at 1 kHz when idle
    finally:
        log.info("servo %s stopping", instance)
        if exporter is not None:
            exporter.close()
        token.undeclare()
        for closable in (gateways, *needed.values()):
            closable.close()
        for closable in (tasks, joints, constraints, info, *shell.pubs.values()):
            closable.close()
        session.close()
    return 0


def serve(args: argparse.Namespace) -> int:
    """Entry point of ``promptservo servo``: logging, signals, run."""
    args.instance = args.instance or default_instance_id(SERVICE)
    configure_logging_from_args(SERVICE, args.instance, args)
    return run(args, install_signal_handlers())


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m services.servo", description="constraints -> joint commands"
    )
    add_arguments(parser)
    return serve(parser.parse_args(argv))
