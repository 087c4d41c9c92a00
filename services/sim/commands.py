"""Handlers of ``promptservo sim run`` and ``promptservo sim batch`` (the thin shell).

Imported only when a sim command runs; torch is imported only when a checkpoint segments.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

from services.cli import CliError
from services.sim.loop import LoopConfig, ModelSegmenter, OracleSegmenter, SegmentFn
from services.sim.task import TaskConfig
from services.world.scene import SceneError

__all__ = [
    "load_segment_fn",
    "loop_config",
    "run_batch_command",
    "run_sim_command",
    "shipped_model_dir",
]

_REPO = Path(__file__).resolve().parents[2]


def shipped_model_dir() -> Path:
    """The default checkpoint, as :func:`services.segmenter.inference.default_model_dir` finds
    it (``$PROMPTSERVO_MODEL`` or ``models/tabletop-tiny``), without importing torch, so a
    missing model is reported at once."""
    env = os.environ.get("PROMPTSERVO_MODEL")
    return Path(env).expanduser() if env else _REPO / "models" / "tabletop-tiny"


def load_segment_fn(spec: str | None) -> SegmentFn:
    """``oracle``, a checkpoint folder, or None for the shipped model."""
    if spec == "oracle":
        return OracleSegmenter()
    if spec is None:
        folder = shipped_model_dir()
        missing_hint = (
            f"the shipped segmentation model is not at {folder} (it is trained separately, or "
            "set PROMPTSERVO_MODEL); pass --segmenter oracle to servo on ground-truth masks, or "
            "--segmenter DIR for a checkpoint folder"
        )
    else:
        folder = Path(spec)
        missing_hint = (
            f"--segmenter {spec!r} is neither 'oracle' nor a checkpoint folder with config.json "
            "and model.safetensors"
        )
    if not ((folder / "config.json").is_file() and (folder / "model.safetensors").is_file()):
        raise CliError(missing_hint)
    from services.segmenter.checkpoint import CheckpointError  # noqa: PLC0415
    from services.segmenter.inference import Segmenter  # noqa: PLC0415

    try:
        seg = Segmenter.load(folder)
    except CheckpointError as exc:
        raise CliError(str(exc)) from None
    return ModelSegmenter(seg, str(folder))


def _constraints(text: str) -> tuple[str, ...]:
    return tuple(c.strip() for c in text.split(",") if c.strip())


def loop_config(args: argparse.Namespace) -> LoopConfig:
    try:
        return LoopConfig(
            task=TaskConfig(constraints=_constraints(args.constraints)),
            controller=args.controller,
            max_steps=args.max_steps,
            noise_sigma=args.noise,
            exact_render=getattr(args, "exact_render", False),
            track_target=not getattr(args, "no_track", False),
        )
    except ValueError as exc:
        raise CliError(str(exc)) from None


def _scene_and_target(args: argparse.Namespace) -> tuple[Any, int | None]:
    from services.sim.scenes import load_grasp_scene  # noqa: PLC0415

    try:
        gscene = load_grasp_scene(args.scene)
        target = None
        if args.target is not None:
            kind = args.target.strip().lower().replace(" ", "_").replace("-", "_")
            target = int(kind) if kind.isdigit() else gscene.target_id(kind)
            gscene.scene.object(target)
    except SceneError as exc:
        raise CliError(str(exc)) from None
    return gscene, target


def run_sim_command(args: argparse.Namespace) -> int:
    from services.sim.loop import run_grasp  # noqa: PLC0415

    if args.prompt is None and args.target is None:
        raise CliError("give --prompt TEXT (what to grasp), --target KIND (the referent), or both")
    if args.prompt is not None and not args.prompt.strip():
        raise CliError("--prompt is empty: say what to grasp, e.g. --prompt 'the yellow banana'")
    cfg = loop_config(args)
    gscene, target = _scene_and_target(args)
    segment = load_segment_fn(args.segmenter)
    sink = None
    if args.video:
        from services.sim.recording import VideoRecorder  # noqa: PLC0415

        try:
            sink = VideoRecorder(args.video)
        except ValueError as exc:
            raise CliError(str(exc)) from None
    try:
        run = run_grasp(gscene, segment, cfg, prompt=args.prompt, target=target, sink=sink)
    except (SceneError, ValueError) as exc:
        raise CliError(str(exc)) from None
    finally:
        if sink is not None:
            sink.close()
    if args.plot:
        from services.sim.recording import plot_errors  # noqa: PLC0415

        plot_errors(run, args.plot)
    out = run.to_json(trajectory=args.trajectory)
    if args.video:
        out["video"] = str(args.video)
    if args.plot:
        out["plot"] = str(args.plot)
    if args.json:
        print(json.dumps(out))
    else:
        _print_run(out)
    return 0 if run.success and run.correct is not False else 1


def _fmt(v: float | None, unit: str) -> str:
    return "-" if v is None else f"{v:.2f} {unit}"


def _print_run(out: dict[str, Any]) -> None:
    verdict = "SUCCESS" if out["success"] else f"FAILED ({out['failure']})"
    correct = {True: "correct object", False: "WRONG OBJECT", None: "referent unknown"}
    print(f"{verdict}, {correct[out['correct']]}: {out['reason']}")
    print(
        f"prompt {out['prompt']!r}: grasped {out['grasped'] or 'nothing'}, referent "
        f"{out['referent'] or out['referent_status']} ({out['referent_note']})"
    )
    print(
        f"segmenter {out['segmenter']}, controller {out['controller']}, "
        f"constraints {','.join(out['constraints'])}"
    )
    print(
        f"steps {out['steps']} (converged at {out['converged_at']}), final error "
        f"{_fmt(out['final_error_px'], 'px')}, par {_fmt(out['final_par_deg'], 'deg')}"
    )
    for note in out["notes"]:
        print(f"note: {note}")
    print(
        f"sim time {out['sim_time_s']:.1f} s in {out['wall_s']:.2f} s wall "
        f"({out['steps_per_s']:.1f} steps/s)"
    )
    for key in ("video", "plot"):
        if key in out:
            print(f"{key}: {out[key]}")


def run_batch_command(args: argparse.Namespace) -> int:
    from tqdm import tqdm  # noqa: PLC0415

    from services.sim.batch import grasp_cases, run_batch  # noqa: PLC0415

    cfg = loop_config(args)
    try:
        cases = grasp_cases(args.n, args.seed0)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    segment = load_segment_fn(args.segmenter)
    bar = tqdm(total=args.n, desc=f"sim batch ({cfg.controller})", disable=args.quiet,
               file=sys.stderr, unit="grasp")  # fmt: skip
    ok = [0, 0]

    def progress(row: dict[str, Any]) -> None:
        ok[0] += row["correct"] is True
        ok[1] += bool(row["success"])
        bar.update(1)
        bar.set_postfix(correct=f"{ok[0]}/{bar.n}", any=f"{ok[1]}/{bar.n}")

    try:
        summary = run_batch(cases, segment, cfg, wording=args.wording, progress=progress)
    finally:
        bar.close()
    out = summary.to_json()
    out.update(
        seed0=args.seed0,
        segmenter=segment.name,
        controller=cfg.controller,
        constraints=list(cfg.task.constraints),
        wording=args.wording,
    )
    if args.json:
        print(json.dumps(out))
        return 0
    print(
        f"correct-object grasps {summary.correct}/{summary.n} = "
        f"{100 * summary.correct_rate:.1f}%, any-object grasps {summary.successes}/{summary.n} "
        f"= {100 * summary.success_rate:.1f}% (seeds {args.seed0}..{args.seed0 + args.n - 1}, "
        f"{args.wording} prompts, {segment.name}, {cfg.controller}, "
        f"{','.join(cfg.task.constraints)})"
    )
    if summary.failures:
        print("failures: " + ", ".join(f"{k} {v}" for k, v in summary.failures.items()))
    else:
        print("failures: none")
    print(
        "by target (correct grasps/scenes, worst first): "
        + ", ".join(f"{k} {v['correct']}/{v['n']}" for k, v in summary.by_target.items())
    )
    print(
        f"median steps {summary.median_steps} (to convergence: "
        f"{summary.median_converged_steps}); {summary.total_steps} steps in "
        f"{summary.wall_s:.1f} s wall ({out['steps_per_s']:.1f} steps/s)"
    )
    return 0


def run_show_command(args: argparse.Namespace) -> int:
    """``sim show``: the scene's objects, which the start view shows, and a picture."""
    from services.sim.episode import Frame  # noqa: PLC0415
    from services.sim.robot import SimRobot  # noqa: PLC0415

    gscene, _ = _scene_and_target(argparse.Namespace(scene=args.scene, target=None))
    robot = SimRobot("show", gscene, video=False)
    from services.sim.arm import forward_kinematics  # noqa: PLC0415
    from services.sim.scenes import visible_ids  # noqa: PLC0415

    pose = forward_kinematics(robot.config.geometry, list(robot.q0))
    seen = set(visible_ids(gscene.scene, pose, robot.camera))
    objects = [
        {
            "id": o.id,
            "kind": o.kind,
            "colour": o.colour,
            "pose": [o.x, o.y, o.theta],
            "in_start_view": o.id in seen,
        }  # fmt: skip
        for o in gscene.scene.objects
    ]
    out: dict[str, Any] = {"scene": gscene.source, "q0": list(robot.q0), "objects": objects}
    if args.out and Path(args.out).suffix.lower() not in (".png", ".jpg", ".jpeg"):
        raise CliError(f"--out {args.out}: name a picture file, e.g. {args.out}.png (png or jpg)")
    if args.out:
        import cv2  # noqa: PLC0415

        from services.sim.recording import TopView, compose_frame  # noqa: PLC0415

        cap = robot.capture()
        frame = Frame(0, f"{gscene.source}: start view", cap.view, None, None,
                      robot.physics.state(), cap.footprint, None, cap.scene)  # fmt: skip
        img = compose_frame(frame, TopView(gscene.scene.table))
        path = Path(args.out)
        path.parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR)):
            raise CliError(f"could not write {path} (is it a .png path in a writable folder?)")
        out["picture"] = str(path)
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"{gscene.source}: {len(objects)} objects, start pose q0 = "
          f"{', '.join(f'{v:.3f}' for v in robot.q0)} rad")  # fmt: skip
    for o in objects:
        where = "in the start view" if o["in_start_view"] else "out of view"
        x, y, th = o["pose"]
        print(f"  id {o['id']}: {o['colour']} {o['kind']} at ({x:.3f}, {y:.3f}) m, "
              f"{th:+.2f} rad, {where}")  # fmt: skip
    if "picture" in out:
        print(f"picture: {out['picture']}")
    return 0
