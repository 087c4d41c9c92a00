"""Commands of the sim room. Arguments only: handlers import numpy/OpenCV when they run."""

from __future__ import annotations

import argparse


def _data_render(args: argparse.Namespace) -> int:
    from services.sim.world.dataset import run_data_render_command

    return run_data_render_command(args)


def _group(sub: argparse._SubParsersAction, name: str, **kw: str) -> argparse._SubParsersAction:
    """The sub-command group ``name`` (e.g. ``data``): created here, or joined if another room
    registered it first, so several rooms can add ``data`` actions."""
    parser = sub.choices.get(name)
    if parser is None:
        parser = sub.add_parser(name, **kw)
        return parser.add_subparsers(dest=f"{name}_command", required=True, metavar="ACTION")
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action
    raise RuntimeError(f"command {name!r} exists but is not a group of sub-commands")


def register(sub: argparse._SubParsersAction) -> None:
    data = _group(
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
