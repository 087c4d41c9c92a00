"""The composer service: masks -> constraint errors and keypoints (or "target lost"), per robot.

Bus wiring only: the per-robot state is :class:`services.composer.tracking.ComposerCore` (the
same core the sim's in-process harness runs), the geometry :func:`services.composer.compose`,
the wire form :func:`services.composer.wire.to_message`.

* subscribes ``promptservo/robots/*/task`` (FIFO): which constraints each task servos on;
* subscribes ``promptservo/robots/*/mask`` (newest-wins ring, drained in the service thread);
* publishes ``promptservo/robots/<robot>/constraints``;
* liveliness ``promptservo/alive/composer/<instance>``, metadata on ``promptservo/info/...``.

The principal axis sign is kept continuous per robot and task (``previous_direction``), so the
``par`` and line errors do not flip when the PCA axis does. A mask whose task the composer never
saw (it started after the task) is composed with the default constraints, and logged.
"""

from __future__ import annotations

import argparse
import logging
import threading
import time
from collections.abc import Sequence

from services.bus import keys
from services.bus.messages import FrameCounter, MaskFrame, TaskSpec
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
    LatestSubscriber,
    MessagePublisher,
    ShutdownFlag,
    declare_liveliness,
    declare_publisher,
    default_instance_id,
    install_signal_handlers,
    local_service_info,
    serve_info,
)
from services.bus.session import BusSettings, add_bus_arguments, open_session
from services.composer.constraints import Heuristics
from services.composer.tracking import ComposerCore
from services.composer.wire import to_message

__all__ = [
    "SERVICE",
    "ComposerMetrics",
    "add_arguments",
    "main",
    "run",
    "to_message",
]

SERVICE = "composer"
log = logging.getLogger("promptservo.composer")


COMPOSE_BUCKETS = (0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0)


class ComposerMetrics:
    """The composer's Prometheus metrics (listed in docs/architecture.md, "Metrics and logs")."""

    def __init__(self, instance: str) -> None:
        m = self.base = ServiceMetrics(SERVICE, instance)
        self.masks_in = m.counter("promptservo_masks_in_total", "masks received", ["robot"])
        self.superseded = m.counter(
            "promptservo_masks_superseded_total",
            "masks skipped because a newer one of the same robot was already waiting",
            ["robot"],
        )
        self.constraints_out = m.counter(
            "promptservo_constraints_out_total", "constraint messages published", ["robot"]
        )
        self.target_lost = m.counter(
            "promptservo_target_lost_total",
            "constraint messages published with found=False (no target in the mask)",
            ["robot"],
        )
        self.failures = m.counter(
            "promptservo_compose_failures_total", "masks that could not be composed", ["robot"]
        )
        self.seconds = m.histogram(
            "promptservo_compose_seconds",
            "wall time of composing one mask into constraints",
            buckets=COMPOSE_BUCKETS,
        )


def log_notes(state: ComposerCore) -> None:
    """Write what the core decided (constraints dropped, unknown names, unseen tasks)."""
    for note in state.drain_notes():
        log.info("%s task %s: %s", note.robot, note.task_id, note.text,
                 extra=log_ids(note.robot, note.task_id))  # fmt: skip


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--instance", default=None, help="instance id (default: composer-HOST-PID)")
    parser.add_argument(
        "--threshold", type=float, default=0.5, help="probability threshold of target pixels (0.5)"
    )
    parser.add_argument(
        "--min-support", type=int, default=50, help="fewest target pixels for a target (50)"
    )
    parser.add_argument(
        "--no-track",
        action="store_true",
        help="compose from every pixel above the threshold instead of following one blob "
        "(the largest at first, then the one nearest the last principal point)",
    )
    parser.add_argument("--log-level", default="INFO", help="logging level (INFO)")
    add_bus_arguments(parser)
    add_observability_arguments(parser)


def run(args: argparse.Namespace, stop: ShutdownFlag | threading.Event) -> int:
    settings = BusSettings.from_args(args)
    instance = args.instance or default_instance_id(SERVICE)
    obs = ObservabilitySettings.from_args(args)
    metrics = ComposerMetrics(instance)
    state = ComposerCore(
        Heuristics(), args.threshold, args.min_support, track_target=not args.no_track
    )
    counter = FrameCounter()
    session = open_session(settings)
    publishers: dict[str, MessagePublisher] = {}
    tasks = FifoSubscriber(session, keys.all_robots_key("task"), TaskSpec)
    masks = LatestSubscriber(session, keys.all_robots_key("mask"), MaskFrame, capacity=64)
    failures = metrics.base.failures  # one bad message costs itself, never the loop
    failures.watch(tasks, masks)
    info = serve_info(
        session,
        local_service_info(
            SERVICE,
            instance,
        ),
    )
    token = declare_liveliness(session, SERVICE, instance)
    log.info("composer %s up (%s)", instance, settings.describe())
    composed = 0
    exporter = None
    try:
        exporter = start_metrics(metrics.base, obs)
        while not stop.is_set():
            while (spec := tasks.try_recv()) is not None:
                with failures.guard("task", f"task {spec.task_id} of {spec.robot}"):
                    state.on_task(spec)
            log_notes(state)
            mask = masks.recv(timeout=0.05)
            if mask is None:
                continue
            # newest-wins per robot: skip masks superseded by a newer one of the same robot
            batch = {mask.robot: mask}
            metrics.masks_in.labels(mask.robot).inc()
            while (more := masks.try_recv()) is not None:
                metrics.masks_in.labels(more.robot).inc()
                if more.robot in batch:
                    metrics.superseded.labels(more.robot).inc()
                batch[more.robot] = more
            for robot, m in batch.items():
                t0 = time.perf_counter()
                try:
                    comp = state.compose(m)
                except ValueError as exc:
                    metrics.failures.labels(robot).inc()
                    log.warning("cannot compose the mask of %s: %s", robot, exc,
                                extra=log_ids(robot, m.task_id))  # fmt: skip
                    continue
                except Exception as exc:  # anything else a mask provokes: count, log, go on
                    failures.counter.labels("mask", "handle").inc()
                    log.exception("composing the mask of %s failed: %r", robot, exc,
                                  extra=log_ids(robot, m.task_id))  # fmt: skip
                    continue
                metrics.seconds.observe(time.perf_counter() - t0)
                log_notes(state)
                pub = publishers.get(robot)
                if pub is None:
                    pub = publishers[robot] = declare_publisher(session, robot, "constraints")
                msg = None
                with failures.guard("mask", f"constraints of {robot}"):
                    msg = to_message(m, comp, counter())
                    pub.put(msg)
                if msg is None:
                    continue
                composed += 1
                metrics.constraints_out.labels(robot).inc()
                if not msg.found:
                    metrics.target_lost.labels(robot).inc()
    finally:
        log.info("composer %s stopping after %d compositions", instance, composed)
        if exporter is not None:
            exporter.close()
        token.undeclare()
        for closable in (tasks, masks, info, *publishers.values()):
            closable.close()
        session.close()
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m services.composer", description="masks -> constraint errors"
    )
    add_arguments(parser)
    args = parser.parse_args(argv)
    return serve(args)


def serve(args: argparse.Namespace) -> int:
    """Entry point of ``promptservo composer``: logging, signals, run."""
    args.instance = args.instance or default_instance_id(SERVICE)
    configure_logging_from_args(SERVICE, args.instance, args)
    stop = install_signal_handlers()
    t0 = time.monotonic()
    code = run(args, stop)
    log.info("composer exited after %.1f s (%s)", time.monotonic() - t0, stop.signal or "done")
    return code
