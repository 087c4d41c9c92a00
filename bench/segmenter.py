"""Time the segmenter's backends side by side on native-size frames, and check they agree.

    python bench/segmenter.py [--checkpoint models/tabletop-tiny] [--frames 40] [--threads 2]
                              [--backends torch,onnx] [--eval 48] [--batches 1,2,4,8]

Frames are workspace views rendered at the checkpoint's native size (what the simulator's
camera renders), one prompt per frame (its largest visible object's default prompt), batch 1.
Each backend is one ``Segmenter`` on the same weights (``torch``: eager PyTorch, the old path;
``onnx``: ONNX Runtime). ``predict`` includes preprocessing, the cached text embedding and
resizing the fused map back; "forward" is the image path alone on an already normalised tensor.
The backends' timed frames alternate (torch, onnx, torch, ...) so load from other processes
falls on both alike. Wall time per frame (median, p90) and this process's CPU time per frame
(mean; it counts both threads, so on an idle 2-core machine it is up to 2x wall) are printed.
Agreement: the largest difference between the backends' maps and the S-measure of each
against the frames' ground-truth masks. Asserts nothing (budget: 40 ms per frame, 2 cores).
"""

from __future__ import annotations

import argparse
import functools
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch

from services.segmenter.inference import Segmenter, default_model_dir
from services.segmenter.metrics import s_measure


def frames(
    size: tuple[int, int], n: int, seed: int = 0
) -> list[tuple[np.ndarray, np.ndarray, str]]:
    """(image, gt mask, prompt) for ``n`` rendered views, the prompt naming the largest object."""
    from services.world import render_sample
    from services.world.prompts import prompt_for_target

    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        view, scene, _ = render_sample(rng, size)
        masks = {oid: m for oid, m in view.object_masks.items() if m.any()}
        if not masks:
            continue
        oid = max(masks, key=lambda k: int(masks[k].sum()))
        obj = next(o for o in scene.objects if o.id == oid)
        out.append((view.image, masks[oid], prompt_for_target(obj.kind, obj.colour)))
    return out


def interleaved(fns: dict[str, Callable[[int], object]], n: int) -> dict[str, dict[str, float]]:
    """Per backend: wall ms per call (median, p90) and CPU ms per call, calls alternating."""
    wall: dict[str, list[float]] = {k: [] for k in fns}
    cpu: dict[str, float] = dict.fromkeys(fns, 0.0)
    for i in range(n):
        for name, fn in fns.items():
            c0, t0 = time.process_time(), time.perf_counter()
            fn(i)
            wall[name].append((time.perf_counter() - t0) * 1e3)
            cpu[name] += (time.process_time() - c0) * 1e3
    return {
        k: {
            "median": statistics.median(v),
            "p90": float(np.percentile(v, 90)),
            "cpu": cpu[k] / n,
        }
        for k, v in wall.items()
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default=None, help="checkpoint folder (default: shipped)")
    ap.add_argument("--frames", type=int, default=40, help="timed frames per backend")
    ap.add_argument("--threads", type=int, default=2, help="CPU threads (2)")
    ap.add_argument("--backends", default="torch,onnx", help="comma-separated (torch,onnx)")
    ap.add_argument("--eval", type=int, default=48, help="frames for the agreement check")
    ap.add_argument(
        "--batches",
        default="",
        metavar="B[,B...]",
        help="also time Segmenter.predict on batches of these sizes (e.g. 1,2,4,8): the cost "
        "per frame that batching across robots can save; off by default",
    )
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    ckpt = args.checkpoint or default_model_dir()
    names = [b.strip() for b in args.backends.split(",") if b.strip()]
    t0 = time.perf_counter()
    segs = {}
    for name in names:
        t0 = time.perf_counter()
        segs[name] = Segmenter.load(ckpt, batch_size=1, backend=name)
        print(f"{name}: loaded in {time.perf_counter() - t0:.1f} s")
    first = segs[names[0]]
    h, w = first.size
    data = frames((h, w), max(8, args.eval))
    counts = first.model.parameter_counts()
    print(
        f"{ckpt}: {first.config.model}, native {h}x{w}, "
        f"{counts['backbone'] + counts['decoder']:,} parameters, {args.threads} threads"
    )
    for seg in segs.values():  # warm-up: kernels picked, text cache filled
        for img, _, prompt in data[:5]:
            seg.predict(img, prompt)

    def predict(seg: Segmenter) -> Callable[[int], object]:
        return lambda i: seg.predict(data[i % len(data)][0], data[i % len(data)][2])

    xs = {i: first.preprocess([data[i][0]]) for i in range(8)}
    texts = {i: first.text_embeddings([data[i][2]]) for i in range(8)}

    def forward(seg: Segmenter) -> Callable[[int], object]:
        def run(i: int) -> object:
            with torch.inference_mode():
                return seg.fused_logits(xs[i % 8], texts[i % 8])

        return run

    for label, make in (
        ("Segmenter.predict (batch 1)", predict),
        ("forward (image path)", forward),
    ):
        stats = interleaved({n: make(s) for n, s in segs.items()}, args.frames)
        print(label)
        for name, st in stats.items():
            print(
                f"  {name:<6} median {st['median']:7.2f} ms   p90 {st['p90']:7.2f} ms   "
                f"cpu {st['cpu']:7.2f} ms/frame   (n={args.frames})"
            )
        if len(stats) > 1:
            base = stats[names[0]]
            for name in names[1:]:
                print(
                    f"  {name} vs {names[0]}: {base['median'] / stats[name]['median']:.2f}x "
                    f"(wall median), {base['cpu'] / stats[name]['cpu']:.2f}x (cpu)"
                )

    sizes = [int(b) for b in args.batches.split(",") if b.strip()]
    if sizes:
        print("Segmenter.predict by batch size (the frames of one call; wall ms)")
        for name, seg in segs.items():
            seg.batch_size = max(sizes)
            one = None
            for b in sizes:
                batch = [data[i % len(data)] for i in range(b)]
                imgs, prompts = [d[0] for d in batch], [d[2] for d in batch]
                seg.predict(imgs, prompts)  # warm-up at this shape
                call = functools.partial(seg.predict, imgs, prompts)
                st = interleaved({name: lambda _i, call=call: call()}, args.frames)[name]
                per = st["median"] / b
                one = per if one is None else one
                print(
                    f"  {name:<6} batch {b:2d}: {st['median']:7.2f} ms a call, {per:6.2f} ms a "
                    f"frame ({one / per:.2f}x the first size's throughput)"
                )
            seg.batch_size = 1

    evalset = data[: args.eval]
    maps = {n: [s.predict(img, p)[0] for img, _, p in evalset] for n, s in segs.items()}
    for name in names:
        sm = np.mean([s_measure(m, gt) for m, (_, gt, _) in zip(maps[name], evalset, strict=True)])
        print(f"Sm on {len(evalset)} frames, {name}: {sm:.4f}")
    for name in names[1:]:
        diff = max(
            float(np.abs(a - b).max()) for a, b in zip(maps[name], maps[names[0]], strict=True)
        )
        print(f"max |map difference| {name} vs {names[0]}: {diff:.2e}")


if __name__ == "__main__":
    main()
