"""Time the salient-object metrics: PySODMetrics 1.6.2 against services.segmenter.metrics.

    python bench/metrics.py [--n 300] [--size 352] [--repeats 3] [--threads 1]

Both run in this process on the same synthetic pairs (deterministic seed): blob-shaped ground
truth and a blurred, noisy sigmoid prediction, as uint8 maps. Per metric, each side starts from
the uint8 pair (so each includes its own normalisation, as PySODMetrics' ``step`` does);
"together" is MAE + S + wF + F on one pair, which for ours is one ``image_metrics`` call that
shares the normalisation and histograms (and also computes the E-measure). Times are the median
over repeats of the per-image mean, after a warm-up. It prints what it measured; it asserts
nothing.
"""

from __future__ import annotations

import argparse
import statistics
import time
import warnings
from collections.abc import Callable

import cv2
import numpy as np

from services.segmenter import metrics as ours

Pair = tuple[np.ndarray, np.ndarray]


def synthetic_pairs(n: int, size: int, seed: int = 0) -> list[Pair]:
    """Deterministic (pred, gt) uint8 pairs resembling a segmenter's output on SOD images."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[:size, :size]
    pairs = []
    for _ in range(n):
        gt = np.zeros((size, size), bool)
        for _ in range(rng.integers(1, 4)):
            cy, cx = rng.uniform(0.15, 0.85, 2) * size
            ry, rx = rng.uniform(0.05, 0.3, 2) * size
            gt |= ((yy - cy) / ry) ** 2 + ((xx - cx) / rx) ** 2 < 1
        noise = cv2.GaussianBlur(rng.normal(size=(size, size)), (0, 0), 6) * 4
        logit = cv2.GaussianBlur(gt.astype(np.float64), (0, 0), 4) * 10 - 5 + noise
        prob = 1 / (1 + np.exp(-logit))
        pairs.append((np.rint(prob * 255).astype(np.uint8), gt.astype(np.uint8) * 255))
    return pairs


def per_image_ms(fn: Callable[[np.ndarray, np.ndarray], object], pairs: list[Pair], repeats: int):
    for pred, gt in pairs[:10]:  # warm-up
        fn(pred, gt)
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for pred, gt in pairs:
            fn(pred, gt)
        runs.append((time.perf_counter() - t0) / len(pairs) * 1e3)
    return statistics.median(runs)


def reference_steps() -> dict[str, Callable[[np.ndarray, np.ndarray], object]]:
    import py_sod_metrics as ref

    warnings.filterwarnings("ignore", message="This class will be removed")
    # Fresh evaluators per call would add allocation noise; their lists only grow by a float or
    # a 256-vector per step, so one instance per metric is what a real evaluation does.
    mae, sm, wfm, fm = ref.MAE(), ref.Smeasure(), ref.WeightedFmeasure(), ref.Fmeasure()

    def together(pred: np.ndarray, gt: np.ndarray) -> None:
        mae.step(pred, gt)
        sm.step(pred, gt)
        wfm.step(pred, gt)
        fm.step(pred, gt)

    return {"MAE": mae.step, "S": sm.step, "wF": wfm.step, "F": fm.step, "together": together}


def our_steps() -> dict[str, Callable[[np.ndarray, np.ndarray], object]]:
    return {
        "MAE": ours.mae,
        "S": ours.s_measure,
        "wF": ours.weighted_f_measure,
        "F": ours.f_measure,
        "together": ours.image_metrics,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=300, help="image pairs (default 300)")
    parser.add_argument("--size", type=int, default=352, help="square image side (default 352)")
    parser.add_argument("--repeats", type=int, default=3, help="timed passes; median reported")
    parser.add_argument(
        "--threads", type=int, default=1, help="OpenCV threads for ours (default 1: one core)"
    )
    args = parser.parse_args()
    cv2.setNumThreads(args.threads)

    pairs = synthetic_pairs(args.n, args.size)
    ref_steps, our = reference_steps(), our_steps()
    print(
        f"{args.n} pairs of {args.size}x{args.size}, median of {args.repeats} passes, "
        f"OpenCV threads {cv2.getNumThreads()}, numpy {np.__version__}"
    )
    print(f"{'metric':<22}{'PySODMetrics ms':>16}{'ours ms':>10}{'speed-up':>10}")
    for name in ("MAE", "S", "wF", "F", "together"):
        t_ref = per_image_ms(ref_steps[name], pairs, args.repeats)
        t_our = per_image_ms(our[name], pairs, args.repeats)
        label = "MAE+S+wF+F together" if name == "together" else name
        print(f"{label:<22}{t_ref:>16.3f}{t_our:>10.3f}{t_ref / t_our:>9.2f}x")
    print("(ours 'together' is one image_metrics call and includes the E-measure as well)")


if __name__ == "__main__":
    main()
