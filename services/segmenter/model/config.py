"""Configuration dataclasses of the segmenter model family.

Two layers, as in open_clip/timm: a :class:`BackboneConfig` that is exactly an open_clip CLIP
architecture (``embed_dim``/``vision_cfg``/``text_cfg``, the same JSON schema as open_clip's
``model_configs``) plus the image normalisation, and a :class:`ModelConfig` that names a decoder
variant, its keyword arguments and the native input size. ``ModelConfig.to_dict()`` is what a
checkpoint's ``config.json`` holds, so a checkpoint folder rebuilds without any registry lookup
or download.
"""

from __future__ import annotations

import copy
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

# open_clip.constants, repeated so that reading a config never imports torch.
OPENAI_MEAN: tuple[float, float, float] = (0.48145466, 0.4578275, 0.40821073)
OPENAI_STD: tuple[float, float, float] = (0.26862954, 0.26130258, 0.27577711)

CONFIG_FORMAT = "promptservo-segmenter"
CONFIG_VERSION = 1


def _pair(value: int | Sequence[int]) -> tuple[int, int]:
    if isinstance(value, int):
        return (value, value)
    h, w = value
    return (int(h), int(w))


@dataclass(frozen=True)
class BackboneConfig:
    """An open_clip CLIP architecture plus the normalisation its weights expect.

    ``vision_cfg``/``text_cfg`` are passed verbatim to ``open_clip.CLIP`` so every open_clip
    ViT config works; only the keys read here (width, layers, patch_size, ...) are interpreted.
    """

    name: str
    embed_dim: int
    vision_cfg: dict[str, Any]
    text_cfg: dict[str, Any]
    quick_gelu: bool = False
    custom_text: bool = False
    clip_kwargs: dict[str, Any] = field(default_factory=dict)
    mean: tuple[float, float, float] = OPENAI_MEAN
    std: tuple[float, float, float] = OPENAI_STD
    stem: str = "patch"
    """How pixels become tokens: ``patch`` is CLIP's one strided ``patch_size`` convolution;
    ``conv`` a stack of 3x3 stride-2 convolutions to the same token grid (Xiao et al. 2021,
    "Early convolutions help transformers see better"), for towers trained from scratch.
    Everything after the stem is the same ViT, so the decoder and taps do not change."""

    # Keys of an open_clip model config that are not CLIP constructor arguments.
    _NON_CLIP_KEYS = ("embed_dim", "vision_cfg", "text_cfg", "quick_gelu", "custom_text")
    STEMS = ("patch", "conv")

    def __post_init__(self) -> None:
        v = self.vision_cfg
        if v.get("timm_model_name") or not isinstance(v.get("layers", 12), int):
            raise ValueError(
                f"backbone {self.name!r}: only open_clip's own ViT vision towers are supported "
                "(no timm_model_name, integer 'layers'); ResNet and timm towers have no "
                "per-block token taps"
            )
        if self.text_cfg.get("hf_model_name") or self.text_cfg.get("hf_tokenizer_name"):
            raise ValueError(
                f"backbone {self.name!r}: Hugging Face text towers/tokenizers need a download; "
                "use a CLIP config with open_clip's built-in BPE tokenizer"
            )
        if self.stem not in self.STEMS:
            raise ValueError(
                f"backbone {self.name!r}: stem must be one of {', '.join(self.STEMS)}, "
                f"got {self.stem!r}"
            )
        p = self.patch_size
        if self.stem == "conv" and (p < 4 or p & (p - 1)):
            raise ValueError(
                f"backbone {self.name!r}: a conv stem halves the image per layer, so "
                f"patch_size must be a power of two >= 4, got {p}"
            )
        if self.image_size[0] % self.patch_size or self.image_size[1] % self.patch_size:
            raise ValueError(
                f"backbone {self.name!r}: image_size {self.image_size} is not a multiple of "
                f"patch_size {self.patch_size}"
            )

    # --- derived facts -------------------------------------------------------------------
    @property
    def width(self) -> int:
        return int(self.vision_cfg.get("width", 768))

    @property
    def layers(self) -> int:
        return int(self.vision_cfg.get("layers", 12))

    @property
    def patch_size(self) -> int:
        return int(self.vision_cfg.get("patch_size", 16))

    @property
    def image_size(self) -> tuple[int, int]:
        return _pair(self.vision_cfg.get("image_size", 224))

    @property
    def grid_size(self) -> tuple[int, int]:
        h, w = self.image_size
        return (h // self.patch_size, w // self.patch_size)

    @property
    def context_length(self) -> int:
        return int(self.text_cfg.get("context_length", 77))

    def default_taps(self, fractions: Sequence[float], offset: int = 0) -> tuple[int, ...]:
        """1-based block numbers at the given fractions of the depth (``offset`` added)."""
        depth = self.layers
        taps = tuple(min(depth, max(1, math.ceil(f * depth - 1e-9) + offset)) for f in fractions)
        if len(set(taps)) != len(taps):
            raise ValueError(f"backbone {self.name!r} with {depth} blocks is too shallow for taps")
        return taps

    # --- (de)serialisation ---------------------------------------------------------------
    def open_clip_kwargs(self) -> dict[str, Any]:
        """Constructor arguments for ``open_clip.CLIP`` / ``CustomTextCLIP``."""
        kwargs = copy.deepcopy(self.clip_kwargs)
        kwargs.update(
            embed_dim=self.embed_dim,
            vision_cfg=copy.deepcopy(self.vision_cfg),
            text_cfg=copy.deepcopy(self.text_cfg),
            quick_gelu=self.quick_gelu,
        )
        return kwargs

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "embed_dim": self.embed_dim,
            "vision_cfg": copy.deepcopy(self.vision_cfg),
            "text_cfg": copy.deepcopy(self.text_cfg),
            "quick_gelu": self.quick_gelu,
            "custom_text": self.custom_text,
            "clip_kwargs": copy.deepcopy(self.clip_kwargs),
            "mean": list(self.mean),
            "std": list(self.std),
            **({"stem": self.stem} if self.stem != "patch" else {}),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], name: str | None = None) -> BackboneConfig:
        """Accepts both :meth:`to_dict` output and a plain open_clip model-config JSON."""
        data = copy.deepcopy(dict(data))
        missing = [k for k in ("embed_dim", "vision_cfg", "text_cfg") if k not in data]
        if missing:
            raise ValueError(f"backbone config lacks {missing} (open_clip model-config schema)")
        known = {
            "name",
            "mean",
            "std",
            "clip_kwargs",
            "preprocess_cfg",
            "stem",
            *cls._NON_CLIP_KEYS,
        }
        clip_kwargs = dict(data.get("clip_kwargs", {}))
        # Extra open_clip keys (e.g. init_logit_bias) are CLIP constructor arguments.
        clip_kwargs.update({k: v for k, v in data.items() if k not in known})
        pre = data.get("preprocess_cfg", {})
        return cls(
            name=name or data.get("name") or "custom",
            embed_dim=int(data["embed_dim"]),
            vision_cfg=dict(data["vision_cfg"]),
            text_cfg=dict(data["text_cfg"]),
            quick_gelu=bool(data.get("quick_gelu", False)),
            custom_text=bool(data.get("custom_text", False)),
            clip_kwargs=clip_kwargs,
            mean=tuple(data.get("mean", pre.get("mean", OPENAI_MEAN))),
            std=tuple(data.get("std", pre.get("std", OPENAI_STD))),
            stem=str(data.get("stem", "patch")),
        )

    @classmethod
    def from_json(cls, path: str | Path) -> BackboneConfig:
        path = Path(path)
        with path.open(encoding="utf-8") as f:
            data = json.load(f)
        return cls.from_dict(data, name=data.get("name", path.stem))


@dataclass(frozen=True)
class ModelConfig:
    """Everything needed to rebuild a segmentation model and feed it correctly."""

    model: str
    backbone: BackboneConfig
    model_kwargs: dict[str, Any] = field(default_factory=dict)
    finetune: bool = False
    input_size: tuple[int, int] | None = None  # None: the backbone's native image size

    def __post_init__(self) -> None:
        # Normalise so that configs compare equal before and after a JSON round trip.
        size = self.backbone.image_size if self.input_size is None else _pair(self.input_size)
        object.__setattr__(self, "input_size", size)

    @property
    def native_size(self) -> tuple[int, int]:
        """(H, W) images are resized to before inference."""
        assert self.input_size is not None  # set by __post_init__
        return self.input_size

    @property
    def mean(self) -> tuple[float, float, float]:
        return self.backbone.mean

    @property
    def std(self) -> tuple[float, float, float]:
        return self.backbone.std

    @property
    def context_length(self) -> int:
        return self.backbone.context_length

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": CONFIG_FORMAT,
            "version": CONFIG_VERSION,
            "model": self.model,
            "backbone": self.backbone.to_dict(),
            "model_kwargs": _jsonable(self.model_kwargs),
            "finetune": self.finetune,
            "input_size": list(self.native_size),
            "mean": list(self.mean),
            "std": list(self.std),
            "context_length": self.context_length,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ModelConfig:
        if data.get("format", CONFIG_FORMAT) != CONFIG_FORMAT:
            raise ValueError(f"not a promptservo segmenter config (format={data.get('format')!r})")
        if int(data.get("version", CONFIG_VERSION)) > CONFIG_VERSION:
            raise ValueError(
                f"config version {data['version']} is newer than this code ({CONFIG_VERSION})"
            )
        for key in ("model", "backbone"):
            if key not in data:
                raise ValueError(f"model config lacks {key!r}")
        backbone = BackboneConfig.from_dict(data["backbone"])
        size = data.get("input_size")
        return cls(
            model=str(data["model"]),
            backbone=backbone,
            model_kwargs=dict(data.get("model_kwargs", {})),
            finetune=bool(data.get("finetune", False)),
            input_size=_pair(size) if size is not None else None,
        )


def _jsonable(value: Any) -> Any:
    """Tuples become lists so that a config survives a JSON round trip unchanged."""
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    return value
