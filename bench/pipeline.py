"""Time the distributed closed loop: router, segmenter, composer, servo and sim as separate
processes on this machine (loopback, multicast off), as `promptservo up` runs them.

    python bench/pipeline.py [--duration 20] [--checkpoint DIR | --oracle] [--device cpu]
                             [--robots N] [--json]

A task per robot is sent straight on the bus (no gateway: it is not in the loop) with controller
options that keep it servoing (a tolerance it cannot reach, no give-up rule), so even a model that
does not find the target closes the loop: the servo holds and steps on every frame. Each step
is the whole chain: the sim applies a command, renders the eye-in-hand view and publishes it,
the segmenter segments it, the composer composes it, the servo steps and publishes the next
command.

This process subscribes to the same keys as the services (one more client of the router) and
reports, per step:

* closed-loop rate: joint commands per second within a task, per robot and in total, and the
  step period;
* the segmenter's forward pass as it timed it itself (``MaskFrame.infer_ms``, once per pass)
  and how many robots' frames each pass held (``MaskFrame.batch``), and the step period and
  frame-to-command latency as multiples of it;
* latency camera frame -> joint command: from the frame's ``stamp_ns`` (when the sim reached
  the state it shows, before rendering it) to the command's arrival here, p50 / p95;
* per hop, the bus overhead (producer's stamp just before publishing -> decoded here):
  mask (segmenter -> bus), constraints (composer -> bus), command (servo -> bus), and the
  receive-to-receive time of each hop, which adds the consumer's work (inference, compose,
  control step) to it. A camera frame's stamp is taken before it is rendered, so its hop is
  reported with the render; ``bench/bus.py`` times the camera frame alone on the bus.

The model: ``--checkpoint DIR``, else the shipped ``models/tabletop-tiny`` when it exists,
else a tiny random CLIPUNetr (tabletop-micro backbone) written to a temporary folder; what was
used is printed. It prints what it measured; it asserts nothing. With ``--json`` the last line on
stdout is one JSON object (``steps_per_s``, ``step_period_p50_ms``, ``frame_to_command_p50_ms``,
``segmenter_infer_p50_ms``, the ratios, ``hops_p50_ms`` ...; null where nothing was measured).
"""

from __future__ import annotations

import argparse
import io
import itertools
import json
import math
import re
import socket
import statistics
import sys
import tempfile
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from services.bus import keys  # noqa: E402
from services.bus.messages import (  # noqa: E402
    CameraFrame,
    Constraints,
    JointCommand,
    MaskFrame,
    TaskSpec,
    TaskStatus,
)
from services.bus.runtime import FifoSubscriber, LivelinessWatcher, publish  # noqa: E402
from services.bus.session import BusSettings, open_session  # noqa: E402
from services.launcher.supervisor import ProcessSpec, Supervisor, port_open  # noqa: E402

PY = sys.executable
KEEP_SERVOING = {
    # a tolerance it cannot reach and no give-up rule: every frame is one more loop step
    "tolerance": 1e-9,
    "max_steps": 1_000_000,
    "max_missing": 1_000_000,
    "stall_steps": 1_000_000,
    "divergence_factor": 1e9,
    "max_reprobes": 1_000_000,
    "jump_threshold": 1e9,
}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def pct(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    v = sorted(values)
    return v[min(len(v) - 1, int(round(q / 100 * (len(v) - 1))))]


def finite(obj: Any) -> Any:
    """``obj`` with every NaN or infinite float as None (JSON has no NaN)."""
    if isinstance(obj, dict):
        return {k: finite(v) for k, v in obj.items()}
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def describe(name: str, ms: list[float]) -> str:
    if not ms:
        return f"  {name:<44} (no samples)"
    return (
        f"  {name:<44} p50 {pct(ms, 50):7.2f} ms   p95 {pct(ms, 95):7.2f} ms   "
        f"mean {statistics.fmean(ms):7.2f} ms   (n={len(ms)})"
    )


def model_choice(args: argparse.Namespace, tmp: Path) -> tuple[list[str], str]:
    if args.oracle:
        return ["--oracle"], "oracle (ground-truth masks from the sim over the bus; no model)"
    if args.checkpoint:
        return ["--checkpoint", args.checkpoint], f"checkpoint {args.checkpoint}"
    from services.segmenter.inference import default_model_dir

    shipped = default_model_dir()
    if (shipped / "config.json").is_file():
        return ["--checkpoint", str(shipped)], f"the shipped model {shipped}"
    import torch

    from services.segmenter.checkpoint import save_checkpoint
    from services.segmenter.model.registry import build_model

    torch.manual_seed(0)
    path = save_checkpoint(build_model("clipunetr", "tabletop-micro"), tmp / "tiny")
    return ["--checkpoint", str(path)], (
        f"a tiny random checkpoint (clipunetr, tabletop-micro backbone) at {path}: the shipped "
        f"model {shipped} does not exist yet"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=20.0, help="seconds of servoing (20)")
    ap.add_argument("--checkpoint", default=None, help="segmenter model folder")
    ap.add_argument("--oracle", action="store_true", help="ground-truth masks, no model")
    ap.add_argument("--device", default="cpu", help="segmenter device (cpu)")
    ap.add_argument("--scene", default="seed:19", help="sim scene; robot i: seed S+i (seed:19)")
    ap.add_argument("--prompt", default="the yellow banana", help="the tasks' prompt")
    ap.add_argument("--camera-encoding", choices=("raw", "png"), default="raw")
    ap.add_argument("--mask-encoding", choices=("raw", "png"), default="raw")
    ap.add_argument(
        "--robots",
        default="1",
        metavar="N[,M...]",
        help="robots in the sim, one task each; several counts (1,4) run one after the other, "
        "with each run's total throughput as a multiple of the first's (1)",
    )
    ap.add_argument(
        "--camera-rate",
        type=float,
        default=0.0,
        metavar="HZ",
        help="free-running sim: cameras at HZ on the wall clock, the servo with --settle probing "
        "(0: the lockstep sim; 0)",
    )
    ap.add_argument(
        "--render",
        default="plane",
        metavar="plane|exact[,...]",
        help="the sim camera's renderer: frames cut from the baked table plane (plane) or drawn "
        "from scratch (exact, the sim's --exact-render); both (plane,exact) run one after the "
        "other (plane)",
    )
    ap.add_argument(
        "--json",
        action="store_true",
        help="print one JSON object of the figures on stdout (the text goes to stderr)",
    )
    ap.add_argument(
        "--grasps",
        type=int,
        default=0,
        metavar="N",
        help="instead of endless servoing: N real grasp tasks, one after another, robot i on "
        "scene seed S+i with that scene's own prompt; prints how many succeeded on the object "
        "the prompt meant (0: off)",
    )
    ap.add_argument(
        "--compare",
        action="store_true",
        help="run the lockstep sim and the free-running one (--camera-rate, else 30 Hz) one "
        "after the other in this process, and print both",
    )
    args = ap.parse_args()
    try:
        counts = [int(v) for v in str(args.robots).split(",")]
    except ValueError:
        ap.error(f"--robots takes robot counts separated by commas, got {args.robots!r}")
    if min(counts) < 1 or args.grasps < 0:
        ap.error("--robots must be >= 1 and --grasps >= 0")
    renders = [v.strip() for v in str(args.render).split(",") if v.strip()]
    if not renders or any(v not in ("plane", "exact") for v in renders):
        ap.error(f"--render takes plane and/or exact, separated by commas, got {args.render!r}")

    def say(text: str) -> None:
        print(text, file=sys.stderr if args.json else sys.stdout, flush=True)

    rates = [0.0, args.camera_rate or 30.0] if args.compare else [args.camera_rate]
    runs: dict[str, dict[str, Any]] = {}
    for render, rate in ((r, c) for r in renders for c in rates):
        first: float | None = None
        for n in counts:
            res = measure(args, rate, n, say, exact_render=render == "exact")
            first = res["steps_per_s"] if first is None else first
            res["throughput_vs_first"] = res["steps_per_s"] / first if first else None
            key = f"{'free' if rate > 0 else 'lockstep'}-{res['robots']}"
            runs[key if len(renders) == 1 else f"{render}-{key}"] = res
            say(f"  total throughput {res['throughput_vs_first']:.2f}x the first run's of this "
                f"clock\n" if len(counts) > 1 and res["throughput_vs_first"] else "")  # fmt: skip
    if args.json:
        out = next(iter(runs.values())) if len(runs) == 1 else runs
        print(json.dumps(finite(out), allow_nan=False))


def measure(
    args: argparse.Namespace,
    camera_rate: float,
    n_robots: int,
    say: Callable[[str], None],
    exact_render: bool = False,
) -> dict[str, Any]:
    """Start the stack (the sim lockstep, or free-running at ``camera_rate``) with ``n_robots``,
    drive it for ``--duration`` s (or ``--grasps`` tasks), stop it; the figures measured."""
    robots = [f"robot-{i}" for i in range(max(n_robots, args.grasps))]
    tmp = Path(tempfile.mkdtemp(prefix="promptservo-bench-"))
    seg_args, model_text = model_choice(args, tmp)
    port = free_port()
    bus = ["--mode", "client", "--connect", f"tcp/127.0.0.1:{port}", "--no-multicast"]
    bus += ["--connect-wait", "15"]
    log = io.StringIO()
    sup = Supervisor(log)
    m = [PY, "-m"]
    sup.start(
        ProcessSpec(
            "router",
            [*m, "services", "router", "--listen", f"tcp/127.0.0.1:{port}", "--no-multicast"],
            ready=lambda: port_open("127.0.0.1", port),
        )
    )
    sup.wait_ready(30)
    session = open_session(
        BusSettings(mode="client", connect=(f"tcp/127.0.0.1:{port}",), multicast=False)
    )
    watchers = {s: LivelinessWatcher(session, s) for s in ("segmenter", "composer", "servo", "sim")}

    def live(service: str):  # type: ignore[no-untyped-def]
        return lambda: bool(watchers[service].instances)

    seg = [*m, "services.segmenter", *seg_args, "--device", args.device]
    sup.start(ProcessSpec("segmenter", [*seg, "--mask-encoding", args.mask_encoding, *bus],
                          ready=live("segmenter")))  # fmt: skip
    sup.start(ProcessSpec("composer", [*m, "services.composer", *bus], ready=live("composer")))
    settle = ["--settle", "probing"] if camera_rate > 0 else []
    sup.start(ProcessSpec("servo", [*m, "services.servo", *settle, *bus], ready=live("servo")))
    sim = [*m, "services.sim", "--scene", args.scene, "--no-video", "--out", str(tmp / "runs"),
           "--robots", str(len(robots)), "--camera-rate", str(camera_rate),
           *(["--exact-render"] if exact_render else [])]  # fmt: skip
    sup.start(ProcessSpec("sim", [*sim, "--camera-encoding", args.camera_encoding, *bus],
                          ready=live("sim")))  # fmt: skip
    try:
        sup.wait_ready(180)
    except Exception:
        say(log.getvalue())
        sup.stop()
        raise

    rx_cam: OrderedDict[int, tuple[int, int]] = OrderedDict()  # frame id -> (stamp, rx)
    rx_mask: dict[int, tuple[int, int]] = {}  # source frame id -> (mask stamp, rx)
    cons_queue: dict[str, list[tuple[int, int, int]]] = {r: [] for r in robots}
    loop_ms: list[float] = []
    infer_ms: list[float] = []  # the segmenter's forward pass, as it timed it (one per batch)
    batches: list[int] = []
    hop = {k: [] for k in ("cam_mask", "mask_cons", "cons_cmd", "bus_mask", "bus_cons",
                           "bus_cmd", "cam_rx")}  # fmt: skip
    commands: dict[str, list[tuple[str, int]]] = {r: [] for r in robots}  # (task id, rx)
    seen_batch: OrderedDict[tuple[str, int], None] = OrderedDict()
    lock = threading.Lock()
    stop = threading.Event()

    def on_cam(f: CameraFrame) -> None:
        now = time.time_ns()
        with lock:
            rx_cam[f.frame_id] = (f.stamp_ns, now)
            while len(rx_cam) > 4096:
                rx_cam.popitem(last=False)

    def on_mask(mk: MaskFrame) -> None:
        now = time.time_ns()
        with lock:
            rx_mask[mk.source_frame_id] = (mk.stamp_ns, now)
            hop["bus_mask"].append((now - mk.stamp_ns) / 1e6)
            if mk.source_frame_id in rx_cam:
                hop["cam_mask"].append((now - rx_cam[mk.source_frame_id][1]) / 1e6)
            # the masks of one forward pass share the segmenter's stamp: count the pass once
            if mk.infer_ms is not None and (mk.segmenter, mk.stamp_ns) not in seen_batch:
                seen_batch[(mk.segmenter, mk.stamp_ns)] = None
                while len(seen_batch) > 4096:
                    seen_batch.popitem(last=False)
                infer_ms.append(mk.infer_ms)
                batches.append(mk.batch)

    def on_cons(c: Constraints) -> None:
        now = time.time_ns()
        with lock:
            cons_queue.setdefault(c.robot, []).append((c.source_frame_id, c.stamp_ns, now))
            hop["bus_cons"].append((now - c.stamp_ns) / 1e6)
            if c.source_frame_id in rx_mask:
                hop["mask_cons"].append((now - rx_mask[c.source_frame_id][1]) / 1e6)

    def on_cmd(cmd: JointCommand) -> None:
        now = time.time_ns()
        with lock:
            if cmd.gripper != "none" or not cmd.q_target.size or cmd.hold:
                return
            commands.setdefault(cmd.robot, []).append((cmd.task_id or "", now))
            hop["bus_cmd"].append((now - cmd.stamp_ns) / 1e6)
            queue = cons_queue.setdefault(cmd.robot, [])
            if queue:
                fid, _, c_rx = queue[-1]
                queue.clear()
                hop["cons_cmd"].append((now - c_rx) / 1e6)
                if fid in rx_cam:
                    stamp, cam_rx = rx_cam[fid]
                    loop_ms.append((now - stamp) / 1e6)
                    hop["cam_rx"].append((cam_rx - stamp) / 1e6)

    subs = [
        FifoSubscriber(session, keys.all_robots_key("camera"), CameraFrame),
        FifoSubscriber(session, keys.all_robots_key("mask"), MaskFrame),
        FifoSubscriber(session, keys.all_robots_key("constraints"), Constraints),
        FifoSubscriber(session, keys.all_robots_key("command"), JointCommand),
    ]
    for sub, fn in zip(subs, (on_cam, on_mask, on_cons, on_cmd), strict=True):
        sub.run_in_thread(fn, stop=stop)  # type: ignore[arg-type]
    status = FifoSubscriber(session, keys.all_robots_key("status"), TaskStatus)

    say(f"segmenter: {model_text}; device {args.device}")
    clock = f"free-running, {camera_rate:g} Hz" if camera_rate > 0 else "lockstep"
    render = "exact renders" if exact_render else "frames cut from the baked plane"
    say(f"{len(robots)} robot(s) over scene(s) {args.scene}+i; sim {clock}, {render}; camera "
        f"{args.camera_encoding}, masks {args.mask_encoding}")  # fmt: skip
    t_end = time.monotonic() + args.duration
    n_tasks = 0
    running: dict[str, str] = {}  # robot -> its task id

    def start(robot: str) -> None:
        nonlocal n_tasks
        n_tasks += 1
        tid = f"bench-{n_tasks}"
        running[robot] = tid
        publish(session, TaskSpec(
            robot=robot, frame_id=n_tasks, task_id=tid, prompt=args.prompt,
            constraints=("p2p", "par"), grasp=False, options=KEEP_SERVOING,
        ))  # fmt: skip

    reasons: dict[str, int] = {}  # what the servo said while the bench ran, by first words

    def next_status() -> TaskStatus | None:
        st = status.recv(timeout=0.2)
        if st is not None:
            head = f"{st.state}: {re.sub(r'[0-9.]+', 'N', ' '.join(st.reason.split()[:4]))}"
            reasons[head] = reasons.get(head, 0) + 1
        return st

    outcomes: list[dict[str, Any]] = []
    if args.grasps:  # real tasks, one at a time, each robot on its own scene
        from services.sim.batch import grasp_case

        seed0 = int(args.scene.split(":", 1)[1])
        for i in range(args.grasps):
            n_tasks += 1
            tid, prompt = f"grasp-{n_tasks}", grasp_case(seed0 + i).prompt()
            publish(session, TaskSpec(
                robot=robots[i], frame_id=n_tasks, task_id=tid, prompt=prompt,
                constraints=("p2p", "par"), grasp=True,
            ))  # fmt: skip
            end, deadline = None, time.monotonic() + 180
            while end is None and time.monotonic() < deadline:
                st = next_status()
                if st is not None and st.task_id == tid and st.terminal:
                    end = st
            outcomes.append({
                "seed": seed0 + i, "prompt": prompt,
                "state": end.state if end else "no end within 180 s",
                "correct": end.correct if end else None, "steps": end.step if end else None,
                "reason": end.reason if end else "",
            })  # fmt: skip
            say(f"  seed {seed0 + i} {prompt!r}: {outcomes[-1]['state']}, correct "
                f"{outcomes[-1]['correct']}, {outcomes[-1]['steps']} steps")  # fmt: skip
    else:
        for r in robots:
            start(r)
        while time.monotonic() < t_end:
            st = next_status()
            if st is not None and st.terminal and running.get(st.robot) == st.task_id:
                start(st.robot)  # a task ended (it should not, with these options): the next
        for r, tid in running.items():
            publish(session, TaskSpec(robot=r, frame_id=0, task_id=tid, action="cancel"))
    time.sleep(0.5)
    stop.set()
    with lock:
        cmds = {r: list(v) for r, v in commands.items()}
    # the rate within tasks: a task's start (episode reset) and end (plot) are not loop steps
    per_robot: dict[str, float] = {}
    gaps: list[float] = []
    for r in robots:
        mine = [(b - a) / 1e9 for (ta, a), (tb, b) in itertools.pairwise(cmds.get(r, []))
                if ta == tb]  # fmt: skip
        gaps += mine
        per_robot[r] = len(mine) / sum(mine) if mine and sum(mine) > 0 else 0.0
    # concurrent tasks add up; --grasps runs one task at a time, so its rate is the pooled one
    total = sum(per_robot.values()) if not args.grasps else len(gaps) / max(sum(gaps), 1e-9)
    n_cmds = sum(len(v) for v in cmds.values())
    infer_p50 = pct(infer_ms, 50)
    step_p50 = 1e3 * pct(gaps, 50)
    loop_p50 = pct(loop_ms, 50)
    say(f"\nclosed loop: {n_cmds} joint commands in {n_tasks} task(s) on {len(robots)} robot(s), "
        f"{total:.1f} steps/s in total within tasks "
        f"({', '.join(f'{r} {v:.1f}' for r, v in per_robot.items())}); step period p50 "
        f"{step_p50:.1f} ms, p95 {1e3 * pct(gaps, 95):.1f} ms")  # fmt: skip
    say(describe("camera frame -> joint command", loop_ms))
    say("  task statuses: " + "; ".join(f"{k} x{v}" for k, v in sorted(reasons.items())))
    say(describe("segmenter forward pass (timed inside it)", infer_ms))
    if batches:
        say(f"  frames per forward pass: mean {statistics.fmean(batches):.2f}, max {max(batches)}")
    say(f"  step period / forward pass: {step_p50 / infer_p50:.2f}x;  frame -> command / "
        f"forward pass: {loop_p50 / infer_p50:.2f}x (p50s)")  # fmt: skip
    say("per hop, receive to receive (bus + the consumer's work):")
    say(describe("sim state -> camera frame received (render)", hop["cam_rx"]))
    say(describe("camera -> mask (segmenter inference)", hop["cam_mask"]))
    say(describe("mask -> constraints (compose)", hop["mask_cons"]))
    say(describe("constraints -> command (control step)", hop["cons_cmd"]))
    say("per hop, bus overhead only (producer's stamp before publishing -> decoded here):")
    say(describe("mask (segmenter -> router -> here)", hop["bus_mask"]))
    say(describe("constraints (composer -> router -> here)", hop["bus_cons"]))
    say(describe("command (servo -> router -> here)", hop["bus_cmd"]))
    names = {
        "cam_rx": "sim_state_to_camera_rx", "cam_mask": "camera_to_mask",
        "mask_cons": "mask_to_constraints", "cons_cmd": "constraints_to_command",
        "bus_mask": "bus_mask", "bus_cons": "bus_constraints", "bus_cmd": "bus_command",
    }  # fmt: skip
    result = {
        "model": model_text,
        "device": args.device,
        "robots": len(robots),
        "sim_clock": f"free-running, cameras at {camera_rate:g} Hz"
        if camera_rate > 0
        else "lockstep",
        "render": "exact" if exact_render else "plane",
        "duration_s": args.duration,
        "commands": n_cmds,
        "steps_per_s": round(total, 3),
        "steps_per_s_per_robot": {r: round(v, 3) for r, v in per_robot.items()},
        "step_period_p50_ms": round(step_p50, 3),
        "step_period_p95_ms": round(1e3 * pct(gaps, 95), 3),
        "frame_to_command_p50_ms": round(loop_p50, 3),
        "frame_to_command_p95_ms": round(pct(loop_ms, 95), 3),
        "segmenter_infer_p50_ms": round(infer_p50, 3),
        "segmenter_infer_p95_ms": round(pct(infer_ms, 95), 3),
        "segmenter_batch_mean": round(statistics.fmean(batches), 3) if batches else None,
        "step_period_over_infer": round(step_p50 / infer_p50, 3),
        "frame_to_command_over_infer": round(loop_p50 / infer_p50, 3),
        "hops_p50_ms": {names[k]: round(pct(v, 50), 3) for k, v in hop.items()},
        "hops_p95_ms": {names[k]: round(pct(v, 95), 3) for k, v in hop.items()},
    }
    if args.grasps:
        ok = [o for o in outcomes if o["state"] == "succeeded" and o["correct"]]
        steps = [o["steps"] for o in ok]
        result["grasps"] = {
            "n": len(outcomes),
            "correct_object": len(ok),
            "any_success": sum(o["state"] == "succeeded" for o in outcomes),
            "median_steps": statistics.median(steps) if steps else None,
            "tasks": outcomes,
        }
        say(f"grasps: {len(ok)}/{len(outcomes)} on the object the prompt meant, "
            f"{result['grasps']['any_success']}/{len(outcomes)} any; median steps "
            f"{result['grasps']['median_steps']}")  # fmt: skip
    for sub in (*subs, status):
        sub.close()
    for w in watchers.values():
        w.close()
    session.close()
    sup.stop()
    return result


if __name__ == "__main__":
    main()
