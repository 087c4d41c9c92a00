"""Time the segmenter on native-size frames: ``Segmenter.predict`` and the model's forward.

    python bench/segmenter.py [--checkpoint models/tabletop-tiny] [--frames 50] [--threads 2]

Frames are workspace views rendered at the checkpoint's native size (what the simulator's
camera renders), one prompt per frame, batch 1. ``predict`` includes preprocessing, the cached
text embedding and resizing the fused map back; "forward" is ``forward_logits`` on an already
normalised tensor with a precomputed text embedding. Prints median and p90 milliseconds per
frame after a warm-up; asserts nothing (the budget is 40 ms per frame on 2 CPU cores).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from services.segmenter.inference import Segmenter, default_model_dir


def frames(size: tuple[int, int], n: int, seed: int = 0) -> list[np.ndarray]:
    from services.world import render_sample

    rng = np.random.default_rng(seed)
    return [render_sample(rng, size)[0].image for _ in range(min(n, 8))]


def timed(fn, repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t0) * 1000)
    return out


def summary(name: str, ms: list[float]) -> str:
    p90 = float(np.percentile(ms, 90))
    return f"{name:<28} median {statistics.median(ms):7.2f} ms   p90 {p90:7.2f} ms   (n={len(ms)})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default=None, help="checkpoint folder (default: shipped)")
    ap.add_argument("--frames", type=int, default=50, help="timed frames per measurement")
    ap.add_argument("--threads", type=int, default=2, help="torch CPU threads (2)")
    ap.add_argument("--prompt", default="the yellow banana")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    ckpt = args.checkpoint or default_model_dir()
    seg = Segmenter.load(ckpt, batch_size=1)
    h, w = seg.size
    imgs = frames((h, w), args.frames)
    counts = seg.model.parameter_counts()
    print(
        f"{ckpt}: {seg.config.model}, native {h}x{w}, "
        f"{counts['backbone'] + counts['decoder']:,} parameters, {args.threads} threads"
    )
    for i in range(5):  # warm-up: oneDNN picks its kernels, the text cache fills
        seg.predict(imgs[i % len(imgs)], args.prompt)
    it = iter(range(10**9))
    ms = timed(lambda: seg.predict(imgs[next(it) % len(imgs)], args.prompt), args.frames)
    print(summary("Segmenter.predict (batch 1)", ms))

    x = seg.preprocess([imgs[0]])
    text = seg.text_embeddings([args.prompt])
    with torch.inference_mode():
        for _ in range(3):
            seg.model.forward_logits(x, text_embedding=text)
        ms = timed(lambda: seg.model.forward_logits(x, text_embedding=text), args.frames)
    print(summary("model.forward_logits", ms))


if __name__ == "__main__":
    main()
