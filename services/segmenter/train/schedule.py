"""The optimiser and learning-rate schedule: AdamW, cosine annealing from ``lr`` to ``lr_min``.

The paper trains with CLIPSeg's hyper-parameters: AdamW at 1e-3, cosine-annealed to 1e-4 over
the run. The schedule is a pure function of the step so that a resumed run lands on exactly
the same rate as an uninterrupted one.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import torch


def cosine_lr(step: int, total_steps: int, lr: float, lr_min: float, warmup: int = 0) -> float:
    """The rate for optimiser step ``step`` (0-based) of ``total_steps``.

    Linear warm-up over ``warmup`` steps (0: none, the recipe), then a half cosine from ``lr``
    at the first post-warm-up step to ``lr_min`` at the last step.
    """
    if total_steps < 1:
        raise ValueError(f"total_steps must be >= 1, got {total_steps}")
    if warmup and step < warmup:
        return lr * (step + 1) / warmup
    span = max(1, total_steps - 1 - warmup)
    t = min(1.0, max(0.0, (step - warmup) / span))
    return lr_min + 0.5 * (lr - lr_min) * (1.0 + math.cos(math.pi * t))


def make_optimizer(
    params: Iterable[torch.nn.Parameter], lr: float, weight_decay: float
) -> torch.optim.AdamW:
    """AdamW over the trainable parameters; no decay on biases and norm/embedding vectors."""
    decay, no_decay = [], []
    for p in params:
        if not p.requires_grad:
            continue
        (no_decay if p.ndim <= 1 else decay).append(p)
    if not decay and not no_decay:
        raise ValueError("no trainable parameters: is the whole model frozen?")
    groups = [
        {"params": decay, "weight_decay": weight_decay},
        {"params": no_decay, "weight_decay": 0.0},
    ]
    return torch.optim.AdamW([g for g in groups if g["params"]], lr=lr)


def make_scheduler(
    optimizer: torch.optim.Optimizer, total_steps: int, lr: float, lr_min: float, warmup: int = 0
) -> torch.optim.lr_scheduler.LambdaLR:
    """A ``LambdaLR`` following :func:`cosine_lr` (its state is saved and resumed)."""
    for group in optimizer.param_groups:
        group["lr"] = lr
        group["initial_lr"] = lr
    return torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: cosine_lr(s, total_steps, lr, lr_min, warmup) / lr
    )
