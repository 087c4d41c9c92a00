"""Data spec strings: parsing into typed specs, round trips, and errors that say what to fix."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from services.segmenter.data.spec import (
    VALID_FORMS,
    PhraseCutSpec,
    SpecError,
    UMDSpec,
    WorkspaceSpec,
    format_spec,
    open_dataset,
    parse_spec,
)


def test_workspace_defaults_and_options() -> None:
    assert parse_spec("workspace:seed=3,n=100") == WorkspaceSpec(seed=3, n=100)
    spec = parse_spec(" workspace:n=8, seed=0, size=64, split=test, p_negative=0 ")
    assert spec == WorkspaceSpec(seed=0, n=8, size=64, split="test", p_negative=0.0)
    assert isinstance(spec.n, int) and isinstance(spec.p_negative, float)


def test_phrasecut_and_umd_roots_and_options(tmp_path: Path) -> None:
    assert parse_spec(f"phrasecut:{tmp_path}") == PhraseCutSpec(root=tmp_path)
    assert parse_spec(f"PhraseCut:{tmp_path},split=miniv,p_template=0.25") == PhraseCutSpec(
        root=tmp_path, split="miniv", p_template=0.25
    )
    spec = parse_spec("umd:~/data/umd,split=test,protocol=novel,stride=3,p_negative=0.1")
    assert spec == UMDSpec(
        root=Path("~/data/umd").expanduser(),
        split="test",
        protocol="novel",
        stride=3,
        p_negative=0.1,
    )


@pytest.mark.parametrize(
    "text",
    [
        "workspace:seed=1,n=5",
        "workspace:seed=2,n=5,size=96,split=test,p_negative=0.5",
        "phrasecut:/data/VGPhraseCut_v0,split=val",
        "umd:/data/part-affordance-dataset,split=all,protocol=novel,stride=2",
    ],
)
def test_format_round_trips(text: str) -> None:
    spec = parse_spec(text)
    assert parse_spec(format_spec(spec)) == spec


@pytest.mark.parametrize(
    ("text", "names"),
    [
        ("workspace", "missing 'scheme:'"),
        ("coco:/data", "unknown dataset 'coco'"),
        ("workspace:n=3", "needs seed"),
        ("workspace:seed=1", "needs n"),
        ("workspace:seed=x,n=3", "seed='x' must be an integer"),
        ("workspace:seed=-1,n=3", "seed='-1' must be >= 0"),
        ("workspace:seed=1,n=0", "n='0' must be >= 1"),
        ("workspace:seed=1,n=3,size=8", "size='8' must be >= 16"),
        ("workspace:seed=1,n=3,split=val", "split='val' must be one of train|test"),
        ("workspace:seed=1,n=3,p_negative=1.5", "p_negative='1.5' is a probability"),
        ("workspace:seed=1,n=3,p_negative=lots", "must be a number"),
        ("workspace:seed=1,n=3,n=4", "'n' given twice"),
        ("workspace:seed=1,n=3,colour=red", "unknown option 'colour' for workspace"),
        ("workspace:seed=1,n", "option 'n' is not key=value"),
        ("workspace:seed=1,,n=2", "empty option"),
        ("phrasecut:", "phrasecut needs a ROOT"),
        ("phrasecut:split=val", "phrasecut needs a ROOT"),
        ("phrasecut:/d,split=minival", "split='minival' must be one of train|val|test|miniv"),
        ("umd:/d,protocol=random", "protocol='random' must be one of category|novel"),
        ("umd:/d,stride=0", "stride='0' must be >= 1"),
        ("umd:/d,root=/e", "unknown option 'root'"),
        ("umd:/d,p_template=0.5", "unknown option 'p_template' for umd"),
    ],
)
def test_errors_name_the_bad_part_and_show_valid_forms(text: str, names: str) -> None:
    with pytest.raises(SpecError) as info:
        parse_spec(text)
    message = str(info.value)
    assert names in message
    assert repr(text) in message
    assert VALID_FORMS in message  # every error lists the valid forms
    assert isinstance(info.value, ValueError)


def test_valid_forms_cover_every_scheme() -> None:
    for form in ("workspace:seed=S,n=N", "phrasecut:ROOT", "umd:ROOT"):
        assert form in VALID_FORMS


def test_open_dataset_reports_missing_roots(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="refer_train.json"):
        open_dataset(f"phrasecut:{tmp_path}", train=True)
    with pytest.raises(FileNotFoundError, match="no tools/ folder"):
        open_dataset(f"umd:{tmp_path}", train=False)
    with pytest.raises(ValueError, match="cache applies to workspace"):
        open_dataset(f"umd:{tmp_path}", train=False, cache=tmp_path)


def test_spec_module_does_not_import_torch() -> None:
    code = (
        "import sys; import services.segmenter.data as d; d.parse_spec('workspace:seed=0,n=1');"
        " import services.segmenter.data.umd, services.segmenter.data.phrasecut;"
        " print('torch' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
