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
            track_target=not getattr(args, "no_track", False),
        )
    except ValueError as exc:
        raise CliError(str(exc)) from None


def run_sim_command(args: argparse.Namespace) -> int:
    from services.sim.loop import run_grasp  # noqa: PLC0415
    from services.sim.scenes import load_grasp_scene  # noqa: PLC0415

    cfg = loop_config(args)
    try:
        gscene = load_grasp_scene(args.scene)
        target_id = gscene.target_id(args.target)
    except SceneError as exc:
        raise CliError(str(exc)) from None
    segment = load_segment_fn(args.segmenter)
    sink = None
    if args.video:
        from services.sim.recording import VideoRecorder  # noqa: PLC0415

        try:
            sink = VideoRecorder(args.video)
        except ValueError as exc:
            raise CliError(str(exc)) from None
    try:
        run = run_grasp(gscene, target_id, segment, cfg, prompt=args.prompt, sink=sink)
    except SceneError as exc:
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
    return 0 if run.success else 1


def _fmt(v: float | None, unit: str) -> str:
    return "-" if v is None else f"{v:.2f} {unit}"


def _print_run(out: dict[str, Any]) -> None:
    t = out["target"]
    verdict = "SUCCESS" if out["success"] else f"FAILED ({out['failure']})"
    print(f"{verdict}: {out['reason']}")
    print(
        f"target {t['kind']} (id {t['id']}, {t['colour']}), prompt {out['prompt']!r}, "
        f"segmenter {out['segmenter']}, controller {out['controller']}, "
        f"constraints {','.join(out['constraints'])}"
    )
    print(
        f"steps {out['steps']} (converged at {out['converged_at']}), final error "
        f"{_fmt(out['final_error_px'], 'px')}, par {_fmt(out['final_par_deg'], 'deg')}, "
        f"grasped {out['grasped']}"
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
    ok = [0]

    def progress(row: dict[str, Any]) -> None:
        ok[0] += bool(row["success"])
        bar.update(1)
        bar.set_postfix(success=f"{ok[0]}/{bar.n}")

    try:
        summary = run_batch(cases, segment, cfg, progress=progress)
    finally:
        bar.close()
    out = summary.to_json()
    out.update(
        seed0=args.seed0,
        segmenter=segment.name,
        controller=cfg.controller,
        constraints=list(cfg.task.constraints),
    )
    if args.json:
        print(json.dumps(out))
        return 0
    print(
        f"success {summary.successes}/{summary.n} = {100 * summary.success_rate:.1f}% "
        f"(seeds {args.seed0}..{args.seed0 + args.n - 1}, {segment.name}, {cfg.controller}, "
        f"{','.join(cfg.task.constraints)})"
    )
    if summary.failures:
        print("failures: " + ", ".join(f"{k} {v}" for k, v in summary.failures.items()))
    else:
        print("failures: none")
    print(
        "by target (successes/scenes, worst first): "
        + ", ".join(f"{k} {v['successes']}/{v['n']}" for k, v in summary.by_target.items())
    )
    print(
        f"median steps {summary.median_steps} (to convergence: "
        f"{summary.median_converged_steps}); {summary.total_steps} steps in "
        f"{summary.wall_s:.1f} s wall ({out['steps_per_s']:.1f} steps/s)"
    )
    return 0
