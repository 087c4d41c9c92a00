"""Schemathesis against the gateway's OpenAPI, all phases, every check but the two documented
in bench/gateway_schemathesis.py: a small run for CI (the 5,000-case run is in that script and
docs/reliability.md)."""

from __future__ import annotations

import re
import shutil
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import gateway_schemathesis  # noqa: E402

pytestmark = [pytest.mark.timeout(600), pytest.mark.slow]


@pytest.mark.skipif(
    shutil.which("schemathesis", path=str(Path(sys.executable).parent)) is None,
    reason="schemathesis is not installed (pip install -e '.[dev]')",
)
def test_schemathesis_finds_no_failure() -> None:
    code, out, seconds = gateway_schemathesis.run(max_examples=5, seed=1)
    summary = out[out.rfind("SUMMARY") :]
    assert code == 0, out[-6000:]
    generated = re.search(r"(\d+) generated", summary)
    assert generated is not None and int(generated.group(1)) >= 200, summary
    for phase in ("Examples", "Coverage", "Fuzzing", "Stateful"):
        assert f"✅ {phase}" in summary, summary
    print(f"schemathesis: {generated.group(1)} cases in {seconds:.1f} s")
