"""The training recipe: every option of ``promptservo train``, recorded in each checkpoint."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

AMP_MODES = ("auto", "bf16", "fp16", "off")
LOSS_MODES = ("hybrid", "bce")


@dataclass(frozen=True)
class TrainConfig:
    """What to train, on what, for how long, and how.

    Defaults follow the paper's (CLIPSeg's) recipe where it fits a CPU: AdamW, lr 1e-3
    cosine-annealed to 1e-4, the hybrid loss; the batch is 64 in the recipe, which the
    ``batch_size x accum x world_size`` product reproduces (e.g. 16 x 4 on one CPU).
    """

    model: str
    data: str
    out: str
    backbone: str = "tabletop-tiny"
    pretrained: str | None = None
    finetune: bool = False
    val: str | None = None
    steps: int = 1000
    batch_size: int = 16
    accum: int = 1
    lr: float = 1e-3
    lr_min: float = 1e-4
    warmup: int = 0
    weight_decay: float = 1e-4
    loss: str = "hybrid"
    input_size: int | None = None
    workers: int = 0
    seed: int = 0
    amp: str = "auto"
    resume: bool = False
    reschedule: bool = False
    device: str = "auto"
    log_every: int = 10
    save_every: int = 500
    val_every: int | None = None
    val_limit: int | None = 64
    augment: bool = True
    threads: int | None = None
    cache: str | None = None
    model_kwargs: dict[str, Any] = field(default_factory=dict)
    progress: bool = True
    init: str | None = None
    text_warmup: int = 0
    text_warmup_lr: float = 1e-3
    freeze_text: bool = False
    #: Dense supervision: prompts per training view, sharing one image forward (1: off).
    prompts_per_view: int = 1
    #: Hold the image tower fixed (with --finetune: only the text tower trains in the backbone).
    freeze_image: bool = False
    #: Weight of the token-text alignment loss on the image tower's last tap (0: off).
    align_weight: float = 0.0

    def __post_init__(self) -> None:
        checks = [
            (self.steps >= 1, f"--steps must be >= 1, got {self.steps}"),
            (self.batch_size >= 1, f"--batch-size must be >= 1, got {self.batch_size}"),
            (self.accum >= 1, f"--accum must be >= 1, got {self.accum}"),
            (self.lr > 0 and self.lr_min >= 0, "--lr must be > 0 and --lr-min >= 0"),
            (self.lr_min <= self.lr, f"--lr-min {self.lr_min} exceeds --lr {self.lr}"),
            (self.loss in LOSS_MODES, f"--loss must be one of {LOSS_MODES}, got {self.loss!r}"),
            (self.amp in AMP_MODES, f"--amp must be one of {AMP_MODES}, got {self.amp!r}"),
            (self.workers >= 0, f"--workers must be >= 0, got {self.workers}"),
            (self.log_every >= 1, f"--log-every must be >= 1, got {self.log_every}"),
            (self.save_every >= 0, f"--save-every must be >= 0, got {self.save_every}"),
            (self.seed >= 0, f"--seed must be >= 0, got {self.seed}"),
            (self.text_warmup >= 0, f"--text-warmup must be >= 0, got {self.text_warmup}"),
            (self.text_warmup_lr > 0, f"--text-warmup-lr must be > 0, got {self.text_warmup_lr}"),
            (
                self.align_weight >= 0 and self.align_weight == self.align_weight,
                f"--align-weight must be a number >= 0, got {self.align_weight}",
            ),
            (
                self.prompts_per_view >= 1,
                f"--prompts-per-view must be >= 1, got {self.prompts_per_view}",
            ),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(message)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in names})

    def effective_batch(self, world_size: int = 1) -> int:
        """Samples (prompts) per optimiser step over all processes."""
        return self.batch_size * self.prompts_per_view * self.accum * world_size

    def replace(self, **changes: Any) -> TrainConfig:
        return dataclasses.replace(self, **changes)
