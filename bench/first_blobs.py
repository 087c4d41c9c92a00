"""Where do the lost grasps come from? The first camera frame of each batch case, blob by blob.

    python bench/first_blobs.py [--n 100] [--seed0 0] [--wording template|heldout]
                                [--checkpoint DIR] [--json FILE] [--quiet]

The composer picks one blob of the mask (the largest above 0.5 at first sight, then the one
nearest the last principal point), so the first frame mostly decides which object the arm goes
for. For each case of ``promptservo sim batch`` (scene ``seed:S``, its seeded referent, the
scene's start pose) this segments the first frame with the model, splits the map into its
8-connected blobs of at least the composer's ``min_support`` pixels above 0.5, and names the
object each blob lies on (the sim's per-object masks: only this analysis reads them, never the
robot). It then counts, for several rules that could choose among blobs, how often the chosen
blob is the referent's: the blob's area (the composer's rule), its mean and peak probability,
its probability mass, and, for a model with a presence head, the head's per-token score under
the blob (its best token). The frames where the referent is in no blob need a better map, not a
better rule. It asserts nothing.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from services.composer.tracking import ComposerCore
from services.segmenter.inference import Segmenter, default_model_dir
from services.sim.batch import grasp_cases
from services.sim.episode import LoopConfig
from services.sim.loop import ROBOT, SimClock
from services.sim.robot import SimRobot

RULES = ("area", "mean", "peak", "mass", "token")


def blobs(prob: np.ndarray, min_support: int) -> list[np.ndarray]:
    """Boolean masks of the 8-connected blobs above 0.5 with at least ``min_support`` pixels."""
    import cv2

    k, lab = cv2.connectedComponents((prob > 0.5).astype(np.uint8), connectivity=8)
    out = [lab == c for c in range(1, k)]
    return [b for b in out if int(b.sum()) >= min_support]


def token_scores(seg: Segmenter, image: np.ndarray, prompt: str) -> np.ndarray | None:
    """The presence head's score of each image token (a grid, upsampled to the image), or None
    for a model without a head. Eager torch: the tokens are read with a forward hook."""
    import cv2
    import torch

    head = getattr(seg.model, "presence", None)
    if head is None:
        return None
    got: dict[str, torch.Tensor] = {}
    hook = seg.model.film.register_forward_hook(lambda m, i, o: got.__setitem__("t", o))
    try:
        with torch.inference_mode():
            x = seg.preprocess([image])
            seg.fused_with_presence(x, seg.text_embeddings([prompt]))
            scores = head.mlp(head.norm(got["t"])).squeeze(-1)[0].float().numpy()
    finally:
        hook.remove()
    g = int(round(np.sqrt(scores.size)))
    grid = scores.reshape(g, g).astype(np.float32)
    return cv2.resize(grid, image.shape[1::-1], interpolation=cv2.INTER_NEAREST)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--n", type=int, default=100, help="number of cases (100)")
    ap.add_argument("--seed0", type=int, default=0, help="first scene seed (0)")
    ap.add_argument("--wording", default="template", help="template, heldout or a format")
    ap.add_argument("--checkpoint", type=Path, default=None, help="model folder (shipped)")
    ap.add_argument("--json", metavar="FILE", help="also write every case's blobs here")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)

    # eager torch (the ONNX graph hides the tokens); its maps match ONNX Runtime's to 2.4e-4
    seg = Segmenter.load(args.checkpoint or default_model_dir(), device="cpu", backend="torch")
    min_support = ComposerCore().min_support
    hits = dict.fromkeys(RULES, 0)
    rows: list[dict[str, Any]] = []
    cases = grasp_cases(args.n, args.seed0)
    for case in tqdm(cases, total=args.n, disable=args.quiet, unit="case"):
        cfg = LoopConfig()
        plant = SimRobot(
            ROBOT, case.scene, cfg, size=seg.size, video=False, clock_ns=SimClock().now_ns,
            controller_name=cfg.controller,
        )  # fmt: skip
        frame = plant.camera_frame(1)
        view = plant.frames.get(1).view
        prompt = case.prompt(args.wording)
        (prob,), (presence,) = seg.predict_scored([frame.image], [prompt])
        tokens = token_scores(seg, frame.image, prompt)
        found = []
        for b in blobs(prob, min_support):
            on = {oid: int((b & (m > 0)).sum()) for oid, m in view.object_masks.items()}
            obj = max(on, key=on.__getitem__) if on and max(on.values()) > 0 else None
            p = prob[b]
            found.append({
                "area": int(b.sum()), "mean": float(p.mean()), "peak": float(p.max()),
                "mass": float(p.sum()),
                "token": float(tokens[b].max()) if tokens is not None else float("nan"),
                "object": obj, "referent": obj == case.target_id,
            })  # fmt: skip
        for rule in RULES:
            if found and max(found, key=lambda c, r=rule: c[r])["referent"]:
                hits[rule] += 1
        rows.append({
            "seed": case.seed, "kind": case.target_kind, "prompt": prompt,
            "presence": presence, "blobs": found,
        })  # fmt: skip

    n = len(rows)
    multi = [r for r in rows if len(r["blobs"]) > 1]
    print(f"{n} first frames ({args.wording} wording), blobs of >= {min_support} px above 0.5")
    for rule in RULES:
        if rule == "token" and getattr(seg.model, "presence", None) is None:
            continue
        print(f"  pick by {rule:5s}: the referent's blob in {hits[rule]} / {n}")
    print(f"  no blob at all: {sum(not r['blobs'] for r in rows)}")
    print(f"  several blobs: {len(multi)}, the referent among them in "
          f"{sum(any(b['referent'] for b in r['blobs']) for r in multi)}")  # fmt: skip
    missing = [r for r in rows if r["blobs"] and not any(b["referent"] for b in r["blobs"])]
    named = ", ".join(f"seed {r['seed']} {r['kind']}" for r in missing) or "none"
    print(f"  blobs, none on the referent: {len(missing)} ({named})")
    if args.json:
        Path(args.json).write_text(json.dumps({"hits": hits, "cases": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
