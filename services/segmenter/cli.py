"""Commands of the segmenter room. Arguments only: handlers import torch when they run."""

from __future__ import annotations

import argparse


def _metrics(args: argparse.Namespace) -> int:
    from services.segmenter.metrics.report import run_metrics_command

    return run_metrics_command(args)


def _segment(args: argparse.Namespace) -> int:
    from services.segmenter.segment_cli import run_segment_command

    return run_segment_command(args)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "metrics",
        help="score predicted masks against ground truth (MAE, S, wF, F, E measures)",
        description=(
            "Compare predicted probability maps with ground-truth masks, both as PNG files with "
            "matching names, using exactly the PySODMetrics 1.6.2 definitions. Prints a table "
            "in the paper's column order (MAE, Sm, wF, maxF, then the rest)."
        ),
    )
    p.add_argument("--pred", required=True, help="folder of predicted maps (PNG, 0..255)")
    p.add_argument("--gt", required=True, help="folder of ground-truth masks (PNG, >128 = object)")
    p.add_argument(
        "--json",
        action="store_true",
        help="also print one JSON object on the last line: n, mae, sm, wfm, maxf, meanf, adpf, "
        "maxe, meane, adpe",
    )
    p.set_defaults(func=_metrics)

    p = sub.add_parser(
        "segment",
        help="segment what a prompt refers to in one image",
        description=(
            "Run a CLIPUNetr-family checkpoint (safetensors + JSON config in one folder) on one "
            "image and write the probability map as an 8-bit PNG, optionally with an overlay."
        ),
    )
    p.add_argument(
        "--checkpoint",
        default=None,
        help="checkpoint folder (default: the shipped models/tabletop-tiny)",
    )
    p.add_argument("--image", required=True, help="input image (any size, RGB or gray)")
    p.add_argument("--prompt", required=True, help='referring expression, e.g. "the yellow banana"')
    p.add_argument("--out", required=True, help="output mask PNG (probability x 255)")
    p.add_argument("--overlay", default=None, help="also write the image with the mask overlaid")
    p.add_argument("--device", default="cpu", help="torch device: cpu, cuda, cuda:1 ...")
    p.set_defaults(func=_segment)
