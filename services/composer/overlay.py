"""Draw what the composer saw: mask tint and contour, principal point/line, end-effector point/line,
error segments and the constraint values. Pure: returns a new image, never edits the input.

Colours are RGB triples (the frames in this project are RGB); opencv draws channel-agnostic.
"""

from __future__ import annotations

import cv2
import numpy as np

from services.composer.constraints import Composition, normalize_line

__all__ = ["draw_overlay", "wrap_text"]

Color = tuple[int, int, int]

MASK: Color = (0, 200, 0)
CONTOUR: Color = (0, 255, 0)
TARGET: Color = (255, 0, 255)
TARGET_MINOR: Color = (150, 60, 150)
EE: Color = (0, 220, 255)
ERROR: Color = (255, 230, 0)
TEXT: Color = (255, 255, 255)
ALERT: Color = (255, 60, 60)


def _full_line(img: np.ndarray, line: np.ndarray, color: Color, thickness: int) -> None:
    """Draw an infinite line clipped to the image."""
    h, w = img.shape[:2]
    l = normalize_line(line)
    centre = np.array([w / 2.0, h / 2.0])
    base = centre - (l[:2] @ centre + l[2]) * l[:2]
    d = np.array([l[1], -l[0]]) * (w + h)
    p1, p2 = base - d, base + d
    ok, a, b = cv2.clipLine(
        (0, 0, w, h), (int(round(p1[0])), int(round(p1[1]))), (int(round(p2[0])), int(round(p2[1])))
    )
    if ok:
        cv2.line(img, a, b, color, thickness, cv2.LINE_AA)


def _pt(p: np.ndarray) -> tuple[int, int]:
    return int(round(float(p[0]))), int(round(float(p[1])))


def wrap_text(text: str, width: int, scale: float, thickness: int) -> list[str]:
    """``text`` broken into lines no wider than ``width`` px in Hershey Simplex at ``scale``.

    Breaks at spaces; a word wider than the line on its own is cut between characters, so
    nothing is ever clipped at the image border.
    """
    font = cv2.FONT_HERSHEY_SIMPLEX

    def fits(s: str) -> bool:
        return cv2.getTextSize(s, font, scale, thickness)[0][0] <= width

    lines: list[str] = []
    current = ""
    for word in text.split():
        candidate = f"{current} {word}" if current else word
        if fits(candidate):
            current = candidate
            continue
        if current:
            lines.append(current)
        while not fits(word) and len(word) > 1:
            cut = len(word) - 1
            while cut > 1 and not fits(word[:cut]):
                cut -= 1
            lines.append(word[:cut])
            word = word[cut:]
        current = word
    if current:
        lines.append(current)
    return lines


def _text(img: np.ndarray, text: str, org: tuple[int, int], scale: float, color: Color) -> None:
    thick = max(1, int(round(scale * 2)))
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), thick + 2, cv2.LINE_AA)
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, color, thick, cv2.LINE_AA)


def _fmt(label: str, value: float) -> str:
    if label == "par":
        return f"par: sin {value:+.3f} ({np.degrees(np.arcsin(np.clip(value, -1, 1))):+.1f} deg)"
    return f"{label}: {value:+.1f} px"


def draw_overlay(
    rgb: np.ndarray,
    prob_map: np.ndarray | None,
    composition: Composition,
    *,
    threshold: float = 0.5,
    alpha: float = 0.35,
    show_text: bool = True,
    title: str | None = None,
    prompt: str | None = None,
) -> np.ndarray:
    """Return a copy of ``rgb`` (H, W, 3 uint8) annotated with ``composition``.

    ``prob_map`` (H, W) is tinted where ``> threshold`` and outlined; pass None to skip it.
    When the target was not found the end-effector geometry is still drawn, with the reason.
    ``title`` and ``prompt`` (shown as ``prompt: ...``) head the text; every line is wrapped to
    the image width rather than clipped.
    """
    img = np.asarray(rgb)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"rgb must be an (H, W, 3) uint8 image, got {img.shape} {img.dtype}")
    h, w = img.shape[:2]
    if composition.image_shape != (h, w):
        raise ValueError(
            f"composition was made for {composition.image_shape} but the image is {(h, w)}"
        )
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got {alpha}")
    out = img.copy()
    if prob_map is not None:
        pm = np.asarray(prob_map)
        if pm.shape != (h, w):
            raise ValueError(f"prob_map shape {pm.shape} does not match the image {(h, w)}")
        mask = pm > threshold
        if mask.any():
            tinted = out.astype(np.float32)
            tinted[mask] = (1 - alpha) * tinted[mask] + alpha * np.array(MASK, np.float32)
            out = np.clip(tinted + 0.5, 0, 255).astype(np.uint8)
            contours, _ = cv2.findContours(
                mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE
            )
            cv2.drawContours(out, contours, -1, CONTOUR, 1, cv2.LINE_AA)

    thick = max(1, round(min(h, w) / 240))
    radius = max(3, round(min(h, w) / 60))
    kp = composition.keypoints
    if "target_minor" in kp.lines:
        _full_line(out, kp.lines["target_minor"], TARGET_MINOR, 1)
    if "target_line" in kp.lines:
        _full_line(out, kp.lines["target_line"], TARGET, thick)
    if "ee_line" in kp.lines:
        _full_line(out, kp.lines["ee_line"], EE, thick)
    for _, a, b in kp.segments:
        cv2.line(out, _pt(a), _pt(b), ERROR, thick, cv2.LINE_AA)
    for name, p in kp.points.items():
        if name == "target":
            cv2.circle(out, _pt(p), radius, TARGET, -1, cv2.LINE_AA)
        else:
            cv2.drawMarker(out, _pt(p), EE, cv2.MARKER_CROSS, 2 * radius + 1, thick, cv2.LINE_AA)

    if show_text:
        scale = max(0.35, min(h, w) / 800)
        step = int(round(28 * scale)) + 4
        y = step
        lines: list[tuple[str, Color]] = []
        if title:
            lines.append((title, TEXT))
        if prompt:
            lines.append((f"prompt: {prompt}", TEXT))
        if composition.found:
            lines += [(_fmt(k, v), TEXT) for k, v in composition.values.items()]
            if composition.error_px is not None:
                lines.append((f"|e|: {composition.error_px:.1f} px", TEXT))
        else:
            lines.append((f"not found: {composition.reason}", ALERT))
        thick_text = max(1, int(round(scale * 2))) + 2
        for text, color in lines:
            for part in wrap_text(text, max(1, w - 12), scale, thick_text):
                _text(out, part, (6, y), scale, color)
                y += step
    return out
