"""Inference: uint8 RGB images of any size + prompts -> float32 probability maps at their size.

Images are resized (bilinear, antialiased) to the checkpoint's native input size, normalised
with its mean/std, run in batches under ``torch.inference_mode``, and the fused map is resized
back bilinearly. Text embeddings are cached per prompt (a servo loop asks the same prompt every
frame), so the text tower runs once per distinct prompt.

Backends for the image path: ``torch`` (eager) or ``onnx`` (ONNX Runtime on the CPU, the same
maps to ~1e-4 and several times faster on 2 cores, see ``ort_backend``); ``auto``, the
default of :meth:`Segmenter.load`, takes ``onnx`` on the CPU when onnxruntime is installed.

A model with a presence head (``promptservo train-presence``) also says whether the referent is
in view at all; where its presence probability is below the model's threshold the map is
returned empty, so a prompt about nothing in view ends as "target not found" instead of a false
mask (``presence_gate=False`` returns the decoder's maps as they are).
"""

from __future__ import annotations

import logging
import os
from collections import OrderedDict
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from services.segmenter.checkpoint import load_checkpoint
from services.segmenter.model.base import SegmentationModel
from services.segmenter.model.config import ModelConfig

#: The shipped model (trained separately); ``PROMPTSERVO_MODEL`` overrides it.
DEFAULT_MODEL_DIR = Path(__file__).resolve().parents[2] / "models" / "tabletop-tiny"
MODEL_ENV = "PROMPTSERVO_MODEL"

log = logging.getLogger(__name__)


def default_model_dir() -> Path:
    """``$PROMPTSERVO_MODEL`` if set, else :data:`DEFAULT_MODEL_DIR`."""
    env = os.environ.get(MODEL_ENV)
    return Path(env).expanduser() if env else DEFAULT_MODEL_DIR


class Segmenter:
    """Batched, cached inference around a :class:`SegmentationModel`."""

    def __init__(
        self,
        model: SegmentationModel,
        config: ModelConfig | None = None,
        device: str | torch.device | None = None,
        batch_size: int = 8,
        cache_size: int = 256,
        backend: str = "torch",
        presence_gate: bool = True,
    ) -> None:
        config = config or model.config
        if config is None:
            raise ValueError("the model has no config; pass config= (a ModelConfig)")
        if batch_size < 1:
            raise ValueError("batch_size must be >= 1")
        self.device = torch.device(device) if device is not None else model.device
        self.model = model.to(self.device).eval()
        self.config = config
        self.size = config.native_size
        self.batch_size = batch_size
        self.cache_size = cache_size
        #: Empty the maps whose presence probability is below the model's threshold.
        self.presence_gate = bool(presence_gate) and model.has_presence
        self._mean = torch.tensor(config.mean, device=self.device).view(1, 3, 1, 1)
        self._std = torch.tensor(config.std, device=self.device).view(1, 3, 1, 1)
        self._text: OrderedDict[str, torch.Tensor] = OrderedDict()
        self.backend = self._pick_backend(backend)
        self._ort = None
        if self.backend == "onnx":
            from services.segmenter.ort_backend import OrtForward

            try:
                self._ort = OrtForward(self.model, self.size, torch.get_num_threads())
            except Exception as exc:  # an export or runtime failure must not stop a service
                if backend == "onnx":
                    raise
                log.warning("ONNX Runtime unavailable for this model (%s); using torch", exc)
                self.backend = "torch"

    @property
    def presence_threshold(self) -> float:
        """The model's: presence probabilities below it empty the map (when the gate is on)."""
        return float(getattr(self.model, "presence_threshold", 0.5))

    def _pick_backend(self, backend: str) -> str:
        if backend not in ("auto", "torch", "onnx"):
            raise ValueError(f"backend must be 'auto', 'torch' or 'onnx', got {backend!r}")
        if backend == "torch":
            return backend
        from services.segmenter import ort_backend

        usable = self.device.type == "cpu" and ort_backend.available()
        if backend == "onnx" and not usable:
            why = "runs on the CPU only" if self.device.type != "cpu" else "is not installed"
            raise ValueError(f"backend 'onnx': onnxruntime {why}")
        return "onnx" if usable else "torch"

    @classmethod
    def load(
        cls,
        checkpoint_dir: str | Path | None = None,
        device: str | torch.device = "cpu",
        backend: str = "auto",
        **kw,
    ) -> Segmenter:
        """From a checkpoint folder (default: :func:`default_model_dir`); ONNX Runtime on the
        CPU where it is installed (``backend="torch"`` for eager PyTorch)."""
        model = load_checkpoint(checkpoint_dir or default_model_dir(), device=device)
        return cls(model, model.config, device=device, backend=backend, **kw)

    @classmethod
    def from_model(
        cls,
        model: SegmentationModel,
        config: ModelConfig | None = None,
        device: str | torch.device | None = None,
        **kw,
    ) -> Segmenter:
        return cls(model, config, device=device, **kw)

    # --- pieces ----------------------------------------------------------------------------
    @torch.inference_mode()
    def text_embeddings(self, prompts: Sequence[str]) -> torch.Tensor:
        """(B, embed_dim) embeddings, computing only prompts not yet cached (LRU)."""
        new = list(dict.fromkeys(p for p in prompts if p not in self._text))
        if new:
            emb = self.model.encode_text(self.model.tokenize(new).to(self.device))
            for p, e in zip(new, emb, strict=True):
                self._text[p] = e
        for p in prompts:
            self._text.move_to_end(p)
        out = torch.stack([self._text[p] for p in prompts])
        while len(self._text) > self.cache_size:
            self._text.popitem(last=False)
        return out

    def preprocess(self, images: Sequence[np.ndarray]) -> torch.Tensor:
        """(B, 3, h, w) normalised float32 at the native size."""
        batch = []
        for img in images:
            x = torch.from_numpy(np.ascontiguousarray(img)).to(self.device)
            x = x.permute(2, 0, 1).unsqueeze(0).float().div_(255.0)
            batch.append(
                F.interpolate(
                    x, size=self.size, mode="bilinear", align_corners=False, antialias=True
                )
            )
        return (torch.cat(batch) - self._mean) / self._std

    def fused_logits(self, x: torch.Tensor, text: torch.Tensor) -> torch.Tensor:
        """(B, 1, h, w) fused logits of preprocessed images, from the chosen backend."""
        return self.fused_with_presence(x, text)[0]

    def fused_with_presence(
        self, x: torch.Tensor, text: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Fused logits and (B,) presence logits (``None`` without a presence head)."""
        if self._ort is not None:
            return self._ort(x, text)
        maps, presence = self.model.forward_with_presence(x, text_embedding=text)
        return maps[-1], presence

    # --- the call --------------------------------------------------------------------------
    @torch.inference_mode()
    def predict(
        self, images: Sequence[np.ndarray] | np.ndarray, prompts: Sequence[str] | str
    ) -> list[np.ndarray]:
        """Probability maps (float32, H x W in [0, 1]) of the fused output, one per image.

        ``images``: uint8 RGB H x W x 3 (H x W gray and H x W x 4 RGBA are accepted), any sizes.
        ``prompts``: one per image, or a single string for all of them. With a presence head
        and the gate on, a map whose referent the model judges absent is all zeros.
        """
        return self.predict_scored(images, prompts)[0]

    @torch.inference_mode()
    def predict_scored(
        self, images: Sequence[np.ndarray] | np.ndarray, prompts: Sequence[str] | str
    ) -> tuple[list[np.ndarray], list[float | None]]:
        """:meth:`predict` plus each prompt's presence probability (``None`` per image for a
        model without a presence head)."""
        if isinstance(images, np.ndarray) and images.ndim in (2, 3) and images.dtype == np.uint8:
            images = [images]
        images = [_as_rgb(img, i) for i, img in enumerate(images)]
        if isinstance(prompts, str):
            prompts = [prompts] * len(images)
        prompts = list(prompts)
        if len(prompts) != len(images):
            raise ValueError(f"{len(images)} images but {len(prompts)} prompts")
        out: list[np.ndarray] = []
        scores: list[float | None] = []
        for start in range(0, len(images), self.batch_size):
            chunk = images[start : start + self.batch_size]
            x = self.preprocess(chunk)
            text = self.text_embeddings(prompts[start : start + self.batch_size])
            logits, presence = self.fused_with_presence(x, text)
            probs = logits.float().sigmoid()
            present = presence.float().sigmoid() if presence is not None else None
            for i, (img, p) in enumerate(zip(chunk, probs, strict=True)):
                score = None if present is None else float(present[i])
                scores.append(score)
                if self.presence_gate and score is not None and score < self.presence_threshold:
                    out.append(np.zeros(img.shape[:2], np.float32))
                    continue
                full = F.interpolate(
                    p[None], size=img.shape[:2], mode="bilinear", align_corners=False
                )
                out.append(full[0, 0].clamp_(0, 1).cpu().numpy().astype(np.float32, copy=False))
        return out, scores

    __call__ = predict


def _as_rgb(img: np.ndarray, index: int) -> np.ndarray:
    if not isinstance(img, np.ndarray) or img.dtype != np.uint8:
        got = f"{img.dtype} array" if isinstance(img, np.ndarray) else type(img).__name__
        raise TypeError(f"image {index}: expected a uint8 numpy array, got {got}")
    if img.ndim == 2:
        return np.repeat(img[:, :, None], 3, axis=2)
    if img.ndim == 3 and img.shape[2] in (3, 4):
        return img[:, :, :3]
    raise ValueError(f"image {index}: expected H x W x 3 RGB, got shape {img.shape}")
