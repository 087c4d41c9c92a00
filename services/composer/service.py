"""The composer service: masks -> constraint errors and keypoints (or "target lost"), per robot.

Bus wiring only; the geometry is :func:`services.composer.compose`.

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
from dataclasses import dataclass

import numpy as np

from services.bus import keys
from services.bus.messages import Constraints, FrameCounter, MaskFrame, TaskSpec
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
from services.composer.constraints import CONSTRAINTS, Composition, Heuristics, compose
from services.sim.task import TaskConfig, select_constraints

__all__ = [
    "DEFAULT_CONSTRAINTS",
    "SERVICE",
    "ComposerMetrics",
    "ComposerState",
    "add_arguments",
    "main",
    "run",
]

SERVICE = "composer"
DEFAULT_CONSTRAINTS: tuple[str, ...] = ("p2p", "par")
log = logging.getLogger("promptservo.composer")


@dataclass
class _Track:
    task_id: str | None
    requested: tuple[str, ...]
    constraints: tuple[str, ...] | None = None
    """Decided at the task's first frame with a target (round targets drop line constraints)."""
    direction: np.ndarray | None = None
    point: np.ndarray | None = None


class ComposerState:
    """Per-robot composition state: the task's constraints, the last principal direction and,
    with ``track_target``, the last principal point (the mask blob nearest it is kept, so a
    segmenter that also lights up another object does not make the servo jump to it)."""

    def __init__(
        self,
        heuristics: Heuristics,
        threshold: float = 0.5,
        min_support: int = 50,
        round_elongation: float = TaskConfig.round_elongation,
        track_target: bool = True,
    ) -> None:
        self.heuristics = heuristics
        self.track_target = track_target
        self.round_elongation = round_elongation
        self.threshold = threshold
        self.min_support = min_support
        self._tasks: dict[str, tuple[str, ...]] = {}
        self._tracks: dict[str, _Track] = {}
        self._warned: set[str] = set()

    def on_task(self, spec: TaskSpec) -> None:
        if spec.action != "start":
            return
        names = spec.constraints or DEFAULT_CONSTRAINTS
        bad = [n for n in names if n not in CONSTRAINTS]
        if bad:
            log.warning(
                "task %s asks for unknown constraints %s; using defaults",
                spec.task_id,
                bad,
                extra=log_ids(spec.robot, spec.task_id),
            )
            names = DEFAULT_CONSTRAINTS
        self._tasks[spec.task_id] = tuple(names)
        if len(self._tasks) > 1024:
            self._tasks.pop(next(iter(self._tasks)))

    def compose(self, mask: MaskFrame) -> Composition:
        """The composition of one mask, with the robot's task state carried forward.

        As in the in-process loop (:func:`services.sim.task.select_constraints`), the first
        frame where the target is seen decides the constraint set: a round target has no
        principal line, so p2l/l2l/par are dropped when a point constraint remains.
        """
        names = self._tasks.get(mask.task_id or "")
        if names is None:
            names = DEFAULT_CONSTRAINTS
            if mask.task_id and mask.task_id not in self._warned:
                self._warned.add(mask.task_id)
                log.info(
                    "task %s not seen; composing %s",
                    mask.task_id,
                    ",".join(names),
                    extra=log_ids(mask.robot, mask.task_id),
                )
        track = self._tracks.get(mask.robot)
        if track is None or track.task_id != mask.task_id or track.requested != names:
            track = _Track(mask.task_id, names)
            self._tracks[mask.robot] = track
        prob = mask.prob.astype(np.float32) / 255.0
        comp = self._compose(prob, track.constraints or names, track.direction, track.point)
        if track.constraints is None and comp.features is not None:
            chosen, note = select_constraints(
                names, comp.features.elongation, self.round_elongation
            )
            track.constraints = chosen
            if note:
                log.info(
                    "%s task %s: %s",
                    mask.robot,
                    mask.task_id,
                    note,
                    extra=log_ids(mask.robot, mask.task_id),
                )
                comp = self._compose(prob, chosen, track.direction, track.point)
        if comp.features is not None:
            track.direction, track.point = comp.features.direction, comp.features.point
        return comp

    def _compose(
        self,
        prob: np.ndarray,
        names: tuple[str, ...],
        direction: np.ndarray | None,
        point: np.ndarray | None,
    ) -> Composition:
        return compose(
            prob,
            names,
            self.heuristics,
            threshold=self.threshold,
            min_support=self.min_support,
            largest_component=self.track_target,
            previous_direction=direction,
            previous_point=point if self.track_target else None,
        )


def to_message(
    mask: MaskFrame, comp: Composition, frame_id: int, stamp_ns: int | None = None
) -> Constraints:
    """The wire form of a composition for the frame that ``mask`` segmented; ``stamp_ns`` is
    when it was composed (default: now), ``source_stamp_ns`` the camera frame's."""
    kp = comp.keypoints
    found = comp.found and comp.error is not None
    return Constraints(
        robot=mask.robot,
        frame_id=frame_id,
        stamp_ns=time.time_ns() if stamp_ns is None else stamp_ns,
        source_frame_id=mask.source_frame_id,
        source_stamp_ns=mask.source_stamp_ns,
        task_id=mask.task_id,
        found=found,
        error=comp.error if found else np.zeros(0),
        raw=comp.raw if found else None,
        reason="" if found else f"target lost: {comp.reason}",
        constraints=comp.constraints,
        labels=comp.labels,
        points={k: tuple(float(x) for x in v[:2]) for k, v in kp.points.items()},
        lines={k: tuple(float(x) for x in v) for k, v in kp.lines.items()},
        segments=tuple(
            (name, tuple(float(x) for x in a[:2]), tuple(float(x) for x in b[:2]))
            for name, a, b in kp.segments
        ),
        error_px=comp.error_px if found else None,
        image_shape=comp.image_shape,
    )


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
    state = ComposerState(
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
