"""The one ``promptservo`` command.

Each room that offers commands has a ``services/<room>/cli.py`` with ``register(subparsers)``.
Registration only declares arguments; handlers import their heavy dependencies when they run,
so ``promptservo --help`` and the gateway's commands never import torch.
"""

from __future__ import annotations

import argparse
import gc
import importlib
import importlib.util
import sys
from collections.abc import Sequence
from typing import NoReturn

from services import __version__

ROOMS = ("segmenter", "composer", "servo", "sim", "gateway", "bus", "launcher")


def subcommand_group(
    sub: argparse._SubParsersAction, name: str, **kw: str
) -> argparse._SubParsersAction:
    """The sub-command group ``name`` (e.g. ``data``, ``sim``): created here, or joined if
    another room registered it first, so several rooms can add actions to one group."""
    parser = sub.choices.get(name)
    if parser is None:
        parser = sub.add_parser(name, **kw)
        return parser.add_subparsers(dest=f"{name}_command", required=True, metavar="ACTION")
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action
    raise RuntimeError(f"command {name!r} exists but is not a group of sub-commands")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="promptservo",
        description=(
            "Prompt-driven uncalibrated visual servoing: segment what a prompt refers to with "
            "CLIPUNetr, compose geometric constraints from the mask, and servo an arm with a "
            "Broyden-estimated Jacobian. Run `promptservo COMMAND --help` for each command."
        ),
    )
    parser.add_argument("--version", action="version", version=f"promptservo {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for room in ROOMS:
        name = f"services.{room}.cli"
        if importlib.util.find_spec(f"services.{room}") is None:
            continue
        if importlib.util.find_spec(name) is None:
            continue
        importlib.import_module(name).register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130
    except CliError as exc:
        print(f"promptservo {args.command}: error: {exc}", file=sys.stderr)
        return 2


def exit_fast(code: int) -> NoReturn:
    """End the process with ``code``, leaving its objects to the OS instead of the collector.

    Interpreter exit would walk every object torch and onnxruntime made (1.3 s of a
    segmenter's 1.8 s exit on 2 cores, time a SIGTERM'd container spends inside its stop
    timeout). Atexit handlers and finalisers still run; only the last collection is skipped.
    For a process's own entry point only: :func:`main` called in-process keeps the collector.
    """
    gc.freeze()
    sys.exit(code)


def entry() -> NoReturn:
    """The ``promptservo`` program (and ``python -m services``)."""
    exit_fast(main())


class CliError(Exception):
    """An error a user can fix; printed without a traceback."""


if __name__ == "__main__":
    entry()
