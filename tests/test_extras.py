"""Each room's pyproject extra lists every third-party package the room's own code imports.

A static check (nothing is installed or imported): every ``import`` in ``services/<room>``,
also those inside functions (commands import their heavy packages when they run), must name
a package of the room's extra or of the base dependencies. Imports guarded by
``try: ... except ImportError`` are optional by construction and skipped. Rooms without an
extra of their own (``world``, the ground floor) must be covered by every extra whose room
imports them.
"""

from __future__ import annotations

import ast
import re
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())

# import name -> distribution name, where they differ
DISTRIBUTION = {
    "cv2": "opencv-python-headless",
    "zenoh": "eclipse-zenoh",
    "prometheus_client": "prometheus-client",
    "open_clip": "open_clip_torch",
    "yaml": "PyYAML",
    "imageio_ffmpeg": "imageio-ffmpeg",
    "fastapi_offline": "fastapi-offline",
    # fastapi brings these and pins their versions itself
    "starlette": "fastapi",
    "pydantic": "fastapi",
    "pydantic_core": "fastapi",
}

# Cross-room imports that are optional on purpose, with the reason; (room, module).
OPTIONAL = {
    # The sim can drive a learned segmenter when the segmenter extra is installed too; without
    # it the oracle segmenter runs (services/sim/commands.py says so).
    ("sim", "torch"),
}


def requirement_names(reqs: list[str]) -> set[str]:
    return {re.split(r"[<>=!~\[; ]", r, maxsplit=1)[0].strip().lower() for r in reqs}


def extra(room: str) -> set[str]:
    extras = PYPROJECT["project"]["optional-dependencies"]
    return requirement_names(extras[room]) | requirement_names(PYPROJECT["project"]["dependencies"])


def _guarded(node: ast.AST, parents: dict[ast.AST, ast.AST]) -> bool:
    while node in parents:
        node = parents[node]
        if isinstance(node, ast.Try):
            for h in node.handlers:
                names = []
                if isinstance(h.type, ast.Name):
                    names = [h.type.id]
                elif isinstance(h.type, ast.Tuple):
                    names = [e.id for e in h.type.elts if isinstance(e, ast.Name)]
                if {"ImportError", "ModuleNotFoundError"} & set(names):
                    return True
    return False


def imports(package: Path) -> dict[str, set[str]]:
    """Top-level module names imported by the files under ``package`` -> the files doing so."""
    found: dict[str, set[str]] = {}
    for path in sorted(package.rglob("*.py")):
        tree = ast.parse(path.read_text(), str(path))
        parents = {c: p for p in ast.walk(tree) for c in ast.iter_child_nodes(p)}
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            if _guarded(node, parents):
                continue
            for name in names:
                found.setdefault(name.split(".")[0], set()).add(
                    path.name if not path.is_relative_to(ROOT) else str(path.relative_to(ROOT))
                )
    return found


def third_party(mods: dict[str, set[str]]) -> dict[str, set[str]]:
    stdlib = set(sys.stdlib_module_names) | {"__future__"}
    return {m: f for m, f in mods.items() if m not in stdlib and m != "services"}


def rooms_imported(package: Path) -> set[str]:
    out = set()
    for path in package.rglob("*.py"):
        for m in re.findall(r"^\s*(?:from|import) services\.(\w+)", path.read_text(), re.M):
            out.add(m)
    return out


EXTRA_ROOMS = [r for r in PYPROJECT["project"]["optional-dependencies"] if r not in ("dev", "all")]


@pytest.mark.parametrize("room", EXTRA_ROOMS)
def test_room_imports_are_in_its_extra(room: str) -> None:
    allowed = extra(room)
    packages = [ROOT / "services" / room]
    # Ground-floor packages without an extra travel with each room that imports them.
    packages += [
        ROOT / "services" / r
        for r in rooms_imported(ROOT / "services" / room)
        if r != room
        and r not in PYPROJECT["project"]["optional-dependencies"]
        and (ROOT / "services" / r).is_dir()
    ]
    missing = {}
    for package in packages:
        for mod, files in third_party(imports(package)).items():
            dist = DISTRIBUTION.get(mod, mod).lower()
            if dist not in allowed and (room, mod) not in OPTIONAL:
                missing[mod] = sorted(files)
    assert not missing, f"[{room}] extra lacks: {missing}"


def test_the_check_sees_lazy_imports_and_skips_guarded_ones(tmp_path: Path) -> None:
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "a.py").write_text(
        "import os\n"
        "def run():\n    from tqdm import tqdm\n    import cv2.utils\n"
        "try:\n    import onnxruntime\nexcept ImportError:\n    onnxruntime = None\n"
    )
    assert set(third_party(imports(pkg))) == {"tqdm", "cv2"}
