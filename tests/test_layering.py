"""The import rules of docs/architecture.md, checked on the source: which room may import which,
and where the heavy third-party packages may appear. Every import counts, the lazy ones inside
functions too, because a lazy import is still a dependency of the room that makes it."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SERVICES = Path(__file__).resolve().parents[1] / "services"

#: room -> the other rooms it may import (``services.cli``, the one CLI's helpers, is shared).
ALLOWED: dict[str, set[str]] = {
    "bus": set(),
    "world": set(),
    "composer": {"bus"},
    "servo": {"bus"},
    # the segmenter's data renders the world; `promptservo segment --overlay` draws with the
    # composer's overlay (what the composer would see of the mask)
    "segmenter": {"bus", "world", "composer"},
    "gateway": {"bus", "composer"},
    "sim": {"bus", "world", "composer", "servo", "segmenter"},
    "launcher": {"bus", "world", "composer", "servo", "segmenter", "gateway", "sim"},
}
SHARED = {"cli", "__main__"}

#: third-party package -> the files (relative to services/) that may import it.
HEAVY: dict[str, tuple[str, ...]] = {
    "torch": ("segmenter/",),
    "torchvision": ("segmenter/",),
    "open_clip": ("segmenter/",),
    "pymunk": ("sim/physics/",),
    "fastapi": ("gateway/",),
    "starlette": ("gateway/",),
    "uvicorn": ("gateway/",),
}


def _imports(path: Path) -> list[tuple[int, str]]:
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    out: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.append((node.lineno, node.module))
    return out


def _sources() -> list[Path]:
    return sorted(p for p in SERVICES.rglob("*.py") if "__pycache__" not in p.parts)


def _room(path: Path) -> str:
    rel = path.relative_to(SERVICES)
    return rel.parts[0] if len(rel.parts) > 1 else rel.stem


def test_every_room_is_in_the_rules() -> None:
    rooms = {p.name for p in SERVICES.iterdir() if p.is_dir() and (p / "__init__.py").exists()}
    assert rooms == set(ALLOWED), "add the new room to ALLOWED and docs/architecture.md"


@pytest.mark.parametrize("room", sorted(ALLOWED))
def test_a_room_imports_only_the_rooms_below_it(room: str) -> None:
    bad = []
    for path in _sources():
        if _room(path) != room:
            continue
        for line, mod in _imports(path):
            parts = mod.split(".")
            if parts[0] != "services" or len(parts) < 2:
                continue
            other = parts[1]
            if other != room and other not in SHARED and other not in ALLOWED[room]:
                bad.append(f"{path.relative_to(SERVICES.parent)}:{line} imports {mod}")
    assert not bad, f"{room} may import only {sorted(ALLOWED[room])}:\n" + "\n".join(bad)


def test_no_lower_room_imports_the_sim() -> None:
    for path in _sources():
        if _room(path) in ("bus", "world", "composer", "servo", "segmenter", "gateway"):
            assert not any(m.startswith("services.sim") for _, m in _imports(path)), path


def test_heavy_packages_stay_in_their_rooms() -> None:
    bad = []
    for path in _sources():
        rel = path.relative_to(SERVICES).as_posix()
        for line, mod in _imports(path):
            top = mod.split(".")[0]
            if top in HEAVY and not rel.startswith(HEAVY[top]):
                bad.append(f"services/{rel}:{line} imports {mod} (only in {HEAVY[top]})")
    assert not bad, "\n".join(bad)


def test_the_bus_room_keeps_zenoh_and_prometheus_in_their_shells() -> None:
    for path in (SERVICES / "bus").rglob("*.py"):
        rel = path.relative_to(SERVICES / "bus").as_posix()
        tops = {m.split(".")[0] for _, m in _imports(path)}
        if "zenoh" in tops:
            assert rel.startswith(("session", "runtime")), f"bus/{rel} imports zenoh"
        if "prometheus_client" in tops:
            assert rel.startswith("observability"), f"bus/{rel} imports prometheus_client"


def test_the_checker_sees_lazy_imports(tmp_path: Path) -> None:
    src = tmp_path / "x.py"
    src.write_text("def f():\n    from services.sim.loop import run_grasp\n    import torch\n")
    assert [m for _, m in _imports(src)] == ["services.sim.loop", "torch"]
