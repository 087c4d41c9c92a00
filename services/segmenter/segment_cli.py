"""``promptservo segment``: images + prompts -> mask PNGs (and optionally overlays), one model load.

Every argument is checked before the model is loaded (an empty prompt, an unreadable image, a
missing checkpoint fail at once, with no OpenCV warning first), then all pairs go through
:meth:`Segmenter.predict` in batches.
"""

from __future__ import annotations

import argparse
import os
import re
from pathlib import Path

import numpy as np

from services.cli import CliError


def render_overlay(
    image_rgb: np.ndarray,
    prob: np.ndarray,
    prompt: str,
    threshold: float = 0.5,
    color: tuple[int, int, int] = (255, 48, 48),
) -> np.ndarray:
    """The image with the mask tinted (alpha ~ probability), its contour and the prompt, RGB.

    The prompt is wrapped onto as many lines as the image width needs, never clipped.
    """
    import cv2

    from services.composer.overlay import wrap_text

    if prob.shape != image_rgb.shape[:2]:
        raise ValueError(f"mask {prob.shape} does not match image {image_rgb.shape[:2]}")
    img = image_rgb.astype(np.float32)
    alpha = 0.55 * np.clip(prob, 0.0, 1.0)[..., None]
    out = (img * (1 - alpha) + np.asarray(color, np.float32) * alpha).round().astype(np.uint8)
    h, w = out.shape[:2]
    thickness = max(1, round(min(h, w) / 200))
    binary = (prob >= threshold).astype(np.uint8)
    contours, _ = cv2.findContours(binary, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    cv2.drawContours(out, contours, -1, (255, 255, 0), thickness, lineType=cv2.LINE_AA)
    scale = max(0.35, min(h, w) / 600)
    pad = max(2, thickness * 3)
    lines = wrap_text(prompt, max(1, w - 2 * pad), scale, thickness)
    (_, th), base = cv2.getTextSize("Ag", cv2.FONT_HERSHEY_SIMPLEX, scale, thickness)
    step = th + base + pad
    widest = max(
        cv2.getTextSize(t, cv2.FONT_HERSHEY_SIMPLEX, scale, thickness)[0][0] for t in lines
    )
    cv2.rectangle(out, (0, 0), (min(w, widest + 2 * pad), step * len(lines) + pad), (0, 0, 0), -1)
    for i, text in enumerate(lines):
        cv2.putText(
            out,
            text,
            (pad, pad + th + i * step),
            cv2.FONT_HERSHEY_SIMPLEX,
            scale,
            (255, 255, 255),
            thickness,
            cv2.LINE_AA,
        )
    return out


def check_prompt(prompt: str) -> str:
    """The prompt stripped; :class:`CliError` for an empty one (the gateway refuses it too)."""
    text = (prompt or "").strip()
    if not text:
        raise CliError("prompt is empty: say what to segment, e.g. --prompt 'the yellow banana'")
    return text


def read_image(path: str | Path) -> np.ndarray:
    """RGB uint8 of an image file; :class:`CliError` naming the problem, OpenCV kept quiet."""
    import cv2

    p = Path(path)
    if not p.exists():
        raise CliError(f"cannot read image {p}: no such file")
    if not p.is_file():
        raise CliError(f"cannot read image {p}: not a file")
    if not os.access(p, os.R_OK):
        raise CliError(f"cannot read image {p}: permission denied")
    bgr = cv2.imread(str(p), cv2.IMREAD_COLOR)
    if bgr is None:
        raise CliError(f"cannot read image {p}: not an image file OpenCV can decode")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def pair_up(images: list[str], prompts: list[str]) -> list[tuple[str, str]]:
    """(image, prompt) pairs: one prompt for every image, every prompt on one image, or 1:1."""
    if len(prompts) == 1:
        return [(img, prompts[0]) for img in images]
    if len(images) == 1:
        return [(images[0], p) for p in prompts]
    if len(images) == len(prompts):
        return list(zip(images, prompts, strict=True))
    raise CliError(
        f"{len(images)} --image and {len(prompts)} --prompt: give one prompt for all images, "
        "one image for all prompts, or as many of each (paired in order)"
    )


def _slug(text: str) -> str:
    slug = re.sub(r"[^A-Za-z0-9]+", "-", text).strip("-").lower()
    return slug[:48] or "prompt"


def output_paths(
    pairs: list[tuple[str, str]], out: str, overlay: str | None
) -> list[tuple[Path, Path | None]]:
    """Where each pair's mask (and overlay) goes: the given files for one pair, else folders.

    With several pairs ``--out`` (and ``--overlay``) name folders, and the files are
    ``<image stem>-<prompt slug>.png`` (``-overlay.png``); a clash is numbered.
    """
    if len(pairs) == 1:
        return [(Path(out), Path(overlay) if overlay else None)]
    if Path(out).suffix.lower() == ".png":
        raise CliError(f"--out {out}: with {len(pairs)} image/prompt pairs, give a folder")
    seen: dict[str, int] = {}
    paths = []
    for img, prompt in pairs:
        name = f"{Path(img).stem}-{_slug(prompt)}"
        seen[name] = seen.get(name, 0) + 1
        if seen[name] > 1:
            name = f"{name}-{seen[name]}"
        paths.append(
            (
                Path(out) / f"{name}.png",
                Path(overlay) / f"{name}-overlay.png" if overlay else None,
            )
        )
    return paths


def _write(path: Path, image: np.ndarray) -> None:
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), image):
        raise CliError(f"could not write {path} (use a .png name in a writable folder)")


def _listed(value: str | list[str]) -> list[str]:
    return [value] if isinstance(value, str) else list(value)


def run_segment_command(args: argparse.Namespace) -> int:
    import cv2

    # errors only: a failed imread must not print a warning before ours
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
    prompts = [check_prompt(p) for p in _listed(args.prompt)]
    images = _listed(args.image)
    pairs = pair_up(images, prompts)
    ckpt = Path(args.checkpoint) if args.checkpoint else None
    from services.segmenter.inference import MODEL_ENV, default_model_dir

    ckpt = ckpt or default_model_dir()
    if not ckpt.is_dir():
        hint = (
            "pass --checkpoint DIR"
            if args.checkpoint
            else (f"the default model is not trained yet; pass --checkpoint DIR or set {MODEL_ENV}")
        )
        raise CliError(f"checkpoint folder {ckpt} does not exist ({hint})")
    rgbs = {img: read_image(img) for img in dict.fromkeys(images)}  # each file read once
    outputs = output_paths(pairs, args.out, args.overlay)

    import torch

    from services.segmenter.checkpoint import CheckpointError
    from services.segmenter.inference import Segmenter

    try:
        device = torch.device(args.device)
    except (RuntimeError, ValueError) as exc:
        raise CliError(f"bad --device {args.device!r}: {exc}") from exc
    if device.type == "cuda" and not torch.cuda.is_available():
        raise CliError(f"--device {args.device}: CUDA is not available here; use --device cpu")
    try:
        segmenter = Segmenter.load(ckpt, device=device, batch_size=getattr(args, "batch_size", 8))
    except CheckpointError as exc:
        raise CliError(str(exc)) from exc
    probs, presence = segmenter.predict_scored(
        [rgbs[img] for img, _ in pairs], [p for _, p in pairs]
    )
    for (img, prompt), prob, score, (out, overlay) in zip(
        pairs, probs, presence, outputs, strict=True
    ):
        mask = np.clip(np.rint(prob * 255.0), 0, 255).astype(np.uint8)
        _write(out, mask)
        share = f"{(prob >= 0.5).mean():.1%} above 0.5"
        if score is not None and segmenter.presence_gate and score < segmenter.presence_threshold:
            share = f"empty: not in view, presence {score:.3f} < {segmenter.presence_threshold:.3f}"
        elif score is not None:
            share += f", presence {score:.3f}"
        print(f"wrote {out} ({mask.shape[1]}x{mask.shape[0]}, {share}; {img}: {prompt!r})")
        if overlay is not None:
            _write(
                overlay, cv2.cvtColor(render_overlay(rgbs[img], prob, prompt), cv2.COLOR_RGB2BGR)
            )
            print(f"wrote {overlay}")
    return 0
