"""``promptservo segment``: one image + one prompt -> mask PNG (and optionally an overlay)."""

from __future__ import annotations

import argparse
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
    """The image with the mask tinted (alpha ~ probability), its contour and the prompt, RGB."""
    import cv2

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
    scale = max(0.4, min(h, w) / 600)
    text = prompt if len(prompt) <= 60 else prompt[:57] + "..."
    (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thickness)
    pad = max(2, thickness * 3)
    cv2.rectangle(out, (0, 0), (min(w, tw + 2 * pad), th + base + 2 * pad), (0, 0, 0), -1)
    cv2.putText(
        out,
        text,
        (pad, pad + th),
        cv2.FONT_HERSHEY_SIMPLEX,
        scale,
        (255, 255, 255),
        thickness,
        cv2.LINE_AA,
    )
    return out


def _write(path: Path, image: np.ndarray) -> None:
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), image):
        raise CliError(f"could not write {path} (use a .png name in a writable folder)")


def run_segment_command(args: argparse.Namespace) -> int:
    import cv2
    import torch

    from services.segmenter.checkpoint import CheckpointError
    from services.segmenter.inference import MODEL_ENV, Segmenter, default_model_dir

    ckpt = Path(args.checkpoint) if args.checkpoint else default_model_dir()
    if not ckpt.is_dir():
        hint = (
            "pass --checkpoint DIR"
            if args.checkpoint
            else (f"the default model is not trained yet; pass --checkpoint DIR or set {MODEL_ENV}")
        )
        raise CliError(f"checkpoint folder {ckpt} does not exist ({hint})")
    bgr = cv2.imread(str(args.image), cv2.IMREAD_COLOR)
    if bgr is None:
        raise CliError(f"cannot read image {args.image} (missing or not an image file)")
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    try:
        device = torch.device(args.device)
    except (RuntimeError, ValueError) as exc:
        raise CliError(f"bad --device {args.device!r}: {exc}") from exc
    if device.type == "cuda" and not torch.cuda.is_available():
        raise CliError(f"--device {args.device}: CUDA is not available here; use --device cpu")
    try:
        segmenter = Segmenter.load(ckpt, device=device)
    except CheckpointError as exc:
        raise CliError(str(exc)) from exc
    prob = segmenter.predict([rgb], [args.prompt])[0]
    mask = np.clip(np.rint(prob * 255.0), 0, 255).astype(np.uint8)
    out = Path(args.out)
    _write(out, mask)
    print(f"wrote {out} ({mask.shape[1]}x{mask.shape[0]}, {(prob >= 0.5).mean():.1%} above 0.5)")
    if args.overlay:
        overlay = render_overlay(rgb, prob, args.prompt)
        _write(Path(args.overlay), cv2.cvtColor(overlay, cv2.COLOR_RGB2BGR))
        print(f"wrote {args.overlay}")
    return 0
