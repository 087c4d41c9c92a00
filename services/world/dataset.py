"""``promptservo data render``: write rendered tabletop frames with masks and prompts to disk.

Layout under the output folder::

    images/000000.png                 RGB frame
    masks/000000_obj3.png             visible mask of object 3 (0/255)
    masks/000000_obj3_handle.png      visible mask of its handle
    meta.json                         seed, camera, objects, parts, mask files, example prompts

Frame ``i`` is drawn from ``SeedSequence([seed, i])`` alone, so a dataset is reproducible byte for
byte and any frame can be regenerated without the others.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from services.world.catalogue import get_kind
from services.world.prompts import (
    affordance_prompts,
    mask_for,
    object_prompts,
    sample_training_prompt,
    test_prompt_samples,
)
from services.world.render import render_sample
from services.world.scene import scene_to_dict

META_FORMAT = "promptservo-world-render"
META_VERSION = 1


class DatasetError(ValueError):
    """A bad request for a dataset (the message says what to change)."""


def _write_png(path: Path, img: np.ndarray) -> None:
    arr = img[..., ::-1] if img.ndim == 3 else img
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(arr))
    if not ok:
        raise OSError(f"could not encode {path}")
    path.write_bytes(buf.tobytes())


def _pick(rng: np.random.Generator, items: list[str], k: int) -> list[str]:
    if len(items) <= k:
        return list(items)
    idx = rng.choice(len(items), size=k, replace=False)
    return [items[int(i)] for i in sorted(idx)]


def render_frame(
    seed: int, index: int, size: int
) -> tuple[np.ndarray, dict[str, np.ndarray], dict]:
    """Frame ``index`` of dataset ``seed``: (image, {mask file name: mask}, its meta entry)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, index]))
    view, scene, camera = render_sample(rng, (size, size))
    prng = np.random.default_rng(np.random.SeedSequence([seed, index, 1]))
    stem = f"{index:06d}"
    counts = view.visible_pixels()
    part_px = view.part_pixels()
    seen = {oid for oid, n in counts.items() if n > 0}
    masks: dict[str, np.ndarray] = {}
    objects: list[dict[str, Any]] = []
    for obj in scene.objects:
        kind = get_kind(obj.kind)
        entry: dict[str, Any] = {
            "id": obj.id,
            "kind": obj.kind,
            "colour": obj.colour,
            "pose": {"x": obj.x, "y": obj.y, "theta": obj.theta, "scale": obj.scale},
            "variant": obj.variant,
            "visible_pixels": counts[obj.id],
            "mask": None,
            "parts": [],
        }
        if counts[obj.id] > 0:
            name = f"masks/{stem}_obj{obj.id}.png"
            masks[name] = view.object_masks[obj.id]
            entry["mask"] = name
        aff: list[str] = []
        for spec in kind.parts:
            n = part_px[(obj.id, spec.name)]
            pe: dict[str, Any] = {
                "name": spec.name,
                "affordance": spec.affordance,
                "visible_pixels": n,
                "mask": None,
            }
            if n > 0:
                pname = f"masks/{stem}_obj{obj.id}_{spec.name}.png"
                masks[pname] = view.part_masks[(obj.id, spec.name)]
                pe["mask"] = pname
                ps = affordance_prompts(obj, spec.name, scene, visible=seen)
                pe["prompts"] = _pick(prng, ps, 2)
                aff += pe["prompts"]
            entry["parts"].append(pe)
        if counts[obj.id] > 0:
            entry["prompts"] = {
                "object": _pick(prng, object_prompts(obj, scene, visible=seen), 3),
                "affordance": aff,
            }
            try:
                o_s, a_s = test_prompt_samples(scene, obj, prng, view=view)
                entry["test_prompts"] = {
                    "object": o_s.prompt,
                    "affordance": {"prompt": a_s.prompt, "part": a_s.referent.part},
                }
            except ValueError:
                entry["test_prompts"] = None
        objects.append(entry)
    train = sample_training_prompt(scene, prng, view=view)
    train_entry: dict[str, Any] = {"prompt": train.prompt, "kind": train.kind, "referent": None}
    if train.referent is not None:
        r = train.referent
        mask_file = (
            f"masks/{stem}_obj{r.object_id}.png"
            if r.part is None
            else f"masks/{stem}_obj{r.object_id}_{r.part}.png"
        )
        assert mask_for(view, r).any(), "positive training prompts refer to visible pixels"
        train_entry["referent"] = {"object_id": r.object_id, "part": r.part, "mask": mask_file}
    meta = {
        "image": f"images/{stem}.png",
        "index": index,
        "camera": camera.to_dict(),
        "metres_per_pixel": float(view.metres_per_pixel),
        "scene": scene_to_dict(scene),
        "objects": objects,
        "training_prompt": train_entry,
    }
    return view.image, masks, meta


def write_dataset(
    out: str | Path,
    seed: int,
    n: int,
    size: int = 224,
    *,
    overwrite: bool = False,
    progress: bool = True,
) -> Path:
    """Render ``n`` frames of dataset ``seed`` into ``out``; returns the path of meta.json."""
    if n < 1:
        raise DatasetError(f"--n must be >= 1, got {n}")
    if not 32 <= size <= 2048:
        raise DatasetError(f"--size must be in 32..2048 pixels, got {size}")
    if seed < 0:
        raise DatasetError(f"--seed must be >= 0, got {seed}")
    root = Path(out)
    if root.exists() and not root.is_dir():
        raise DatasetError(f"{root} exists and is not a folder; choose another --out")
    if root.exists() and any(root.iterdir()):
        if not overwrite:
            raise DatasetError(
                f"{root} is not empty; pass --overwrite to replace its images/, masks/ and "
                "meta.json, or choose an empty --out"
            )
        for sub in ("images", "masks"):
            if (root / sub).is_dir():
                shutil.rmtree(root / sub)
        (root / "meta.json").unlink(missing_ok=True)
    (root / "images").mkdir(parents=True, exist_ok=True)
    (root / "masks").mkdir(exist_ok=True)
    from tqdm import tqdm

    frames = []
    for i in tqdm(range(n), desc="rendering", unit="img", disable=not progress):
        image, masks, meta = render_frame(seed, i, size)
        _write_png(root / meta["image"], image)
        for name, m in masks.items():
            _write_png(root / name, m.astype(np.uint8) * 255)
        frames.append(meta)
    doc = {
        "format": META_FORMAT,
        "version": META_VERSION,
        "seed": seed,
        "n": n,
        "size": [size, size],
        "images": frames,
    }
    path = root / "meta.json"
    path.write_text(json.dumps(doc, indent=1) + "\n")
    return path


def run_data_render_command(args: argparse.Namespace) -> int:
    from services.cli import CliError

    try:
        path = write_dataset(
            args.out,
            args.seed,
            args.n,
            args.size,
            overwrite=args.overwrite,
            progress=not args.quiet,
        )
    except DatasetError as exc:
        raise CliError(str(exc)) from None
    print(f"wrote {args.n} frames to {path.parent} (meta: {path})")
    return 0
