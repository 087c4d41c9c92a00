"""The one CLI: every room's commands are discoverable without importing torch."""

from __future__ import annotations

import subprocess
import sys

import pytest

from services.cli import build_parser, main


def test_help_lists_commands(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for command in ("metrics", "segment"):
        assert command in out


def test_every_command_has_help() -> None:
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    for name, child in sub.choices.items():
        assert child.description, f"`promptservo {name}` lacks a description for --help"


def test_building_the_cli_does_not_import_torch() -> None:
    code = "import sys, services.cli as c; c.build_parser(); print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
