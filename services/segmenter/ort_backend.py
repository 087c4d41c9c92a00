"""ONNX Runtime for the image path of a segmentation model on the CPU.

Why: the shipped model is small enough that eager PyTorch spends most of a frame between
operators (layout copies, separate norm and activation kernels). Exported once to ONNX,
ONNX Runtime fuses them; on 2 cores it runs the same fused map several times faster
(docs/benchmarks.md), within ~1e-4 of eager PyTorch.

Only ``images, text embedding -> fused logits`` (and, for a model with a presence head, its
presence logits as a second output) is exported, with a free batch axis and the
checkpoint's native size fixed; the text tower stays in PyTorch behind the prompt cache. The
export takes seconds, so the graph is cached on disk (``$PROMPTSERVO_CACHE``, else
``$XDG_CACHE_HOME/promptservo`` or ``~/.cache/promptservo``), keyed by a hash of the weights,
the size and the torch/onnxruntime versions; the file is written atomically.
"""

from __future__ import annotations

import hashlib
import io
import logging
import os
import tempfile
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from services.segmenter.model.base import SegmentationModel

log = logging.getLogger(__name__)

CACHE_ENV = "PROMPTSERVO_CACHE"
_EXPORT_FORMAT = 3  # bump when the exported graph changes


def available() -> bool:
    """Whether onnxruntime and onnx (torch's exporter writes with it) can be imported; both
    are in the ``segmenter`` extra."""
    try:
        import onnx  # noqa: F401
        import onnxruntime  # noqa: F401
    except ImportError:
        return False
    return True


def cache_dir() -> Path:
    if env := os.environ.get(CACHE_ENV):
        return Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "promptservo"


class _FusedLogits(nn.Module):
    """``forward_logits(...)[-1]`` (plus presence logits where the model has a head) at one
    input size, the positional embedding a constant."""

    def __init__(self, model: SegmentationModel, size: tuple[int, int]) -> None:
        super().__init__()
        self.model = model
        backbone = model.backbone
        self._pos = backbone.positional_embedding(backbone.grid_for(*size)).detach().clone()

    def forward(
        self, images: torch.Tensor, text: torch.Tensor
    ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        backbone = self.model.backbone
        # The antialiased bicubic resize of the positional embedding has no ONNX operator; at
        # a fixed size it is a constant, so the traced graph reads the precomputed one.
        backbone.positional_embedding = lambda grid: self._pos
        try:
            maps, presence = self.model.forward_with_presence(images, text_embedding=text)
            return maps[-1] if presence is None else (maps[-1], presence)
        finally:
            del backbone.positional_embedding


def _key(model: SegmentationModel, size: tuple[int, int]) -> str:
    import onnxruntime

    h = hashlib.sha256()
    h.update(repr((_EXPORT_FORMAT, size, torch.__version__, onnxruntime.__version__)).encode())
    for name, tensor in model.state_dict().items():
        h.update(name.encode())
        h.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:32]


def export_onnx(model: SegmentationModel, size: tuple[int, int], embed_dim: int) -> bytes:
    """The fused-logits graph as ONNX bytes (batch axis free)."""
    wrapper = _FusedLogits(model, size).eval()
    images = torch.zeros(2, 3, *size)
    text = torch.zeros(2, embed_dim)
    buf = io.BytesIO()
    fastpath = torch.backends.mha.get_fastpath_enabled()
    # nn.MultiheadAttention's inference fast path (a fused native op) has no ONNX symbolic;
    # traced without it, attention is plain matmuls and softmax that ONNX Runtime fuses again
    torch.backends.mha.set_fastpath_enabled(False)
    try:
        with torch.inference_mode(False), torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the exporter's deprecation and tracer notices
            _export(wrapper, images, text, buf, model.has_presence)
    finally:
        torch.backends.mha.set_fastpath_enabled(fastpath)
    return buf.getvalue()


def _export(
    wrapper: nn.Module,
    images: torch.Tensor,
    text: torch.Tensor,
    buf: io.BytesIO,
    presence: bool = False,
) -> None:
    outputs = ["logits", "presence"] if presence else ["logits"]
    torch.onnx.export(
        wrapper,
        (images, text),
        buf,
        input_names=["images", "text"],
        output_names=outputs,
        dynamic_axes={name: {0: "batch"} for name in ("images", "text", *outputs)},
        opset_version=18,
        dynamo=False,
    )


def _cached_onnx(model: SegmentationModel, size: tuple[int, int], embed_dim: int) -> bytes:
    path = cache_dir() / "onnx" / f"{_key(model, size)}.onnx"
    if path.is_file():
        return path.read_bytes()
    data = export_onnx(model, size, embed_dim)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path.parent, suffix=".tmp", delete=False) as f:
            f.write(data)
        os.replace(f.name, path)
    except OSError as exc:  # a read-only home: run from memory, export again next time
        log.warning("could not cache the ONNX graph in %s: %s", path.parent, exc)
    return data


class OrtForward:
    """Fused logits from ONNX Runtime: ``(B, 3, H, W)`` normalised images -> ``(B, 1, H, W)``,
    and (B,) presence logits (``None`` for a model without a presence head)."""

    def __init__(self, model: SegmentationModel, size: tuple[int, int], threads: int) -> None:
        import onnxruntime as ort

        embed_dim = int(model.backbone.embed_dim)
        data = _cached_onnx(model, tuple(size), embed_dim)
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = max(1, threads)
        opts.inter_op_num_threads = 1
        # Idle worker threads sleep instead of spinning (PROMPTSERVO_ORT_SPIN=1 spins): on a
        # CPU shared with the sim, composer and servo, spinning threads took cycles from them
        # and from each other: in bench/pipeline.py the forward pass took 64 -> 47 ms (p50)
        # and the loop ran 8.4 -> 10.8 steps/s with spinning off (docs/benchmarks.md).
        if os.environ.get("PROMPTSERVO_ORT_SPIN", "0") != "1":
            opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.log_severity_level = 3  # warnings about unused initialisers are noise here
        self.session = ort.InferenceSession(data, opts, providers=["CPUExecutionProvider"])
        self.size = tuple(size)

    def __call__(
        self, images: torch.Tensor, text: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        feeds = {
            "images": np.ascontiguousarray(images.float().cpu().numpy()),
            "text": np.ascontiguousarray(text.float().cpu().numpy()),
        }
        out = self.session.run(None, feeds)
        return torch.from_numpy(out[0]), torch.from_numpy(out[1]) if len(out) > 1 else None
