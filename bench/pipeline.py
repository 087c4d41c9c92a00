"""Time the distributed closed loop: router, segmenter, composer, servo and sim as separate
processes on this machine (loopback, multicast off), as `promptservo up` runs them.

    python bench/pipeline.py [--duration 20] [--checkpoint DIR | --oracle] [--device cpu]

A task is sent straight on the bus (no gateway: it is not in the loop) with controller options
that keep it servoing (a tolerance it cannot reach, no give-up rule), so even a model that
does not find the target closes the loop: the servo holds and steps on every frame. Each step
is the whole chain: the sim applies a command, renders the eye-in-hand view and publishes it,
the segmenter segments it, the composer composes it, the servo steps and publishes the next
command.

This process subscribes to the same keys as the services (one more client of the router) and
reports, per step:

* closed-loop rate: joint commands per second within a task, and the step period;
* latency camera frame -> joint command: from the frame's ``stamp_ns`` (when the sim reached
  the state it shows, before rendering it) to the command's arrival here, p50 / p95;
* per hop, the bus overhead (producer's stamp just before publishing -> decoded here):
  mask (segmenter -> bus), constraints (composer -> bus), command (servo -> bus), and the
  receive-to-receive time of each hop, which adds the consumer's work (inference, compose,
  control step) to it. A camera frame's stamp is taken before it is rendered, so its hop is
  reported with the render; ``bench/bus.py`` times the camera frame alone on the bus.

The model: ``--checkpoint DIR``, else the shipped ``models/tabletop-tiny`` when it exists,
else a tiny random CLIPUNetr (tabletop-micro backbone) written to a temporary folder; what was
used is printed. It prints what it measured; it asserts nothing.
"""

from __future__ import annotations

import argparse
import io
import socket
import statistics
import sys
import tempfile
import threading
import time
from collections import OrderedDict
from pathlib import Path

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
ROBOT = "robot-0"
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
    ap.add_argument("--scene", default="seed:5", help="sim scene (seed:5)")
    ap.add_argument("--camera-encoding", choices=("raw", "png"), default="raw")
    ap.add_argument("--mask-encoding", choices=("raw", "png"), default="raw")
    args = ap.parse_args()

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
    sup.start(ProcessSpec("servo", [*m, "services.servo", *bus], ready=live("servo")))
    sim = [*m, "services.sim", "--scene", args.scene, "--no-video", "--out", str(tmp / "runs")]
    sup.start(ProcessSpec("sim", [*sim, "--camera-encoding", args.camera_encoding, *bus],
                          ready=live("sim")))  # fmt: skip
    try:
        sup.wait_ready(180)
    except Exception:
        print(log.getvalue())
        sup.stop()
        raise

    rx_cam: OrderedDict[int, tuple[int, int]] = OrderedDict()  # frame id -> (stamp, rx)
    rx_mask: dict[int, tuple[int, int]] = {}  # source frame id -> (mask stamp, rx)
    cons_queue: list[tuple[int, int, int]] = []  # (source frame id, cons stamp, rx)
    loop_ms: list[float] = []
    hop = {k: [] for k in ("cam_mask", "mask_cons", "cons_cmd", "bus_mask", "bus_cons",
                           "bus_cmd", "cam_rx")}  # fmt: skip
    commands: list[tuple[str, int]] = []  # (task id, received)
    lock = threading.Lock()
    stop = threading.Event()

    def on_cam(f: CameraFrame) -> None:
        now = time.time_ns()
        with lock:
            rx_cam[f.frame_id] = (f.stamp_ns, now)
            while len(rx_cam) > 512:
                rx_cam.popitem(last=False)

    def on_mask(mk: MaskFrame) -> None:
        now = time.time_ns()
        with lock:
            rx_mask[mk.source_frame_id] = (mk.stamp_ns, now)
            hop["bus_mask"].append((now - mk.stamp_ns) / 1e6)
            if mk.source_frame_id in rx_cam:
                hop["cam_mask"].append((now - rx_cam[mk.source_frame_id][1]) / 1e6)

    def on_cons(c: Constraints) -> None:
        now = time.time_ns()
        with lock:
            cons_queue.append((c.source_frame_id, c.stamp_ns, now))
            hop["bus_cons"].append((now - c.stamp_ns) / 1e6)
            if c.source_frame_id in rx_mask:
                hop["mask_cons"].append((now - rx_mask[c.source_frame_id][1]) / 1e6)

    def on_cmd(cmd: JointCommand) -> None:
        now = time.time_ns()
        with lock:
            if cmd.gripper != "none" or not cmd.q_target.size:
                return
            commands.append((cmd.task_id or "", now))
            hop["bus_cmd"].append((now - cmd.stamp_ns) / 1e6)
            if cons_queue:
                fid, _, c_rx = cons_queue[-1]
                cons_queue.clear()
                hop["cons_cmd"].append((now - c_rx) / 1e6)
                if fid in rx_cam:
                    stamp, cam_rx = rx_cam[fid]
                    loop_ms.append((now - stamp) / 1e6)
                    hop["cam_rx"].append((cam_rx - stamp) / 1e6)

    subs = [
        FifoSubscriber(session, keys.camera_key(ROBOT), CameraFrame),
        FifoSubscriber(session, keys.mask_key(ROBOT), MaskFrame),
        FifoSubscriber(session, keys.constraints_key(ROBOT), Constraints),
        FifoSubscriber(session, keys.command_key(ROBOT), JointCommand),
    ]
    for sub, fn in zip(subs, (on_cam, on_mask, on_cons, on_cmd), strict=True):
        sub.run_in_thread(fn, stop=stop)  # type: ignore[arg-type]
    status = FifoSubscriber(session, keys.status_key(ROBOT), TaskStatus)

    print(f"segmenter: {model_text}; device {args.device}")
    print(f"scene {args.scene}; camera {args.camera_encoding}, masks {args.mask_encoding}")
    t_end = time.monotonic() + args.duration
    n_tasks = 0
    t_first = None
    while time.monotonic() < t_end:
        n_tasks += 1
        tid = f"bench-{n_tasks}"
        publish(session, TaskSpec(
            robot=ROBOT, frame_id=n_tasks, task_id=tid, prompt="the yellow banana",
            constraints=("p2p", "par"), grasp=False,
            options=KEEP_SERVOING,
        ))  # fmt: skip
        t_first = t_first or time.monotonic()
        while time.monotonic() < t_end:
            st = status.recv(timeout=0.2)
            if st is not None and st.task_id == tid and st.terminal:
                break
        else:
            publish(session, TaskSpec(robot=ROBOT, frame_id=0, task_id=tid, action="cancel"))
    time.sleep(0.5)
    stop.set()
    with lock:
        cmds = list(commands)
    # the rate within tasks: a task's start (episode reset) and end (plot) are not loop steps
    gaps: list[float] = []
    for (ta, a), (tb, b) in zip(cmds, cmds[1:], strict=False):
        if ta == tb:
            gaps.append((b - a) / 1e9)
    span = sum(gaps)
    rate = len(gaps) / span if span > 0 else float("nan")
    print(f"\nclosed loop: {len(cmds)} joint commands in {n_tasks} task(s), {rate:.1f} steps/s "
          f"within tasks (step period p50 {1e3 * pct(gaps, 50):.1f} ms, "
          f"p95 {1e3 * pct(gaps, 95):.1f} ms)")  # fmt: skip
    print(describe("camera frame -> joint command", loop_ms))
    print("per hop, receive to receive (bus + the consumer's work):")
    print(describe("sim state -> camera frame received (render)", hop["cam_rx"]))
    print(describe("camera -> mask (segmenter inference)", hop["cam_mask"]))
    print(describe("mask -> constraints (compose)", hop["mask_cons"]))
    print(describe("constraints -> command (control step)", hop["cons_cmd"]))
    print("per hop, bus overhead only (producer's stamp before publishing -> decoded here):")
    print(describe("mask (segmenter -> router -> here)", hop["bus_mask"]))
    print(describe("constraints (composer -> router -> here)", hop["bus_cons"]))
    print(describe("command (servo -> router -> here)", hop["bus_cmd"]))
    for sub in (*subs, status):
        sub.close()
    for w in watchers.values():
        w.close()
    session.close()
    sup.stop()


if __name__ == "__main__":
    main()
