"""Commands of the sim room (`data render`, `sim run`, `sim batch`). Arguments only: handlers
import numpy, OpenCV, pymunk (and torch for a checkpoint) when they run."""

from __future__ import annotations

import argparse

from services.cli import subcommand_group


def _data_render(args: argparse.Namespace) -> int:
    from services.world.dataset import run_data_render_command

    return run_data_render_command(args)


def _sim_run(args: argparse.Namespace) -> int:
    from services.sim.commands import run_sim_command

    return run_sim_command(args)


def _sim_show(args: argparse.Namespace) -> int:
    from services.sim.commands import run_show_command

    return run_show_command(args)


def _sim_batch(args: argparse.Namespace) -> int:
    from services.sim.commands import run_batch_command

    return run_batch_command(args)


def _loop_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments shared by ``sim run`` and ``sim batch``."""
    p.add_argument(
        "--constraints",
        default="p2p,par",
        help="comma-separated constraints among p2p, p2l, l2l, par (default p2p,par); line "
        "constraints are dropped for round targets",
    )
    p.add_argument(
        "--segmenter",
        default=None,
        metavar="oracle|DIR",
        help="'oracle' (ground-truth visible mask) or a checkpoint folder; default: the shipped "
        "model (models/tabletop-tiny or $PROMPTSERVO_MODEL)",
    )
    p.add_argument(
        "--controller",
        choices=("broyden", "analytic"),
        default="broyden",
        help="Broyden UIBVS (default) or the analytic-Jacobian reference",
    )
    p.add_argument(
        "--max-steps", type=int, default=150, help="most controller steps per grasp (150)"
    )
    p.add_argument(
        "--noise",
        type=float,
        default=0.0,
        metavar="SIGMA",
        help="camera sensor noise, Gaussian sigma in 0..1 image units (default 0)",
    )
    p.add_argument(
        "--exact-render",
        action="store_true",
        help="draw every camera frame from scratch instead of cutting it from the table plane "
        "baked once per arrangement of the objects (the two differ by one resampling)",
    )
    p.add_argument(
        "--no-track",
        action="store_true",
        help="compose from every mask pixel above 0.5 instead of following one blob (the "
        "largest at first, then the one nearest the last principal point)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line")


def register(sub: argparse._SubParsersAction) -> None:
    data = subcommand_group(
        sub,
        "data",
        help="make and inspect datasets",
        description="Dataset commands: render synthetic tabletop frames with masks and prompts.",
    )
    p = data.add_parser(
        "render",
        help="render synthetic tabletop frames with object/part masks and prompts",
        description=(
            "Render N randomised top-down tabletop frames (the world the simulator's camera "
            "sees) into DIR: images/000000.png, masks/ (one 0/255 PNG per visible object and "
            "per visible part) and meta.json (seed, camera, each object's kind, colour, pose, "
            "parts with affordances, mask files, and example object-oriented and "
            "affordance-enriched prompts). The same --seed gives byte-identical output."
        ),
    )
    p.add_argument("--seed", type=int, required=True, help="dataset seed (>= 0)")
    p.add_argument("--n", type=int, required=True, help="number of frames")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (empty or new)")
    p.add_argument("--size", type=int, default=224, help="square frame size in pixels (224)")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace images/, masks/ and meta.json if DIR is not empty",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_data_render)

    sim = subcommand_group(
        sub,
        "sim",
        help="closed-loop grasping in the simulator",
        description="Servo the simulated planar arm's eye-in-hand camera onto a prompted "
        "object (render -> segment -> compose -> Broyden UIBVS -> physics) and grasp it.",
    )
    r = sim.add_parser(
        "run",
        help="one grasp in one scene",
        description=(
            "Servo to what --prompt refers to in --scene (from the scene's own start pose), "
            "then lower, close and carry what the fingers hold 10 cm. What is grasped follows "
            "from the model's masks alone; the verdict then compares it with the prompt's "
            "referent: --target when given, else the world's description grammar (kind, "
            "synonym, colour, category, shape, use, part, left/right), else 'unknown'. Exit "
            "status 0 when an object was grasped and it is not known to be the wrong one, 1 "
            "otherwise. --json prints one JSON object (success, correct, grasped, referent, "
            "reason, failure, steps, prompt, controller, states, wall time, ...) on the last "
            "line."
        ),
    )
    r.add_argument(
        "--scene", required=True, metavar="seed:S|FILE", help="a random scene or a JSON file"
    )
    r.add_argument(
        "--prompt",
        default=None,
        help="what to grasp, in your words (default: the catalogue's wording for --target)",
    )
    r.add_argument(
        "--target",
        default=None,
        metavar="KIND|ID",
        help="the prompt's referent for the verdict (an object kind, any case, or an id); it "
        "never moves the start pose or tells the robot anything",
    )
    _loop_arguments(r)
    r.add_argument("--video", metavar="FILE.mp4", help="write camera + top view video")
    r.add_argument("--plot", metavar="FILE.png", help="write the error-per-step plot")
    r.add_argument(
        "--trajectory", action="store_true", help="include every step's record in the JSON"
    )
    r.set_defaults(func=_sim_run)

    b = sim.add_parser(
        "batch",
        help="many random grasps: success rate, failure reasons, median steps",
        description=(
            "Run --n random grasp scenes seed:S0.. seed:S0+N-1, each with a referent drawn by "
            "the seed among the graspable objects of the scene's start view, and print the "
            "correct-object grasp rate (the grasped object is the referent) beside the "
            "any-object grasp rate, the failure reasons and the median steps."
        ),
    )
    b.add_argument("--n", type=int, default=100, help="number of scenes (100)")
    b.add_argument("--seed0", type=int, default=0, help="first scene seed (0)")
    b.add_argument(
        "--wording",
        default="template",
        metavar="template|heldout|FORMAT",
        help="the prompt of each case: the catalogue's template ('the yellow banana'), "
        "'heldout' (a wording from the prompt grammar's held-out pool, drawn by the seed, "
        "which training never saw), or a format with {noun}, {colour} and {kind}, e.g. "
        "'grab the {colour} {noun} please'",
    )
    _loop_arguments(b)
    b.add_argument("--quiet", action="store_true", help="no progress bar")
    b.set_defaults(func=_sim_batch)

    sh = sim.add_parser(
        "show",
        help="what a scene holds: a picture of its start view and top view, and a list",
        description=(
            "Print the objects of --scene (id, kind, colour, pose, whether the start view "
            "shows it) and, with --out, write a PNG of the start camera view beside the top "
            "view of the table."
        ),
    )
    sh.add_argument(
        "--scene", required=True, metavar="seed:S|FILE", help="a random scene or a JSON file"
    )
    sh.add_argument("--out", metavar="FILE.png", help="write the picture here")
    sh.add_argument("--json", action="store_true", help="print one JSON object")
    sh.set_defaults(func=_sim_show)
