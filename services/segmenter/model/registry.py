"""Registries of decoders and backbones, and ``build_model`` (timm/open_clip style).

Backbones resolve, in order: a name shipped in ``services/segmenter/backbones/*.json``, a path
to such a JSON file, an open_clip architecture name (``open_clip.list_models()``, e.g.
"ViT-B-16"), or a dict/:class:`BackboneConfig`. Decoder hyper-parameters are dataclasses
(``<Model>Config``); keyword overrides to :func:`build_model` replace their fields, after the
variant's defaults and its per-backbone defaults (small widths for the tiny CPU backbones).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from services.segmenter.model.config import BackboneConfig, ModelConfig

if TYPE_CHECKING:
    from services.segmenter.model.base import SegmentationModel

BACKBONE_DIR = Path(__file__).resolve().parent.parent / "backbones"
DEFAULT_BACKBONE = "tabletop-tiny"


@dataclass(frozen=True)
class ModelSpec:
    name: str
    cls: type
    config_cls: type
    defaults: Mapping[str, Any] = field(default_factory=dict)
    backbone_defaults: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)


_MODELS: dict[str, ModelSpec] = {}
_EXTRA_BACKBONES: dict[str, BackboneConfig] = {}


def register_model(
    name: str,
    config_cls: type,
    *,
    defaults: Mapping[str, Any] | None = None,
    backbone_defaults: Mapping[str, Mapping[str, Any]] | None = None,
) -> Callable[[type], type]:
    """Class decorator; stack it to register several variants of one class."""

    def deco(cls: type) -> type:
        if name in _MODELS:
            raise ValueError(f"model {name!r} is already registered")
        _MODELS[name] = ModelSpec(
            name, cls, config_cls, dict(defaults or {}), dict(backbone_defaults or {})
        )
        return cls

    return deco


def register_backbone(config: BackboneConfig) -> None:
    """Make a backbone config available by ``config.name`` (in-process only)."""
    _EXTRA_BACKBONES[config.name] = config


def list_models() -> list[str]:
    """Names accepted by :func:`build_model`."""
    return sorted(_MODELS)


@functools.cache
def _shipped_backbones() -> dict[str, BackboneConfig]:
    return {p.stem: BackboneConfig.from_json(p) for p in sorted(BACKBONE_DIR.glob("*.json"))}


@functools.cache
def _open_clip_vits() -> tuple[str, ...]:
    import open_clip

    names = []
    for name in open_clip.list_models():
        cfg = open_clip.get_model_config(name)
        if not cfg or "multimodal_cfg" in cfg:
            continue
        try:
            BackboneConfig.from_dict(cfg, name=name)
        except (ValueError, TypeError):
            continue
        names.append(name)
    return tuple(names)


def list_backbones(include_open_clip: bool = True) -> list[str]:
    """Shipped backbone names, then open_clip ViT architectures that can be tapped."""
    own = sorted({*_shipped_backbones(), *_EXTRA_BACKBONES})
    if not include_open_clip:
        return own
    return own + [n for n in _open_clip_vits() if n not in own]


def resolve_backbone(spec: str | Path | Mapping[str, Any] | BackboneConfig) -> BackboneConfig:
    """Turn a backbone name, JSON path, open_clip name or dict into a :class:`BackboneConfig`."""
    if isinstance(spec, BackboneConfig):
        return spec
    if isinstance(spec, Mapping):
        return BackboneConfig.from_dict(spec)
    key = str(spec)
    if key in _EXTRA_BACKBONES:
        return _EXTRA_BACKBONES[key]
    if key in _shipped_backbones():
        return _shipped_backbones()[key]
    path = Path(key)
    if path.suffix == ".json" and path.is_file():
        return BackboneConfig.from_json(path)
    import open_clip

    cfg = open_clip.get_model_config(key)
    if cfg is not None:
        return BackboneConfig.from_dict(cfg, name=key)
    raise ValueError(
        f"unknown backbone {key!r}: use one of {list_backbones(include_open_clip=False)}, an "
        "open_clip ViT name (services.segmenter.list_backbones()), or a JSON file with "
        "embed_dim/vision_cfg/text_cfg"
    )


def _spec(name: str) -> ModelSpec:
    try:
        return _MODELS[name]
    except KeyError:
        raise ValueError(f"unknown model {name!r}; choose from {list_models()}") from None


def _decoder_config(spec: ModelSpec, backbone: BackboneConfig, kwargs: Mapping[str, Any]) -> Any:
    valid = {f.name for f in dataclasses.fields(spec.config_cls)}
    unknown = sorted(set(kwargs) - valid)
    if unknown:
        raise TypeError(f"{spec.name}: unknown option(s) {unknown}; valid: {sorted(valid)}")
    return spec.config_cls(**kwargs).resolve(backbone)


def build_model(
    name: str,
    backbone: str | Path | Mapping[str, Any] | BackboneConfig = DEFAULT_BACKBONE,
    *,
    pretrained: str | Path | None = None,
    finetune: bool = False,
    input_size: int | tuple[int, int] | None = None,
    **overrides: Any,
) -> SegmentationModel:
    """Build a segmentation model by variant name (see :func:`list_models`).

    ``pretrained`` is a local CLIP weights file for the backbone (never downloaded); without it
    the backbone is randomly initialised. ``input_size`` is the native inference size (default:
    the backbone's image size; e.g. 352 on a 224 backbone as in CLIPSeg). ``overrides`` set
    fields of the variant's config dataclass (e.g. ``widths=(64, 128, 256, 512)``).
    """
    spec = _spec(name)
    bcfg = resolve_backbone(backbone)
    kwargs = {**spec.defaults, **spec.backbone_defaults.get(bcfg.name, {}), **overrides}
    dcfg = _decoder_config(spec, bcfg, kwargs)
    if isinstance(input_size, int):
        input_size = (input_size, input_size)
    config = ModelConfig(
        model=name,
        backbone=bcfg,
        model_kwargs=dataclasses.asdict(dcfg),
        finetune=finetune,
        input_size=input_size,
    )
    return build_from_config(config, pretrained=pretrained)


def build_from_config(
    config: ModelConfig, pretrained: str | Path | None = None
) -> SegmentationModel:
    """Rebuild exactly the model a :class:`ModelConfig` describes (weights: random/pretrained)."""
    from services.segmenter.model.backbone import ClipBackbone

    spec = _spec(config.model)
    dcfg = _decoder_config(spec, config.backbone, config.model_kwargs)
    h, w = config.native_size
    p = config.backbone.patch_size
    if h % p or w % p:
        raise ValueError(f"input_size {h}x{w} is not a multiple of the patch size {p}")
    backbone = ClipBackbone(config.backbone, pretrained=pretrained, finetune=config.finetune)
    model = spec.cls(backbone, dcfg)
    model.config = dataclasses.replace(config, model_kwargs=dataclasses.asdict(dcfg))
    return model
