"""The training log: a CSV file (one row per logged step) and a training-curve PNG from it."""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

LOSS_KEYS: tuple[str, ...] = ("loss", "fused", "bce", "ssim", "iou", "align")
VAL_KEYS: tuple[str, ...] = ("val_mae", "val_sm", "val_wfm", "val_maxf")
COLUMNS: tuple[str, ...] = ("step", *LOSS_KEYS, "lr", "samples_per_s", "elapsed_s", *VAL_KEYS)


class CSVLog:
    """Append-only CSV with a fixed header; on resume, rows after the resumed step are dropped
    so the log reads as one uninterrupted run."""

    def __init__(self, path: str | Path, resume_step: int | None = None) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        rows = read_log(self.path) if resume_step is not None and self.path.is_file() else []
        kept = [r for r in rows if resume_step is not None and r["step"] <= resume_step]
        with self.path.open("w", newline="", encoding="utf-8") as f:
            writer = csv.DictWriter(f, fieldnames=COLUMNS)
            writer.writeheader()
            for r in kept:
                writer.writerow({k: _cell(r.get(k)) for k in COLUMNS})

    def write(self, row: Mapping[str, float | int | None]) -> None:
        unknown = sorted(set(row) - set(COLUMNS))
        if unknown:
            raise KeyError(f"unknown log columns {unknown}; known: {COLUMNS}")
        with self.path.open("a", newline="", encoding="utf-8") as f:
            csv.DictWriter(f, fieldnames=COLUMNS).writerow({k: _cell(row.get(k)) for k in COLUMNS})


def _cell(value: float | int | None) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return ""
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def read_log(path: str | Path) -> list[dict[str, float]]:
    """The rows of a training CSV, numbers parsed, empty cells left out."""
    rows = []
    with Path(path).open(newline="", encoding="utf-8") as f:
        for raw in csv.DictReader(f):
            row = {k: float(v) for k, v in raw.items() if k and v not in ("", None)}
            if "step" in row:
                row["step"] = int(row["step"])
                rows.append(row)
    return rows


def plot_curves(rows: Sequence[Mapping[str, float]], path: str | Path, title: str = "") -> Path:
    """Loss components and the learning rate over steps, plus validation metrics if logged."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    has_val = any(k in r for r in rows for k in VAL_KEYS)
    ncols = 3 if has_val else 2
    fig, axes = plt.subplots(1, ncols, figsize=(5 * ncols, 3.6), squeeze=False)
    ax_loss, ax_lr = axes[0][0], axes[0][1]
    for key in LOSS_KEYS:
        pts = [(r["step"], r[key]) for r in rows if key in r]
        if pts:
            xs, ys = zip(*pts, strict=True)
            ax_loss.plot(xs, ys, label=key, lw=1.5 if key == "loss" else 1.0)
    ax_loss.set_xlabel("step")
    ax_loss.set_ylabel("training loss")
    ax_loss.set_yscale("log")
    ax_loss.legend(fontsize=8)
    ax_loss.grid(alpha=0.3)
    pts = [(r["step"], r["lr"]) for r in rows if "lr" in r]
    if pts:
        xs, ys = zip(*pts, strict=True)
        ax_lr.plot(xs, ys, color="tab:purple")
    ax_lr.set_xlabel("step")
    ax_lr.set_ylabel("learning rate")
    ax_lr.grid(alpha=0.3)
    if has_val:
        ax_val = axes[0][2]
        for key in VAL_KEYS:
            pts = [(r["step"], r[key]) for r in rows if key in r]
            if pts:
                xs, ys = zip(*pts, strict=True)
                ax_val.plot(xs, ys, marker="o", ms=3, label=key.removeprefix("val_"))
        ax_val.set_xlabel("step")
        ax_val.set_ylabel("validation")
        ax_val.set_ylim(0, 1)
        ax_val.legend(fontsize=8)
        ax_val.grid(alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    tmp.replace(path)
    return path
