"""How well a checkpoint's text tower tells referents apart (the collapse the warm-up fixes).

Embeds the text warm-up's held-out prompt pool (512 world prompts with known referents) and
prints the mean cosine between embeddings of prompts about the same kind and about different
kinds, plus a few named pairs. A collapsed tower (the first shipped model) puts different kinds
near the same-kind similarity; a useful one keeps them far apart.

    python bench/text_tower.py models/tabletop-tiny [OTHER_CHECKPOINT ...]
"""

from __future__ import annotations

import argparse

import torch
import torch.nn.functional as F

from services.segmenter.checkpoint import load_checkpoint
from services.segmenter.train.text_warmup import ReferentVocab, sample_prompt_pool

PAIRS = (
    ("the yellow banana", "the tennis ball"),
    ("the yellow banana", "the lemon"),
    ("the red apple", "the red marker"),
    ("the handle of the knife", "where the knife cuts"),
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("checkpoints", nargs="+", help="checkpoint folders")
    ap.add_argument("--n", type=int, default=512, help="held-out prompts (512)")
    ap.add_argument("--seed", type=int, default=0, help="the warm-up's seed (0)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    vocab = ReferentVocab.from_world()
    held = sample_prompt_pool(args.n, args.seed + 1_000_003, vocab)  # the warm-up's held-out pool
    kinds = torch.from_numpy(held.labels[:, 0])
    same = kinds[:, None] == kinds[None, :]
    off = ~torch.eye(len(held), dtype=torch.bool)
    for folder in args.checkpoints:
        model = load_checkpoint(folder).eval()
        with torch.no_grad():
            z = F.normalize(model.encode_text(model.tokenize(list(held.prompts))).float(), dim=-1)
            sim = z @ z.T
            pairs = []
            for a, b in PAIRS:
                e = F.normalize(model.encode_text(model.tokenize([a, b])).float(), dim=-1)
                pairs.append(f"{a!r}~{b!r} {float(e[0] @ e[1]):.3f}")
        print(
            f"{folder}: mean cosine, same kind {float(sim[same & off].mean()):.3f}, "
            f"different kinds {float(sim[~same].mean()):.3f}, all {float(sim[off].mean()):.3f}"
        )
        for p in pairs:
            print(f"  {p}")


if __name__ == "__main__":
    main()
