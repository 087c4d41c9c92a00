"""Data specs: one string names a dataset and its options, for CLIs and checkpoint configs.

Forms (options after the first part are ``key=value``, in any order)::

    workspace:seed=S,n=N[,size=224][,split=train|test][,p_negative=0.2][,p_hard=0]
              [,grammar=basic|rich][,wording=template|heldout][,absent=0|1][,fresh=0|1]
    phrasecut:ROOT[,split=train|val|test|miniv][,p_negative=0.2][,p_template=0.5]
    umd:ROOT[,split=train|val|test|all][,protocol=category|novel][,stride=1][,p_negative=0.2]

ROOT is a local folder (nothing downloads); it may not contain a comma. ``format_spec``
writes a spec back in the same syntax so a checkpoint can record exactly what it saw.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any

from services.segmenter.data.phrasecut import PHRASECUT_SPLITS, PhraseCutDataset
from services.segmenter.data.umd import UMD_PROTOCOLS, UMD_SPLITS, UMDDataset

if TYPE_CHECKING:  # the workspace loader imports the simulator's world package
    from services.segmenter.data.workspace import WorkspaceDataset

WORKSPACE_SPLITS: tuple[str, ...] = ("train", "test")

VALID_FORMS = (
    "valid data specs:\n"
    "  workspace:seed=S,n=N[,size=224][,split=train|test][,p_negative=0.2][,p_hard=0]"
    "[,grammar=basic|rich][,wording=template|heldout][,absent=0|1][,fresh=0|1]\n"
    "  phrasecut:ROOT[,split=train|val|test|miniv][,p_negative=0.2][,p_template=0.5]\n"
    "  umd:ROOT[,split=train|val|test|all][,protocol=category|novel][,stride=1]"
    "[,p_negative=0.2]"
)


class SpecError(ValueError):
    """A data spec that cannot be parsed; the message names the bad part and the valid forms."""

    def __init__(self, spec: str, problem: str) -> None:
        super().__init__(f"bad data spec {spec!r}: {problem}\n{VALID_FORMS}")
        self.spec = spec
        self.problem = problem


@dataclass(frozen=True)
class WorkspaceSpec:
    """Procedural tabletop views rendered by ``services.world`` (seed and count fixed)."""

    seed: int
    n: int
    size: int = 224
    split: str = "train"
    p_negative: float = 0.2
    p_hard: float = 0.0
    grammar: str = "basic"
    wording: str = "template"
    absent: int = 0
    fresh: int = 0


@dataclass(frozen=True)
class PhraseCutSpec:
    """VGPhraseCut_v0 under a local root."""

    root: Path
    split: str = "train"
    p_negative: float = 0.2
    p_template: float = 0.5


@dataclass(frozen=True)
class UMDSpec:
    """UMD part-affordance tools under a local root."""

    root: Path
    split: str = "train"
    protocol: str = "category"
    stride: int = 1
    p_negative: float = 0.2


DataSpec = WorkspaceSpec | PhraseCutSpec | UMDSpec

_SCHEMES: dict[str, type[WorkspaceSpec] | type[PhraseCutSpec] | type[UMDSpec]] = {
    "workspace": WorkspaceSpec,
    "phrasecut": PhraseCutSpec,
    "umd": UMDSpec,
}
_CHOICES: dict[str, tuple[str, ...]] = {
    "workspace.split": WORKSPACE_SPLITS,
    "workspace.grammar": ("basic", "rich"),
    "workspace.wording": ("template", "heldout"),
    "phrasecut.split": PHRASECUT_SPLITS,
    "umd.split": UMD_SPLITS,
    "umd.protocol": tuple(UMD_PROTOCOLS),
}
_MIN_INT = {"n": 1, "size": 16, "stride": 1, "seed": 0}
_MAX_INT = {"absent": 1, "fresh": 1}  # flags


def _convert(spec: str, scheme: str, key: str, raw: str, annotation: Any) -> Any:
    where = f"option {key}={raw!r}"
    if annotation in (int, "int"):
        try:
            value = int(raw)
        except ValueError:
            raise SpecError(spec, f"{where} must be an integer") from None
        lo = _MIN_INT.get(key, 0)
        if value < lo:
            raise SpecError(spec, f"{where} must be >= {lo}")
        if key in _MAX_INT and value > _MAX_INT[key]:
            raise SpecError(spec, f"{where} is a flag: 0 or 1")
        return value
    if annotation in (float, "float"):
        try:
            value = float(raw)
        except ValueError:
            raise SpecError(spec, f"{where} must be a number") from None
        if not 0.0 <= value <= 1.0:
            raise SpecError(spec, f"{where} is a probability: it must lie in [0, 1]")
        return value
    choices = _CHOICES.get(f"{scheme}.{key}")
    if choices is not None and raw not in choices:
        raise SpecError(spec, f"{where} must be one of {'|'.join(choices)}")
    return raw


def parse_spec(spec: str) -> DataSpec:
    """Parse a data spec string into its typed dataclass (see the module docstring)."""
    text = spec.strip()
    scheme, sep, rest = text.partition(":")
    scheme = scheme.strip().lower()
    if not sep:
        raise SpecError(spec, "missing 'scheme:' prefix (workspace:, phrasecut: or umd:)")
    cls = _SCHEMES.get(scheme)
    if cls is None:
        raise SpecError(spec, f"unknown dataset {scheme!r}; known: {', '.join(_SCHEMES)}")
    parts = [p.strip() for p in rest.split(",")] if rest.strip() else []
    values: dict[str, Any] = {}
    if cls is not WorkspaceSpec:
        if not parts or not parts[0] or "=" in parts[0]:
            raise SpecError(spec, f"{scheme} needs a ROOT folder right after '{scheme}:'")
        values["root"] = Path(parts.pop(0)).expanduser()
    annotations = {f.name: f.type for f in fields(cls)}
    for part in parts:
        key, eq, raw = part.partition("=")
        key, raw = key.strip(), raw.strip()
        if not part:
            raise SpecError(spec, "empty option (two commas in a row or a trailing comma)")
        if not eq or not key or not raw:
            raise SpecError(spec, f"option {part!r} is not key=value")
        if key not in annotations or key == "root":
            known = ", ".join(k for k in annotations if k != "root")
            raise SpecError(spec, f"unknown option {key!r} for {scheme}; known: {known}")
        if key in values:
            raise SpecError(spec, f"option {key!r} given twice")
        values[key] = _convert(spec, scheme, key, raw, annotations[key])
    if cls is WorkspaceSpec:
        missing = [k for k in ("seed", "n") if k not in values]
        if missing:
            raise SpecError(spec, f"workspace needs {' and '.join(missing)} (e.g. seed=0,n=1000)")
    return cls(**values)


def format_spec(spec: DataSpec) -> str:
    """The spec string for a parsed spec (``parse_spec(format_spec(s)) == s``)."""
    scheme = next(name for name, cls in _SCHEMES.items() if isinstance(spec, cls))
    parts: list[str] = []
    for f in fields(spec):
        value = getattr(spec, f.name)
        parts.append(str(value) if f.name == "root" else f"{f.name}={value}")
    return f"{scheme}:{','.join(parts)}"


def open_dataset(
    spec: DataSpec | str,
    *,
    train: bool,
    seed: int = 0,
    cache: str | Path | None = None,
    progress: bool = True,
) -> PhraseCutDataset | UMDDataset | WorkspaceDataset:
    """The dataset a spec names, as an indexable sequence of ``Sample`` s.

    ``train=True``: each access draws one prompt (and a negative with the spec's probability)
    from a generator seeded by (seed, epoch, index); call ``set_epoch`` each epoch.
    ``train=False``: the paper's test protocol, deterministic for the seed; where a dataset
    has affordance annotations (UMD, workspace), each image/referent gives two consecutive
    samples, one object-oriented and one affordance-enriched, sharing a ``source_id``.
    ``cache`` (workspace only) is a folder that keeps rendered views between runs.
    """
    parsed = parse_spec(spec) if isinstance(spec, str) else spec
    if isinstance(parsed, WorkspaceSpec):
        from services.segmenter.data.workspace import WorkspaceDataset

        return WorkspaceDataset(
            seed=parsed.seed,
            n=parsed.n,
            size=parsed.size,
            split=parsed.split,
            p_negative=parsed.p_negative,
            p_hard=parsed.p_hard,
            train=train,
            prompt_seed=seed,
            cache=cache,
            progress=progress,
            grammar=parsed.grammar,
            wording=parsed.wording,
            absent=bool(parsed.absent),
            fresh=bool(parsed.fresh),
        )
    if cache is not None:
        raise ValueError("cache applies to workspace specs only (real images are read as is)")
    if isinstance(parsed, PhraseCutSpec):
        return PhraseCutDataset(
            parsed.root,
            parsed.split,
            train=train,
            seed=seed,
            p_negative=parsed.p_negative,
            p_template=parsed.p_template,
        )
    if isinstance(parsed, UMDSpec):
        return UMDDataset(
            parsed.root,
            parsed.split,
            train=train,
            seed=seed,
            p_negative=parsed.p_negative,
            protocol=parsed.protocol,
            stride=parsed.stride,
        )
    raise TypeError(f"not a data spec: {spec!r}")
