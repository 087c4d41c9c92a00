"""``python -m services.gateway [--host] [--port] [bus flags]``: ``promptservo gateway`` without
building the whole CLI (so the gateway starts even when another room's commands cannot load)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from services.cli import CliError, exit_fast
from services.gateway.cli import DESCRIPTION, add_arguments, run


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m services.gateway", description=DESCRIPTION)
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return run(args)
    except KeyboardInterrupt:
        return 130
    except CliError as exc:
        print(f"promptservo gateway: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    exit_fast(main())
