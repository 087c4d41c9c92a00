"""The segmenter service: camera frames of robots with an active task -> masks, with that
task's prompt, the newest frame of each owned robot batched into one forward pass.

Bus wiring:

* subscribes ``promptservo/robots/*/task`` and ``.../status`` (FIFO): which robots have an
  active task, and its prompt (a task ends on cancel or on a terminal status);
* watches ``promptservo/alive/segmenter/*``: the live instances. Each robot with an active task
  is owned by one of them, by rendezvous hashing (:func:`~services.bus.runtime.rendezvous_owner`)
  over the live set, computed by every instance alike with no coordination; when an instance
  dies its liveliness token goes, and the survivors take over its robots at their next loop;
* subscribes ``promptservo/robots/<robot>/camera`` only for owned robots, each a newest-wins
  ring of one, so a slow model always segments the freshest frame;
* publishes ``promptservo/robots/<robot>/mask``; liveliness ``promptservo/alive/segmenter/<id>``;
* answers ``promptservo/info/segmenter/<id>`` with the robots it serves and the tasks it knows,
  which an instance started later adopts, so it can take its share of robots at once;
* answers ``promptservo/segment/<id>`` (:class:`~services.bus.messages.SegmentRequest`, the
  gateway's ``POST /v1/segment``) with the mask of one uploaded image, from the responder's
  own thread, sharing the model with the main loop under a lock (:func:`serve_segment`).

``--oracle`` replaces the model with the simulator's ground truth
(the sim answers :func:`services.bus.keys.oracle_key`), for debugging the pipeline and
the controller only.

"""

from __future__ import annotations

import argparse
import logging
import os
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import zenoh

from services.bus import keys
from services.bus.messages import (
    CameraFrame,
    ContractError,
    FrameCounter,
    SegmentReply,
    SegmentRequest,
    ServiceInfo,
    TaskSpec,
    TaskStatus,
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
    LatestSubscriber,
    LivelinessWatcher,
    MessagePublisher,
    Responder,
    ShutdownFlag,
    declare_liveliness,
    declare_publisher,
    default_instance_id,
    install_signal_handlers,
    local_service_info,
    query_info,
    rendezvous_owner,
    request,
)
from services.bus.session import BusSettings, add_bus_arguments, open_session
from services.segmenter.masks import Presence, mask_frame, predict_judged, presence_fields

__all__ = [
    "SERVICE",
    "ActiveTasks",
    "SegmenterMetrics",
    "add_arguments",
    "main",
    "owned_robots",
    "run",
    "serve",
    "serve_segment",
]

SERVICE = "segmenter"
log = logging.getLogger("promptservo.segmenter")

Predictions = tuple[list[np.ndarray], list[Presence | None]]
"""Float32 probability maps in [0, 1], one per frame, and each prompt's presence judgement
(None where the model has no presence head, and for the oracle)."""
Predictor = Callable[[list[CameraFrame], list[str]], Predictions]
"""Frames + prompts -> :data:`Predictions`."""


@dataclass(frozen=True)
class Active:
    task_id: str
    prompt: str


class ActiveTasks:
    """Robot -> its active task, from TaskSpec and TaskStatus messages (idempotent).

    A task that arrives for a robot whose task has not ended here yet waits behind it: the
    last task's end (its terminal status) and the next task's start travel on different keys,
    so the start may be read first, and a robot runs one task at a time (the servo refuses a
    second; its refusal ends the waiting one here too). A live status of another task on the
    robot ends the active one: its end was missed (a segmenter cut off from the bus meanwhile),
    and segmenting it on would feed the servo masks of a task it no longer runs.

    Thread-safe: the service thread updates it, the info responder reads :meth:`snapshot`.
    """

    def __init__(self, remember: int = 1024) -> None:
        self._active: dict[str, Active] = {}
        self._waiting: dict[str, dict[str, Active]] = {}
        """Robot -> the tasks that arrived while it had one, oldest first."""
        self._ended: dict[str, None] = {}
        self._remember = remember
        self._lock = threading.Lock()

    def snapshot(self) -> dict[str, tuple[str, str]]:
        """``robot -> (task_id, prompt)``: what this instance serves, for a newcomer
        (``ServiceInfo.active_tasks``)."""
        with self._lock:
            return {r: (a.task_id, a.prompt) for r, a in self._active.items()}

    def adopt(self, snapshot: Mapping[str, tuple[str, str]]) -> int:
        """Take over a peer's :meth:`snapshot` (robots not known here); returns how many."""
        n = 0
        with self._lock:
            for robot, (tid, prompt) in snapshot.items():
                if robot not in self._active and tid not in self._ended:
                    self._active[robot] = Active(tid, prompt)
                    n += 1
        return n

    def _forget(self, task_id: str) -> None:
        with self._lock:
            self._forget_locked(task_id)

    def _forget_locked(self, task_id: str) -> None:
        self._ended[task_id] = None
        while len(self._ended) > self._remember:
            self._ended.pop(next(iter(self._ended)))
        for queue in self._waiting.values():
            queue.pop(task_id, None)
        for robot, act in list(self._active.items()):
            if act.task_id == task_id:
                del self._active[robot]
                queue = self._waiting.get(robot)
                if queue:  # the next task of this robot starts here now
                    tid = next(iter(queue))
                    self._active[robot] = queue.pop(tid)
                if not queue:
                    self._waiting.pop(robot, None)

    def on_task(self, spec: TaskSpec) -> None:
        if spec.action == "cancel":
            self._forget(spec.task_id)
            return
        with self._lock:
            if spec.task_id in self._ended:
                return
            act = self._active.get(spec.robot)
            if act is None:
                self._active[spec.robot] = Active(spec.task_id, spec.prompt)
            elif act.task_id != spec.task_id:
                queue = self._waiting.setdefault(spec.robot, {})
                queue.setdefault(spec.task_id, Active(spec.task_id, spec.prompt))
                while len(queue) > 16:  # a robot's backlog of starts never ended: keep the last
                    queue.pop(next(iter(queue)))

    def on_status(self, status: TaskStatus) -> None:
        if status.terminal:
            self._forget(status.task_id)
            return
        with self._lock:
            act = self._active.get(status.robot)
            if act is not None and act.task_id != status.task_id:
                # only the servo publishes statuses and it runs one task per robot at a time: a
                # live status of another task means this one ended while its end did not reach
                # here (this segmenter was cut off), so the next task starts here now
                self._forget_locked(act.task_id)

    def get(self, robot: str) -> Active | None:
        with self._lock:
            return self._active.get(robot)

    @property
    def robots(self) -> list[str]:
        with self._lock:
            return sorted(self._active)


def owned_robots(robots: Sequence[str], instances: frozenset[str], me: str) -> list[str]:
    """The robots this instance serves among ``robots``, given the live ``instances``."""
    live = instances | {me}
    return [r for r in robots if rendezvous_owner(r, live) == me]


BATCH_BUCKETS = (1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 64)


class SegmenterMetrics:
    """The segmenter's Prometheus metrics (listed in docs/architecture.md, "Metrics and logs")."""

    def __init__(self, instance: str) -> None:
        m = self.base = ServiceMetrics(SERVICE, instance)
        self.frames_in = m.counter(
            "promptservo_frames_in_total", "camera frames taken into a forward pass", ["robot"]
        )
        self.masks_out = m.counter("promptservo_masks_out_total", "masks published", ["robot"])
        self.failures = m.counter(
            "promptservo_segmentation_failures_total",
            "forward passes that failed (their frames are dropped)",
        )
        self.batch_size = m.histogram(
            "promptservo_segmentation_batch_size", "frames per forward pass", buckets=BATCH_BUCKETS
        )
        self.seconds = m.histogram(
            "promptservo_segmentation_seconds", "wall time of one forward pass (one batch)"
        )
        self.latency = m.histogram(
            "promptservo_mask_latency_seconds",
            "camera frame stamp to its mask published (the wait for the model included)",
        )
        self.robots = m.gauge(
            "promptservo_robots_assigned", "robots this instance segments (its rendezvous share)"
        )
        self.tasks = m.gauge(
            "promptservo_active_tasks", "robots with an active task that this instance knows of"
        )


def model_predictor(checkpoint: str | None, device: str, batch_size: int) -> Predictor:
    """The CLIPUNetr model as a predictor (imports torch here, not at module import)."""
    from services.segmenter.inference import Segmenter, default_model_dir

    path = checkpoint or str(default_model_dir())
    if not os.path.isdir(path):
        raise SystemExit(
            f"segmenter: no model at {path}: train one (see the README) or pass --checkpoint DIR "
            "(or --oracle to debug the pipeline with the simulator's ground truth)"
        )
    seg = Segmenter.load(path, device=device, batch_size=batch_size)
    log.info("model %s loaded on %s (input %s)", path, device, seg.size)

    def predict(frames: list[CameraFrame], prompts: list[str]) -> Predictions:
        return predict_judged(seg, [f.image for f in frames], prompts)

    return predict


def oracle_predictor(session: object, timeout: float = 2.0) -> Predictor:
    """Ground truth from the simulator, one request per frame (on
    :func:`services.bus.keys.oracle_key`, which the sim answers)."""
    from services.bus.keys import oracle_key

    def predict(frames: list[CameraFrame], prompts: list[str]) -> Predictions:
        out = []
        for f, p in zip(frames, prompts, strict=True):
            req = SegmentRequest(
                robot=f.robot,
                frame_id=f.frame_id,
                stamp_ns=f.stamp_ns,
                image=f.image,
                prompt=p,
                encoding="raw",
            )
            reply = request(session, oracle_key(f.robot), req, SegmentReply, timeout)  # type: ignore[arg-type]
            out.append(reply.prob.astype(np.float32) / 255.0)
        return out, [None] * len(out)

    return predict


def serialised(predictor: Predictor) -> Predictor:
    """``predictor`` behind a lock: the main loop and the segment responder run in two threads
    and a model (its text-embedding cache, a CUDA stream) is not safe to call from both."""
    lock = threading.Lock()

    def predict(frames: list[CameraFrame], prompts: list[str]) -> Predictions:
        with lock:
            return predictor(frames, prompts)

    return predict


def answer_segment(
    req: SegmentRequest, predictor: Predictor, instance: str, frame_id: int, *, oracle: bool
) -> SegmentReply:
    """The reply to one :class:`SegmentRequest`: the mask at the image's size, x 255."""
    if oracle:
        raise ContractError(
            f"segmenter {instance} runs with --oracle (the simulator's ground truth of its own "
            "frames): it cannot segment an uploaded image; ask a segmenter that runs a model"
        )
    t0 = time.perf_counter()
    frame = CameraFrame(
        robot=req.robot or "segment", frame_id=req.frame_id, stamp_ns=req.stamp_ns, image=req.image
    )
    (prob,), (presence,) = predictor([frame], [req.prompt])
    if prob.shape != req.image.shape[:2]:
        raise ContractError(f"the model made a {prob.shape} map for a {req.image.shape} image")
    return SegmentReply(
        robot=req.robot,
        frame_id=frame_id,
        request_frame_id=req.frame_id,
        prob=np.clip(np.rint(prob * 255.0), 0, 255).astype(np.uint8),
        prompt=req.prompt,
        segmenter=instance,
        latency_ms=(time.perf_counter() - t0) * 1e3,
        encoding=req.encoding,
        **presence_fields(presence),
    )


def serve_segment(
    session: zenoh.Session,
    instance: str,
    predictor: Predictor,
    *,
    oracle: bool = False,
    frame_ids: FrameCounter | None = None,
) -> Responder:
    """Answer one-off segmentation on ``promptservo/segment/<instance>``; close it to stop.

    The :class:`Responder` works in its own thread (queries wait in its channel, never in a
    Zenoh callback); pass a :func:`serialised` predictor when the main loop uses it too.
    """
    counter = frame_ids if frame_ids is not None else FrameCounter()

    def answer(req: SegmentRequest | None) -> SegmentReply:
        assert req is not None  # the Responder decodes a SegmentRequest or refuses the query
        return answer_segment(req, predictor, instance, counter(), oracle=oracle)

    return Responder(session, keys.segment_key(instance), SegmentRequest, answer)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--instance", default=None, help="instance id (default: segmenter-HOST-PID)"
    )
    parser.add_argument(
        "--checkpoint",
        default=None,
        metavar="DIR",
        help="model folder (default: $PROMPTSERVO_MODEL or models/tabletop-tiny)",
    )
    parser.add_argument("--device", default="cpu", help="torch device: cpu, cuda, cuda:1 (cpu)")
    parser.add_argument(
        "--batch-size", type=int, default=8, help="most frames per forward pass (8)"
    )
    parser.add_argument(
        "--oracle",
        action="store_true",
        help="debug mode: ask the simulator for ground-truth masks instead of running a model",
    )
    parser.add_argument(
        "--mask-encoding",
        choices=("raw", "png"),
        default="raw",
        help="wire codec of the masks (raw: fastest on one host; png: ~10x smaller)",
    )
    parser.add_argument("--log-level", default="INFO", help="logging level (INFO)")
    add_bus_arguments(parser)
    add_observability_arguments(parser)


def run(args: argparse.Namespace, stop: ShutdownFlag | threading.Event) -> int:
    settings = BusSettings.from_args(args)
    instance = args.instance or default_instance_id(SERVICE)
    obs = ObservabilitySettings.from_args(args)
    metrics = SegmenterMetrics(instance)
    session = open_session(settings)
    predictor = (
        oracle_predictor(session)
        if args.oracle
        else model_predictor(args.checkpoint, args.device, args.batch_size)
    )
    predictor = serialised(predictor)  # shared with the segment responder's thread
    table = ActiveTasks()
    counter = FrameCounter()
    tasks = FifoSubscriber(session, keys.all_robots_key("task"), TaskSpec)
    statuses = FifoSubscriber(session, keys.all_robots_key("status"), TaskStatus)
    watcher = LivelinessWatcher(session, SERVICE)
    failures = metrics.base.failures  # one bad message costs itself, never the loop
    failures.watch(tasks, statuses)
    cameras: dict[str, LatestSubscriber[CameraFrame]] = {}
    pubs: dict[str, MessagePublisher] = {}
    # A newcomer learns the tasks already running from its peers' info (subscribed to tasks
    # and statuses first, so nothing that ends meanwhile is missed): without them it could own
    # a robot by hashing whose task it never saw, and nobody would segment that robot.
    adopted = 0
    for peer in query_info(session, SERVICE, timeout=1.0):
        if peer.instance != instance:
            adopted += table.adopt(peer.active_tasks)
    if adopted:
        log.info("adopted %d running task(s) from the live segmenters", adopted)
    owned: list[str] = []
    metrics.robots.set_function(lambda: len(owned))  # read at scrape time
    metrics.tasks.set_function(lambda: len(table.robots))
    started = time.time_ns()

    def describe(_: object) -> ServiceInfo:
        return local_service_info(
            SERVICE,
            instance,
            started_ns=started,
            robots=tuple(owned),
            details={"oracle": bool(args.oracle), "device": args.device},
            active_tasks=table.snapshot(),
        )

    info = Responder(session, keys.info_key(SERVICE, instance), None, describe)
    one_off = serve_segment(session, instance, predictor, oracle=args.oracle, frame_ids=counter)
    token = declare_liveliness(session, SERVICE, instance)
    mode = "oracle (simulator ground truth)" if args.oracle else f"model on {args.device}"
    log.info("segmenter %s up, %s (%s)", instance, mode, settings.describe())
    segmented = 0
    exporter = None
    try:
        exporter = start_metrics(metrics.base, obs)
        while not stop.is_set():
            while (spec := tasks.try_recv()) is not None:
                with failures.guard("task", f"task {spec.task_id} of {spec.robot}"):
                    table.on_task(spec)
            while (st := statuses.try_recv()) is not None:
                with failures.guard("status", f"status of {st.task_id} on {st.robot}"):
                    table.on_status(st)
            now_owned = owned_robots(table.robots, watcher.instances, instance)
            if now_owned != owned:
                log.info(
                    "serving robots %s (live segmenters: %s)",
                    now_owned or "none",
                    ", ".join(sorted(watcher.instances | {instance})),
                )
                owned = now_owned
            for robot in list(cameras):
                if robot not in owned:
                    cameras.pop(robot).close()
                    log.info("%s: no longer segmented here", robot, extra=log_ids(robot))
            for robot in owned:
                if robot not in cameras:
                    cameras[robot] = LatestSubscriber(session, keys.camera_key(robot), CameraFrame)
                    failures.watch(cameras[robot])
                    if (act := table.get(robot)) is not None:
                        log.info("%s task %s: segmenting %r", robot, act.task_id, act.prompt,
                                 extra=log_ids(robot, act.task_id))  # fmt: skip
            frames: list[CameraFrame] = []
            prompts: list[str] = []
            tids: list[str] = []
            for robot, sub in cameras.items():
                frame = sub.try_recv()
                act = table.get(robot)
                if frame is not None and act is not None:
                    frames.append(frame)
                    prompts.append(act.prompt)
                    tids.append(act.task_id)
            if not frames:
                stop.wait(0.002)
                continue
            for frame in frames:
                metrics.frames_in.labels(frame.robot).inc()
            metrics.batch_size.observe(len(frames))
            t0 = time.perf_counter()
            try:
                probs, judged = predictor(frames, prompts)
            except Exception as exc:  # a refused oracle request, a CUDA error: log, go on
                metrics.failures.inc()
                log.warning("segmentation of %d frames failed: %s", len(frames), exc)
                stop.wait(0.1)
                continue
            infer_s = time.perf_counter() - t0
            metrics.seconds.observe(infer_s)
            done_ns = time.time_ns()
            for frame, prompt, tid, prob, presence in zip(
                frames, prompts, tids, probs, judged, strict=True
            ):
                pub = pubs.get(frame.robot)
                if pub is None:
                    pub = pubs[frame.robot] = declare_publisher(session, frame.robot, "mask")
                with failures.guard("camera", f"mask of {frame.robot} frame {frame.frame_id}"):
                    pub.put(
                        mask_frame(
                            frame,
                            prob,
                            prompt=prompt,
                            segmenter=instance,
                            frame_id=counter(),
                            done_ns=done_ns,
                            task_id=tid,
                            encoding=args.mask_encoding,
                            infer_ms=infer_s * 1e3,
                            batch=len(frames),
                            presence=presence,
                        )
                    )
                segmented += 1
                metrics.masks_out.labels(frame.robot).inc()
                metrics.latency.observe(max(0.0, (done_ns - frame.stamp_ns) / 1e9))
    finally:
        log.info("segmenter %s stopping after %d masks", instance, segmented)
        if exporter is not None:
            exporter.close()
        token.undeclare()
        closables = (tasks, statuses, watcher, info, one_off, *cameras.values(), *pubs.values())
        for closable in closables:
            closable.close()
        session.close()
    return 0


def serve(args: argparse.Namespace) -> int:
    """Entry point of ``promptservo segmenter``: logging, signals, run."""
    args.instance = args.instance or default_instance_id(SERVICE)
    configure_logging_from_args(SERVICE, args.instance, args)
    return run(args, install_signal_handlers())


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m services.segmenter",
        description="segment the camera frames of robots with an active task",
    )
    add_arguments(parser)
    return serve(parser.parse_args(argv))
