"""Time the salient-object metrics: PySODMetrics 1.6.2 against services.segmenter.metrics.

    python bench/metrics.py [--n 300] [--size 352] [--repeats 3] [--threads 1] [--with-e]

Both run in this process on the same synthetic pairs (deterministic seed): blob-shaped ground
truth and a blurred, noisy sigmoid prediction, as uint8 maps. Per metric, each side starts from
the uint8 pair (so each includes its own normalisation, as PySODMetrics' ``step`` does);
"together" is MAE + S + wF + F on one pair, which for ours is one ``image_metrics(...,
with_e=False)`` call that shares the normalisation and histograms: like for like, no E-measure
on either side. ``--with-e`` adds a row with the E-measure on both sides. The two sides'
timed passes alternate (reference, ours, reference, ...) so that load from other processes
falls on both alike; times are this process's CPU time by default (``--clock wall`` for
elapsed time), the median over repeats of the per-image mean, after a
warm-up (which also loads ours' compiled kernels). It prints what it measured; it asserts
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


CLOCKS: dict[str, Callable[[], float]] = {"cpu": time.process_time, "wall": time.perf_counter}


def _pass_ms(
    fn: Callable[[np.ndarray, np.ndarray], object], pairs: list[Pair], clock: Callable[[], float]
) -> float:
    t0 = clock()
    for pred, gt in pairs:
        fn(pred, gt)
    return (clock() - t0) / len(pairs) * 1e3


def side_by_side_ms(
    ref: Callable[[np.ndarray, np.ndarray], object],
    our: Callable[[np.ndarray, np.ndarray], object],
    pairs: list[Pair],
    repeats: int,
    clock: Callable[[], float],
) -> tuple[float, float]:
    """Median per-image ms of each, their timed passes interleaved."""
    for pred, gt in pairs[:10]:  # warm-up
        ref(pred, gt)
        our(pred, gt)
    ref_runs, our_runs = [], []
    for _ in range(repeats):
        ref_runs.append(_pass_ms(ref, pairs, clock))
        our_runs.append(_pass_ms(our, pairs, clock))
    return statistics.median(ref_runs), statistics.median(our_runs)


def reference_steps() -> dict[str, Callable[[np.ndarray, np.ndarray], object]]:
    import py_sod_metrics as ref

    warnings.filterwarnings("ignore", message="This class will be removed")
    # Fresh evaluators per call would add allocation noise; their lists only grow by a float or
    # a 256-vector per step, so one instance per metric is what a real evaluation does.
    mae, sm, wfm, fm, em = (
        ref.MAE(),
        ref.Smeasure(),
        ref.WeightedFmeasure(),
        ref.Fmeasure(),
        ref.Emeasure(),
    )

    def together(pred: np.ndarray, gt: np.ndarray) -> None:
        mae.step(pred, gt)
        sm.step(pred, gt)
        wfm.step(pred, gt)
        fm.step(pred, gt)

    def with_e(pred: np.ndarray, gt: np.ndarray) -> None:
        together(pred, gt)
        em.step(pred, gt)

    return {
        "MAE": mae.step,
        "S": sm.step,
        "wF": wfm.step,
        "F": fm.step,
        "together": together,
        "with E": with_e,
    }


def our_steps() -> dict[str, Callable[[np.ndarray, np.ndarray], object]]:
    return {
        "MAE": ours.mae,
        "S": ours.s_measure,
        "wF": ours.weighted_f_measure,
        "F": ours.f_measure,
        "together": lambda pred, gt: ours.image_metrics(pred, gt, with_e=False),
        "with E": ours.image_metrics,
    }


LABELS = {"together": "MAE+S+wF+F together", "with E": "all five (with E)"}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=300, help="image pairs (default 300)")
    parser.add_argument("--size", type=int, default=352, help="square image side (default 352)")
    parser.add_argument("--repeats", type=int, default=3, help="timed passes; median reported")
    parser.add_argument(
        "--threads", type=int, default=1, help="OpenCV threads for ours (default 1: one core)"
    )
    parser.add_argument(
        "--clock",
        choices=sorted(CLOCKS),
        default="cpu",
        help="cpu: this process's CPU time (default; steady on a shared machine); wall: elapsed",
    )
    parser.add_argument(
        "--with-e", action="store_true", help="also time all five metrics, E-measure included"
    )
    args = parser.parse_args()
    cv2.setNumThreads(args.threads)

    pairs = synthetic_pairs(args.n, args.size)
    ref_steps, our = reference_steps(), our_steps()
    print(
        f"{args.n} pairs of {args.size}x{args.size}, median of {args.repeats} interleaved "
        f"passes, {args.clock} time, OpenCV threads {cv2.getNumThreads()}, numpy {np.__version__}"
    )
    print(f"{'metric':<22}{'PySODMetrics ms':>16}{'ours ms':>10}{'speed-up':>10}")
    names = ["MAE", "S", "wF", "F", "together"] + (["with E"] if args.with_e else [])
    for name in names:
        t_ref, t_our = side_by_side_ms(
            ref_steps[name], our[name], pairs, args.repeats, CLOCKS[args.clock]
        )
        print(f"{LABELS.get(name, name):<22}{t_ref:>16.3f}{t_our:>10.3f}{t_ref / t_our:>9.2f}x")


if __name__ == "__main__":
    main()
