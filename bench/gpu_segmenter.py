"""CLIPUNetr throughput on a GPU: training step (forward + backward) and inference.

    python bench/gpu_segmenter.py [--backbone ViT-B-16] [--size 352] [--batches 1 32]
                                  [--amp bf16] [--steps 20] [--markdown FILE]

The GPU check of the segmentation-core issue: a ViT-B-16 CLIPUNetr (random init; no weights
ship) at 352 px under bf16 autocast, timed at batch 1 and 32 for a training step (frozen
backbone, hybrid loss over the six outputs, AdamW step) and for inference
(``torch.inference_mode``). Prints images/s and ms per batch with the device name, and with
``--markdown`` appends the table to a file (``docs/benchmarks.md``). CUDA timings use CUDA
events after warm-up; on CPU (for checking the script) it falls back to ``perf_counter``.
Asserts nothing.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import torch

from services.segmenter.loss import HybridLoss
from services.segmenter.model import build_model


def time_ms(fn: Callable[[], None], steps: int, warmup: int, device: torch.device) -> list[float]:
    """Milliseconds per call of ``fn`` after ``warmup`` untimed calls."""
    for _ in range(warmup):
        fn()
    out: list[float] = []
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        for _ in range(steps):
            start = torch.cuda.Event(enable_timing=True)
            end = torch.cuda.Event(enable_timing=True)
            start.record()
            fn()
            end.record()
            torch.cuda.synchronize(device)
            out.append(start.elapsed_time(end))
        return out
    for _ in range(steps):
        t0 = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t0) * 1000.0)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--backbone", default="ViT-B-16", help="open_clip ViT name or backbone JSON")
    ap.add_argument("--model", default="clipunetr")
    ap.add_argument("--size", type=int, default=352, help="input size in px (multiple of patch)")
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 32])
    ap.add_argument("--amp", choices=["bf16", "fp16", "off"], default="bf16")
    ap.add_argument("--steps", type=int, default=20, help="timed iterations per measurement")
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--markdown", type=Path, default=None, help="append the table to this file")
    args = ap.parse_args()

    device = torch.device(args.device)
    torch.backends.cuda.matmul.allow_tf32 = True
    torch.backends.cudnn.allow_tf32 = True
    torch.backends.cudnn.benchmark = True
    model = build_model(args.model, backbone=args.backbone, input_size=args.size).to(device)
    loss_fn = HybridLoss()
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)
    dtype = {"bf16": torch.bfloat16, "fp16": torch.float16, "off": None}[args.amp]
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU"
    counts = model.parameter_counts()
    print(f"{args.model} on {args.backbone} at {args.size}px, amp {args.amp}, device {name}")
    print(f"parameters: {counts}")

    def autocast() -> torch.autocast:
        return torch.autocast(device.type, dtype=dtype or torch.float32, enabled=dtype is not None)

    rows = []
    for batch in args.batches:
        images = torch.randn(batch, 3, args.size, args.size, device=device)
        tokens = model.tokenize(["the yellow banana"] * batch).to(device)
        target = (torch.rand(batch, 1, args.size, args.size, device=device) > 0.7).float()

        def train_step(
            images: torch.Tensor = images,
            tokens: torch.Tensor = tokens,
            target: torch.Tensor = target,
        ) -> None:
            model.train()
            with autocast():
                logits = model.forward_logits(images, tokens)
            loss, _ = loss_fn(logits, target)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

        def infer(images: torch.Tensor = images, tokens: torch.Tensor = tokens) -> None:
            model.eval()
            with torch.inference_mode(), autocast():
                model(images, tokens)

        for what, fn in (("train step", train_step), ("inference", infer)):
            ms = statistics.median(time_ms(fn, args.steps, args.warmup, device))
            rows.append((what, batch, ms, batch * 1000.0 / ms))
            print(
                f"{what:<11} batch {batch:>3}: {ms:9.2f} ms/batch  {batch * 1000.0 / ms:9.1f} img/s"
            )
    if device.type == "cuda":
        print(f"peak memory {torch.cuda.max_memory_allocated(device) / 2**30:.2f} GiB")

    if args.markdown:
        lines = [
            "",
            f"### {args.model} / {args.backbone} at {args.size}px, {args.amp}, on {name}",
            "",
            f"`python bench/gpu_segmenter.py --backbone {args.backbone} --size {args.size} "
            f"--amp {args.amp}`",
            "",
            "| pass | batch | ms / batch | images / s |",
            "| --- | --- | --- | --- |",
            *(f"| {w} | {b} | {ms:.2f} | {ips:.1f} |" for w, b, ms, ips in rows),
            "",
        ]
        with args.markdown.open("a") as fh:
            fh.write("\n".join(lines))


if __name__ == "__main__":
    main()
