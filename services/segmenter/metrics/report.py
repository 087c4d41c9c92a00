"""``promptservo metrics``: score a folder of predicted maps against a folder of masks.

The shell around :class:`~services.segmenter.metrics.SODMetrics`: find the PNG pairs, check
them before spending time (names, headers, sizes), decode them as
``cv2.imread(path, cv2.IMREAD_GRAYSCALE)`` does, and print the paper's table.
"""

from __future__ import annotations

import argparse
import json
import math
import struct
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from services.cli import CliError
from services.segmenter.metrics.accumulator import RESULT_KEYS, SODMetrics

COLUMNS: tuple[tuple[str, str], ...] = (
    ("mae", "MAE"),
    ("sm", "Sm"),
    ("wfm", "wF"),
    ("maxf", "maxF"),
    ("meanf", "meanF"),
    ("adpf", "adpF"),
    ("maxe", "maxE"),
    ("meane", "meanE"),
    ("adpe", "adpE"),
)
"""(result key, column header) in the paper's order: MAE, Sm, wF, maxF, then the rest."""

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_SHOW = 8  # file names quoted per problem before "and N more"


# ---------------------------------------------------------------------------------------------
# Pure formatting


def format_table(
    results: Mapping[str, float] | Mapping[str, Mapping[str, float]], title: str | None = None
) -> str:
    """The metrics as a fixed-width text table, 4 decimals, columns in the paper's order.

    ``results`` is one :meth:`SODMetrics.results` dict (one unlabelled row) or a mapping from
    row label to such dicts (e.g. overall / object / affordance). A missing value prints as
    ``-`` and NaN as ``nan``.
    """
    single = "mae" in results or "n" in results
    rows: Mapping[str, Mapping[str, float]] = (
        {"": results} if single else results  # type: ignore[dict-item]
    )
    label_width = max((len(label) for label in rows), default=0)
    n_width = max([1] + [len(_fmt_n(r.get("n"))) for r in rows.values()])
    width = 7

    def line(label: str, n: str, cells: Sequence[str]) -> str:
        head = f"{label:<{label_width}}  " if label_width else ""
        return head + f"{n:>{n_width}}" + "".join(f"  {c:>{width}}" for c in cells)

    out = [] if title is None else [title]
    out.append(line("", "n", [header for _, header in COLUMNS]))
    for label, row in rows.items():
        out.append(line(label, _fmt_n(row.get("n")), [_fmt_value(row.get(k)) for k, _ in COLUMNS]))
    return "\n".join(out)


def _fmt_n(n: object) -> str:
    return "-" if n is None else str(n)


def _fmt_value(value: object) -> str:
    if value is None:
        return "-"
    v = float(value)  # type: ignore[arg-type]
    return "nan" if math.isnan(v) else f"{v:.4f}"


def results_json(results: Mapping[str, float]) -> str:
    """One-line JSON of the results; NaN becomes null so that strict parsers accept it."""
    clean = {
        k: (None if isinstance(v, float) and math.isnan(v) else v)
        for k, v in results.items()
        if k in RESULT_KEYS
    }
    return json.dumps(clean, allow_nan=False)


# ---------------------------------------------------------------------------------------------
# Folder checks


def _png_names(folder: Path, flag: str) -> set[str]:
    if not folder.exists():
        raise CliError(f"{flag} folder {folder} does not exist")
    if not folder.is_dir():
        raise CliError(f"{flag} {folder} is not a folder: pass the folder that holds the PNGs")
    names = {p.name for p in folder.iterdir() if p.suffix.lower() == ".png" and p.is_file()}
    if not names:
        raise CliError(f"{flag} folder {folder} contains no .png files")
    return names


def _some(names: Sequence[str]) -> str:
    shown = ", ".join(names[:_SHOW])
    return shown + (f" and {len(names) - _SHOW} more" if len(names) > _SHOW else "")


def _match_names(pred_dir: Path, gt_dir: Path) -> list[str]:
    preds = _png_names(pred_dir, "--pred")
    gts = _png_names(gt_dir, "--gt")
    no_pred = sorted(gts - preds)
    no_gt = sorted(preds - gts)
    if no_pred or no_gt:
        problems = []
        if no_pred:
            problems.append(
                f"{len(no_pred)} ground-truth mask(s) in {gt_dir} have no prediction in "
                f"{pred_dir}: {_some(no_pred)}"
            )
        if no_gt:
            problems.append(
                f"{len(no_gt)} extra prediction(s) in {pred_dir} have no ground truth in "
                f"{gt_dir}: {_some(no_gt)}"
            )
        raise CliError(
            "the folders do not pair up; "
            + "; ".join(problems)
            + ". Every PNG in --pred needs a PNG of the same name in --gt and vice versa: "
            "add the missing files or move the extra ones out."
        )
    return sorted(preds)


def _png_size(path: Path) -> tuple[int, int] | str:
    """(height, width) from the PNG header, or why it cannot be read."""
    try:
        with path.open("rb") as f:
            head = f.read(24)
    except OSError as exc:
        return f"cannot open ({exc.strerror or exc})"
    if len(head) < 24 or not head.startswith(_PNG_SIGNATURE) or head[12:16] != b"IHDR":
        return "not a PNG file"
    width, height = struct.unpack(">II", head[16:24])
    return int(height), int(width)


def _check_headers(pred_dir: Path, gt_dir: Path, names: Sequence[str]) -> None:
    unreadable: list[str] = []
    mismatched: list[str] = []
    for name in names:
        sizes = []
        for folder in (pred_dir, gt_dir):
            size = _png_size(folder / name)
            if isinstance(size, str):
                unreadable.append(f"{folder / name} ({size})")
            sizes.append(size)
        if all(isinstance(s, tuple) for s in sizes) and sizes[0] != sizes[1]:
            (ph, pw), (gh, gw) = sizes
            mismatched.append(f"{name} (pred {ph}x{pw}, gt {gh}x{gw})")
    problems = []
    if unreadable:
        problems.append(
            f"{len(unreadable)} file(s) cannot be read: {_some(unreadable)}; re-export them as "
            "PNG images"
        )
    if mismatched:
        problems.append(
            f"{len(mismatched)} pair(s) differ in size (height x width): {_some(mismatched)}; "
            "the metrics compare pixel by pixel, so resize each prediction to its mask's size"
        )
    if problems:
        raise CliError("; ".join(problems))


def _read_grey(path: Path) -> np.ndarray:
    import cv2

    try:
        data = np.frombuffer(path.read_bytes(), dtype=np.uint8)
    except OSError as exc:
        raise CliError(f"cannot read {path}: {exc.strerror or exc}") from exc
    image = cv2.imdecode(data, cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise CliError(f"cannot decode {path}: the PNG is damaged; re-export it")
    return image


# ---------------------------------------------------------------------------------------------
# Command


def score_folders(pred_dir: Path, gt_dir: Path) -> tuple[dict[str, float], list[str]]:
    """Score every same-named PNG pair; returns the results and the files whose S is NaN."""
    from tqdm import tqdm

    names = _match_names(pred_dir, gt_dir)
    _check_headers(pred_dir, gt_dir, names)
    acc = SODMetrics()
    nan_sm: list[str] = []
    with tqdm(names, desc="metrics", unit="img", file=sys.stderr, dynamic_ncols=True) as bar:
        for name in bar:
            pred, gt = _read_grey(pred_dir / name), _read_grey(gt_dir / name)
            if pred.shape != gt.shape:  # the header said otherwise (e.g. an orientation tag)
                raise CliError(
                    f"{name}: decoded sizes differ (pred {pred.shape[0]}x{pred.shape[1]}, gt "
                    f"{gt.shape[0]}x{gt.shape[1]}); resize the prediction to the mask's size"
                )
            if math.isnan(acc.step(pred, gt).sm):
                nan_sm.append(name)
    return acc.results(), nan_sm


def run_metrics_command(args: argparse.Namespace) -> int:
    """Handler of ``promptservo metrics --pred DIR --gt DIR [--json]``."""
    pred_dir, gt_dir = Path(args.pred), Path(args.gt)
    results, nan_sm = score_folders(pred_dir, gt_dir)
    if nan_sm:
        print(
            f"note: S-measure is NaN for {len(nan_sm)} image(s) ({_some(nan_sm)}): the object's "
            "centroid lies on the last row or column, where PySODMetrics 1.6.2 (and the "
            "original MATLAB code) average an empty quadrant; the dataset Sm is then NaN too",
            file=sys.stderr,
        )
    print(format_table(results, title=f"{results['n']} images, pred {pred_dir}, gt {gt_dir}"))
    if args.json:
        print(results_json(results))
    return 0
