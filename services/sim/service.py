"""The sim service: N simulated robots on the bus, each a :class:`~services.sim.robot.SimRobot`
(the plant of the in-process harness: physics, eye-in-hand camera, grasp judge, verdict).

Bus wiring:

* lockstep (the default): publishes ``promptservo/robots/<robot>/joints`` at ``--rate`` and
  ``.../camera`` at ``--rate`` while the robot has no task or no command came for
  ``--keepalive`` seconds; during a task a frame (and joint state, same ``frame_id``) is
  published right after each applied command, which advances the physics one
  ``--control-period``, so the pipeline runs in lockstep with the physics as the in-process
  loop does;
* free-running (``--camera-rate HZ``): the physics follows the wall clock, a command only
  sets the joint targets it moves to, and the camera frame and joint state of every robot with
  a task go out at HZ whatever the servo does, as a real robot's camera would (robots without
  a task at ``--rate``); each stage takes the newest input, and the servo pairs a frame's
  constraints with that frame's joint state;
* subscribes ``.../command`` (FIFO: every command applied, in order), ``.../task`` (each task
  starts an episode; see :mod:`services.sim.robot`), ``.../status`` (the servo's verdict ends
  the recording), ``.../constraints`` (video frames and the error plot: what the servo
  received) and ``.../mask`` (to tint those frames);
* answers ``promptservo/oracle/<robot>`` with ground-truth masks of the prompt's referent;
* liveliness ``promptservo/alive/sim/<instance>``; the robot ids are ``robot-0`` ..
  ``robot-{N-1}``, robot ``i`` over the scene ``seed:S+i`` (or the scene file for all).

Each task's video (``video.mp4``), error plot (``error.png``) and ``report.json`` (the sim's
grasp verdict, the servo's last status) go to ``--out/<robot>/<task id>/``.
"""

from __future__ import annotations

import argparse
import logging
import threading
import time
from collections.abc import Sequence
from pathlib import Path

from services.bus import keys
from services.bus.messages import (
    Constraints,
    FrameCounter,
    JointCommand,
    MaskFrame,
    SegmentReply,
    SegmentRequest,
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
from services.bus.session import BusSettings, add_bus_arguments

__all__ = [
    "SERVICE",
    "SimMetrics",
    "add_arguments",
    "main",
    "robot_ids",
    "run",
    "scene_spec",
    "serve",
]

SERVICE = "sim"
log = logging.getLogger("promptservo.sim")


def robot_ids(n: int) -> list[str]:
    """``robot-0`` .. ``robot-{n-1}``."""
    return [f"robot-{i}" for i in range(n)]


def scene_spec(scene: str, index: int) -> str:
    """Robot ``index``'s scene: ``seed:S`` -> ``seed:S+index``; a file is shared by all."""
    if scene.startswith("seed:") and scene[5:].isdigit():
        return f"seed:{int(scene[5:]) + index}"
    return scene


STEP_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0)


class SimMetrics:
    """The sim's Prometheus metrics (listed in docs/architecture.md, "Metrics and logs")."""

    def __init__(self, instance: str) -> None:
        m = self.base = ServiceMetrics(SERVICE, instance)
        self.frames_out = m.counter(
            "promptservo_frames_out_total", "camera frames published", ["robot"]
        )
        self.joints_out = m.counter(
            "promptservo_joint_states_out_total", "joint states published", ["robot"]
        )
        self.commands_in = m.counter(
            "promptservo_commands_in_total",
            "joint commands received and applied, by kind: move, hold, gripper",
            ["robot", "kind"],
        )
        self.steps = m.counter(
            "promptservo_physics_steps_total",
            "commands that advanced the physics (one control period each; rate() is the "
            "physics step rate)",
            ["robot"],
        )
        self.sim_seconds = m.counter(
            "promptservo_sim_seconds_total", "simulated time advanced", ["robot"]
        )
        self.step_seconds = m.histogram(
            "promptservo_physics_step_seconds",
            "wall time to simulate one command's control period",
            buckets=STEP_BUCKETS,
        )
        self.outcomes = m.counter(
            "promptservo_grasp_outcomes_total",
            "tasks the sim judged at their end, by result: success or the failure code",
            ["result"],
        )
        self.outcomes.labels("success")

    def on_command(self, cmd: JointCommand, sim_s: float, wall_s: float) -> None:
        """One applied command that advanced the physics by ``sim_s`` in ``wall_s``."""
        kind = "gripper" if cmd.gripper != "none" else "hold" if cmd.hold else "move"
        self.commands_in.labels(cmd.robot, kind).inc()
        if sim_s > 0:
            self.steps.labels(cmd.robot).inc()
            self.sim_seconds.labels(cmd.robot).inc(sim_s)
            self.step_seconds.observe(wall_s)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--instance", default=None, help="instance id (default: sim-HOST-PID)")
    parser.add_argument("--robots", type=int, default=1, help="number of robots (1)")
    parser.add_argument(
        "--scene", default="seed:0", help="seed:S (robot i gets seed S+i) or a scene JSON file"
    )
    parser.add_argument(
        "--rate", type=float, default=10.0, help="joint-state (and idle camera) rate, Hz (10)"
    )
    parser.add_argument(
        "--keepalive",
        type=float,
        default=1.0,
        metavar="S",
        help="during a task, re-publish the camera when no command came for this long (1 s)",
    )
    parser.add_argument(
        "--camera-rate",
        type=float,
        default=0.0,
        metavar="HZ",
        help="free-running: the physics runs on the wall clock, commands take effect when they "
        "arrive and the camera (with the joint state) of every robot with a task publishes at "
        "HZ whatever the servo does, as a real robot's would (idle robots: at --rate); run the "
        "servo with --settle probing. 0: lockstep, one --control-period of physics and one "
        "frame per command, as `sim run` does (0)",
    )
    parser.add_argument(
        "--control-period",
        type=float,
        default=0.3,
        metavar="S",
        help="simulated seconds per joint command, as in `sim run` (0.3)",
    )
    parser.add_argument(
        "--noise", type=float, default=0.0, help="camera sensor noise sigma (0..1 units; 0)"
    )
    parser.add_argument(
        "--exact-render",
        action="store_true",
        help="draw every camera frame from scratch (7-15 ms) instead of cutting it from the "
        "table plane baked once per arrangement of the objects (about 1 ms)",
    )
    parser.add_argument(
        "--camera-encoding",
        choices=("raw", "png"),
        default="raw",
        help="wire codec of camera frames (raw: fastest on one host; png: smaller)",
    )
    parser.add_argument(
        "--out",
        default="runs/sim",
        metavar="DIR",
        help="per-task video, plot and report go to DIR/<robot>/<task> (runs/sim)",
    )
    parser.add_argument("--no-video", action="store_true", help="write plots and reports only")
    parser.add_argument("--log-level", default="INFO", help="logging level (INFO)")
    add_bus_arguments(parser)
    add_observability_arguments(parser)


def run(args: argparse.Namespace, stop: threading.Event) -> int:
    from services.bus.keys import oracle_key
    from services.bus.runtime import (
        FifoSubscriber,
        LatestSubscriber,
        MessagePublisher,
        Responder,
        declare_liveliness,
        declare_publisher,
        default_instance_id,
        local_service_info,
        serve_info,
    )
    from services.bus.session import open_session
    from services.sim.episode import LoopConfig
    from services.sim.guard import check_command
    from services.sim.robot import SimRobot
    from services.sim.scenes import load_grasp_scene
    from services.world.scene import SceneError

    if args.robots < 1:
        raise SystemExit("sim: --robots must be >= 1")
    if args.rate <= 0:
        raise SystemExit("sim: --rate must be > 0 Hz")
    if not 0 <= args.camera_rate <= 240:
        raise SystemExit("sim: --camera-rate must be in [0, 240] Hz (0: lockstep)")
    free = args.camera_rate > 0
    settings = BusSettings.from_args(args)
    instance = args.instance or default_instance_id(SERVICE)
    obs = ObservabilitySettings.from_args(args)
    metrics = SimMetrics(instance)
    out = Path(args.out)
    config = LoopConfig(
        control_period=args.control_period,
        noise_sigma=args.noise,
        exact_render=args.exact_render,
    )
    robots: dict[str, SimRobot] = {}
    for i, rid in enumerate(robot_ids(args.robots)):
        spec = scene_spec(args.scene, i)
        try:
            gscene = load_grasp_scene(spec, config.geometry)
        except SceneError as exc:
            raise SystemExit(f"sim: {rid}: {exc}") from None
        robots[rid] = SimRobot(rid, gscene, config, out, video=not args.no_video)
        log.info("%s: scene %s: %s", rid, gscene.source, gscene.describe(), extra=log_ids(rid))

    session = open_session(settings)
    counter = FrameCounter()
    cams: dict[str, MessagePublisher] = {}
    joints: dict[str, MessagePublisher] = {}
    for rid in robots:
        cams[rid] = declare_publisher(session, rid, "camera")
        joints[rid] = declare_publisher(session, rid, "joints")
    commands = FifoSubscriber(session, keys.all_robots_key("command"), JointCommand, capacity=1024)
    tasks = FifoSubscriber(session, keys.all_robots_key("task"), TaskSpec)
    statuses = FifoSubscriber(session, keys.all_robots_key("status"), TaskStatus, capacity=1024)
    masks = LatestSubscriber(session, keys.all_robots_key("mask"), MaskFrame, capacity=64)
    constraints = FifoSubscriber(
        session, keys.all_robots_key("constraints"), Constraints, capacity=1024
    )
    last_masks: dict[str, MaskFrame] = {}  # per robot, to tint the video under its constraints
    failures = metrics.base.failures  # one bad message costs itself, never the loop
    failures.watch(commands, tasks, statuses, masks, constraints)
    lock = threading.Lock()  # the oracle answers from its own threads

    def oracle(rid: str):  # type: ignore[no-untyped-def]
        def answer(req: SegmentRequest | None) -> SegmentReply:
            assert req is not None
            t0 = time.perf_counter()
            with lock:
                mask = robots[rid].oracle_mask(req.frame_id, req.prompt)
            return SegmentReply(
                robot=rid,
                frame_id=counter(),
                request_frame_id=req.frame_id,
                prob=mask,
                prompt=req.prompt,
                segmenter=instance,
                latency_ms=(time.perf_counter() - t0) * 1e3,
                encoding="raw",
            )

        return answer

    responders = [
        Responder(session, oracle_key(rid), SegmentRequest, oracle(rid)) for rid in robots
    ]
    info = serve_info(
        session,
        local_service_info(
            SERVICE,
            instance,
            robots=tuple(robots),
            details={
                "scene": args.scene,
                "out": str(out),
                "clock": "wall" if free else "lockstep",
                "camera_rate_hz": args.camera_rate if free else None,
            },
            # the servo clamps its commands to these, as the in-process loop does
            joint_limits={
                rid: (
                    tuple(float(v) for v in config.geometry.lower),
                    tuple(float(v) for v in config.geometry.upper),
                )
                for rid in robots
            },
        ),
    )
    token = declare_liveliness(session, SERVICE, instance)
    clock = f"free-running, cameras at {args.camera_rate:g} Hz" if free else "lockstep"
    log.info("sim %s up with %s, %s (%s)", instance, ", ".join(robots), clock, settings.describe())
    period_ns = int(1e9 / (args.camera_rate if free else args.rate))
    idle_period_ns = int(1e9 / args.rate)
    wall_last = time.monotonic()
    keepalive_ns = int(args.keepalive * 1e9)
    next_due = dict.fromkeys(robots, 0)
    last_cmd: dict[str, int] = dict.fromkeys(robots, 0)
    seen_tasks: dict[str, None] = {}
    ended: dict[str, None] = {}
    """Tasks whose end (a terminal status or a cancel) the sim has seen, begun or not: a task
    may end before the sim starts it (the sim can be busy closing the last task's video), and
    its start, read later, must then not begin an episode that nothing would ever end."""

    def remember(seen: dict[str, None], task_id: str, limit: int = 4096) -> None:
        seen[task_id] = None
        while len(seen) > limit:
            seen.pop(next(iter(seen)))

    def end_run(robot: SimRobot, why: str) -> None:
        run = robot.run
        assert run is not None
        try:
            with lock:
                robot.finish(None)
        except Exception:
            log.exception("%s: closing the recording of task %s failed", robot.robot,
                          run.task_id, extra=log_ids(robot.robot, run.task_id))  # fmt: skip
            robot.run = None
        log.info("%s: task %s ended without the servo's verdict: %s", robot.robot, run.task_id,
                 why, extra=log_ids(robot.robot, run.task_id))  # fmt: skip

    def publish(rid: str, camera: bool) -> None:
        fid = counter()
        now = time.time_ns()
        with lock:
            robot = robots[rid]
            if camera:  # a frame and its joint state share the frame id and the state's stamp
                frame = robot.camera_frame(fid, args.camera_encoding)
                js = robot.joint_state(fid, frame.stamp_ns)
            else:
                frame, js = None, robot.joint_state(fid, now)
        joints[rid].put(js)
        metrics.joints_out.labels(rid).inc()
        if frame is not None:
            cams[rid].put(frame)
            metrics.frames_out.labels(rid).inc()

    exporter = None
    try:
        exporter = start_metrics(metrics.base, obs)
        while not stop.is_set():
            busy = False
            if free:  # the physics follows the wall clock (a stall of the loop: at most 0.1 s)
                wall_now = time.monotonic()
                dt, wall_last = min(wall_now - wall_last, 0.1), wall_now
                with lock:
                    for robot in robots.values():
                        robot.advance(dt)
            while (spec := tasks.try_recv()) is not None:
                busy = True
                robot = robots.get(spec.robot)
                if robot is None:
                    continue
                if spec.action == "cancel":
                    remember(ended, spec.task_id)
                    if robot.run is not None and robot.run.task_id == spec.task_id:
                        end_run(robot, f"task {spec.task_id} cancelled")
                    continue
                if spec.task_id in seen_tasks or spec.task_id in ended:
                    continue  # a duplicate (the gateway re-sends), or a task already over
                remember(seen_tasks, spec.task_id)
                if robot.run is not None:
                    # the gateway starts one task per robot at a time: a new one means the
                    # old one is over, whether or not its end reached the sim
                    end_run(robot, f"task {spec.task_id} supersedes it")
                with failures.guard("task", f"task {spec.task_id} of {spec.robot}"):
                    with lock:
                        note = robot.begin_task(
                            spec.task_id, spec.prompt, spec.grasp, tuple(spec.constraints)
                        )
                    last_cmd[spec.robot] = 0
                    log.info("%s task %s %r: %s", spec.robot, spec.task_id, spec.prompt, note,
                             extra=log_ids(spec.robot, spec.task_id))  # fmt: skip
                    publish(spec.robot, camera=True)
                    next_due[spec.robot] = time.time_ns() + period_ns
            # every queued command first, then one frame per robot that moved: a frame published
            # between two queued commands would show a state older than the second one
            moved: dict[str, None] = {}
            while (cmd := commands.try_recv()) is not None:
                busy = True
                robot = robots.get(cmd.robot)
                if robot is None:
                    continue
                refusal = check_command(cmd, config.geometry.lower, config.geometry.upper)
                if refusal is not None:  # not applied: the robot keeps its last target
                    failures.refused("command", f"{cmd.robot}: {refusal}")
                    continue
                note = None
                with failures.guard("command", f"command {cmd.frame_id} of {cmd.robot}"), lock:
                    sim_t0, wall_t0 = robot.physics.time, time.perf_counter()
                    note = robot.apply(cmd, advance=not free)
                    sim_s = robot.physics.time - sim_t0
                    metrics.on_command(cmd, sim_s, time.perf_counter() - wall_t0)
                if note:
                    log.info("%s: %s", cmd.robot, note, extra=log_ids(cmd.robot, cmd.task_id))
                last_cmd[cmd.robot] = time.time_ns()
                if not free:  # free-running, the camera keeps its own rate
                    moved[cmd.robot] = None
            for rid in moved:
                with failures.guard("camera", f"frame of {rid}"):
                    publish(rid, camera=True)
                next_due[rid] = time.time_ns() + period_ns
            while (mask := masks.try_recv()) is not None:
                last_masks[mask.robot] = mask
            while (cons := constraints.try_recv()) is not None:
                robot = robots.get(cons.robot)
                if robot is None:
                    continue
                m = last_masks.get(cons.robot)
                prob = (
                    m.prob if m is not None and m.source_frame_id == cons.source_frame_id else None
                )
                try:
                    with lock:
                        robot.on_constraints(cons, prob)
                except Exception:
                    log.exception("%s: recording constraints failed", cons.robot,
                                  extra=log_ids(cons.robot, cons.task_id))  # fmt: skip
            while (st := statuses.try_recv()) is not None:
                robot = robots.get(st.robot)
                if robot is None:
                    continue
                if st.terminal:  # even for a task not begun yet: its start must not begin it
                    remember(ended, st.task_id)
                try:
                    with lock:
                        report = robot.finish(st) if robot.on_status(st) else None
                except Exception:  # a recording failure must not stop the robot
                    log.exception("%s: recording task %s failed", st.robot, st.task_id,
                                  extra=log_ids(st.robot, st.task_id))  # fmt: skip
                    robot.run = None
                    continue
                if report is not None:
                    metrics.outcomes.labels(
                        "success" if report["success"] else str(report.get("failure") or "unknown")
                    ).inc()
                    verdict = "success" if report["success"] else f"failed ({report['failure']})"
                    verdict += {
                        True: ", the object the prompt meant",
                        False: ", not the object the prompt meant",
                    }.get(report["correct"], ", referent unknown")
                    where = ", ".join(f"{k} {v}" for k, v in report["files"].items())
                    log.info("%s task %s: %s: %s; %s", st.robot, st.task_id, verdict,
                             report["reason"], where or "no files",
                             extra=log_ids(st.robot, st.task_id))  # fmt: skip
            now = time.time_ns()
            for rid, robot in robots.items():
                if now < next_due[rid]:
                    continue
                # free-running, a robot without a task streams at --rate: N idle robots on one
                # host would otherwise send N camera streams at --camera-rate for nothing
                idle_free = free and robot.run is None
                next_due[rid] = now + (idle_period_ns if idle_free else period_ns)
                idle = free or robot.run is None or now - last_cmd[rid] > keepalive_ns
                with failures.guard("camera", f"frame of {rid}"):
                    publish(rid, camera=idle)
            if not busy:
                stop.wait(0.001)
    finally:
        log.info("sim %s stopping", instance)
        if exporter is not None:
            exporter.close()
        token.undeclare()
        for robot in robots.values():
            if robot.run is not None:
                try:
                    with lock:
                        robot.finish(None)
                except Exception:
                    log.exception("%s: closing the recording failed", robot.robot,
                                  extra=log_ids(robot.robot))  # fmt: skip
        for closable in (commands, tasks, statuses, masks, constraints, info, *responders):
            closable.close()
        for pub in (*cams.values(), *joints.values()):
            pub.close()
        session.close()
    return 0


def serve(args: argparse.Namespace) -> int:
    """Entry point of ``promptservo sim``: logging, signals, run."""
    from services.bus.runtime import default_instance_id, install_signal_handlers

    args.instance = args.instance or default_instance_id(SERVICE)
    configure_logging_from_args(SERVICE, args.instance, args)
    return run(args, install_signal_handlers())  # type: ignore[arg-type]


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m services.sim",
        description="simulated robots on the bus (camera frames, joint states, commands)",
    )
    add_arguments(parser)
    return serve(parser.parse_args(argv))
