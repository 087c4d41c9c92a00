"""Make PyPI's torchvision importable on a CPU build of torch (segmenter image build step).

PyPI has no CPU torchvision for x86-64 Linux: its wheel's C extension links CUDA torch's
libraries, so on CPU torch the extension does not load, and torchvision's own
``_meta_registrations.py`` then fails at import, registering fake kernels for ``nms`` and
``qnms`` without the guard its other ops have (``register_meta``, a no-op without the C
extension). open_clip imports torchvision (its transforms); promptservo uses none of its ops.
This step applies that guard to the two ops, and only when ``import torchvision`` fails that
way; on a CUDA torch it changes nothing. Exit status 0 when torchvision imports afterwards.
"""

from __future__ import annotations

import importlib.util
import re
import subprocess
import sys
from pathlib import Path

SIGNATURE = "operator torchvision::nms does not exist"
UNGUARDED = re.compile(r'^@torch\.library\.register_fake\("torchvision::(q?nms)"\)$', re.M)


def imports() -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-W", "ignore", "-c", "import torchvision, open_clip"],
        capture_output=True,
        text=True,
    )


def main() -> int:
    first = imports()
    if first.returncode == 0:
        print("patch_torchvision: torchvision imports; nothing to do")
        return 0
    if SIGNATURE not in first.stderr:
        print(first.stderr, file=sys.stderr)
        return 1
    spec = importlib.util.find_spec("torchvision")
    assert spec is not None and spec.submodule_search_locations
    path = Path(spec.submodule_search_locations[0]) / "_meta_registrations.py"
    text, n = UNGUARDED.subn(r'@register_meta("\1")', path.read_text())
    if n != 2:
        print(f"patch_torchvision: expected 2 unguarded registrations in {path}, found {n}")
        return 1
    path.write_text(text)
    second = imports()
    print(second.stderr, file=sys.stderr, end="")
    verdict = "FAILED" if second.returncode else "ok"
    print(f"patch_torchvision: guarded nms/qnms in {path}: import {verdict}")
    return second.returncode


if __name__ == "__main__":
    sys.exit(main())
