"""How far did the token-text alignment loss get? Its two reference values on real batches.

    python bench/align_floor.py [--data SPEC] [--cache DIR] [--views 100] [--prompts-per-view 2]
                                [--grid 10] [--run RUN ...] [--json FILE]

``--align-weight`` logs the alignment loss (``log.csv``, column ``align``): a BCE between each
(token, prompt) pair's score and the fraction of the token's cell that the prompt's mask covers.
A number alone says little, so this prints, on views drawn as training draws them:

- the loss of the best *constant* prediction (every pair scored at the mean coverage): what a
  head that learnt nothing about the image reaches;
- the loss of a perfect prediction (the targets' own entropy, not zero, since boundary cells
  have fractional targets);
- for each ``--run`` folder, its last logged ``align`` values, and which share of the gap
  between the two they closed.

It renders nothing new (the views come from the cache if it has them) and asserts nothing.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import statistics
from pathlib import Path

import torch


def reference_losses(targets: torch.Tensor) -> tuple[float, float, float]:
    """(mean coverage, constant-prediction BCE, perfect-prediction BCE) of soft targets, each
    BCE the training loss itself (:func:`alignment_loss`) on the logits of those predictions."""
    from services.segmenter.train.align import alignment_loss

    t = targets.double().flatten()
    p = float(t.mean())
    if not 0.0 < p < 1.0:
        raise ValueError(f"mean coverage {p}: need some covered and some uncovered cells")
    constant = alignment_loss(torch.full_like(t, math.log(p / (1 - p))), t)
    # logit(0) = -inf: clamped where the loss no longer moves (log1p(e^-40) ~ 4e-18).
    perfect = alignment_loss(torch.logit(t).clamp(-40.0, 40.0), t)
    return p, float(constant), float(perfect)


def last_align(run: Path, rows: int = 10) -> float:
    """The mean of a run's last ``rows`` logged alignment losses."""
    with (run / "log.csv").open(newline="") as f:
        values = [float(r["align"]) for r in csv.DictReader(f) if r.get("align")]
    if not values:
        raise SystemExit(f"{run}/log.csv has no align column values: was --align-weight set?")
    return statistics.mean(values[-rows:])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--data", default="workspace:seed=0,n=10000,size=160,grammar=rich")
    ap.add_argument("--cache", default="runs/cache", help="the views' cache folder")
    ap.add_argument("--views", type=int, default=100, help="views sampled, evenly spaced")
    ap.add_argument("--prompts-per-view", type=int, default=2)
    ap.add_argument("--grid", type=int, default=10, help="token grid side (160 px / 16)")
    ap.add_argument("--seed", type=int, default=9, help="the prompts' seed")
    ap.add_argument("--run", action="append", default=[], help="a run folder to compare")
    ap.add_argument("--json", default=None, help="also write the numbers here")
    args = ap.parse_args(argv)

    from services.segmenter.data.spec import open_dataset
    from services.segmenter.data.torch_dataset import SegmentationDataset, collate
    from services.segmenter.train.align import token_targets
    from services.segmenter.train.loop import Tokenizer

    ds = open_dataset(args.data, train=True, seed=args.seed, cache=args.cache, progress=False)
    k = args.prompts_per_view
    sd = SegmentationDataset(
        ds,
        size=args.grid * 16,
        mean=(0.5, 0.5, 0.5),
        std=(0.5, 0.5, 0.5),
        tokenizer=Tokenizer(16),
        augment=None,
        seed=args.seed,
        prompts_per_view=k,
    )
    step = max(1, len(sd) // args.views)
    batch = collate([sd[i] for i in range(0, step * args.views, step)])
    targets = token_targets(batch.masks, (args.grid, args.grid), k)
    p, constant, perfect = reference_losses(targets)
    out: dict[str, object] = {
        "data": args.data,
        "views": args.views,
        "pairs": int(targets.numel()),
        "mean_coverage": p,
        "constant_bce": constant,
        "perfect_bce": perfect,
        "runs": {},
    }
    print(f"{args.views} views x {k} prompts, {targets.numel():,} (token, prompt) pairs")
    print(f"mean coverage {p:.4f}; constant prediction {constant:.4f}; perfect {perfect:.4f}")
    for run in map(Path, args.run):
        v = last_align(run)
        share = (constant - v) / (constant - perfect)
        out["runs"][str(run)] = {"align": v, "gap_closed": share}  # type: ignore[index]
        print(f"{run}: last align {v:.4f}, {100 * share:.0f} % of the gap closed")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
