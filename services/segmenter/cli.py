"""Commands of the segmenter room. Arguments only: handlers import torch when they run."""

from __future__ import annotations

import argparse


def _metrics(args: argparse.Namespace) -> int:
    from services.segmenter.metrics.report import run_metrics_command

    return run_metrics_command(args)


def _segment(args: argparse.Namespace) -> int:
    from services.segmenter.segment_cli import run_segment_command

    return run_segment_command(args)


def _train(args: argparse.Namespace) -> int:
    from services.segmenter.train.loop import run_train_command

    return run_train_command(args)


def _train_text(args: argparse.Namespace) -> int:
    from services.segmenter.train.paraphrase import run_train_text_command

    return run_train_text_command(args)


def _train_presence(args: argparse.Namespace) -> int:
    from services.segmenter.train.presence import run_train_presence_command

    return run_train_presence_command(args)


def _evaluate(args: argparse.Namespace) -> int:
    from services.segmenter.evaluate import run_evaluate_command

    return run_evaluate_command(args)


def _convert(args: argparse.Namespace) -> int:
    from services.segmenter.convert import run_convert_command

    return run_convert_command(args)


DATA_HELP = (
    "data spec: workspace:seed=S,n=N[,size=224][,split=train|test][,p_negative=0.2], "
    "phrasecut:ROOT[,split=...], umd:ROOT[,split=...]"
)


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
        help="segment what prompts refer to in images (one model load for all)",
        description=(
            "Run a CLIPUNetr-family checkpoint (safetensors + JSON config in one folder) on "
            "images and write each probability map as an 8-bit PNG, optionally with an overlay "
            "that shows the prompt. Repeat --image and --prompt: one prompt applies to every "
            "image, one image takes every prompt, equal counts pair up in order; the model "
            "loads once and the pairs run in batches. With several pairs --out and --overlay "
            "are folders (files named <image stem>-<prompt>.png)."
        ),
    )
    p.add_argument(
        "--checkpoint",
        default=None,
        help="checkpoint folder (default: the shipped models/tabletop-tiny)",
    )
    p.add_argument(
        "--image", required=True, action="append", help="input image (repeatable; RGB or gray)"
    )
    p.add_argument(
        "--prompt",
        required=True,
        action="append",
        help='referring expression, e.g. "the yellow banana" (repeatable; not empty)',
    )
    p.add_argument("--out", required=True, help="output mask PNG, or a folder for several pairs")
    p.add_argument("--overlay", default=None, help="also write overlays (a PNG, or a folder)")
    p.add_argument("--device", default="cpu", help="torch device: cpu, cuda, cuda:1 ...")
    p.add_argument("--batch-size", type=int, default=8, help="images per forward pass (8)")
    p.set_defaults(func=_segment)

    _register_train(sub)
    _register_train_text(sub)
    _register_train_presence(sub)
    _register_evaluate(sub)

    p = sub.add_parser(
        "convert",
        help="convert an official CLIPUNetr release checkpoint into a checkpoint folder",
        description=(
            "Read a checkpoint of the authors' CLIPUNetr release (clip., film_1, encoder1-4, "
            "decoder5-2, side1-5, outconv; see services/segmenter/model/release.py) and write "
            "our checkpoint folder (config.json + model.safetensors) with the clipunetr config "
            "whose tensors are exactly the release's, so it loads strictly. Fails, naming the "
            "keys, on any tensor left over or missing."
        ),
    )
    p.add_argument("checkpoint", help="the release's .pth (or .safetensors) file")
    p.add_argument("--out", required=True, help="output checkpoint folder")
    p.add_argument(
        "--input-size",
        type=int,
        default=None,
        help="native inference size in pixels (default: the CLIP's, 224 for ViT-B/16; the "
        "release's demo ran at 336)",
    )
    p.set_defaults(func=_convert)


def _register_train(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train",
        help="train a CLIPUNetr-family model (AdamW + cosine, hybrid loss; torchrun for DDP)",
        description=(
            "Train a segmentation model on a data spec with AdamW and cosine annealing from "
            "--lr to --lr-min (the paper's CLIPSeg recipe), the hybrid loss, mixed precision on "
            "CUDA, gradient accumulation, checkpoints and --resume. OUT ends as a checkpoint "
            "folder (config.json + model.safetensors) with log.csv, curve.png and state/. "
            "Multi-GPU / multi-node: torchrun --nproc_per_node G -m services train ..."
        ),
    )
    p.add_argument("--model", required=True, help="clipunetr, clipseg, clipseg-sides, ...")
    p.add_argument("--backbone", default="tabletop-tiny", help="backbone name or JSON file")
    p.add_argument("--pretrained", default=None, help="local CLIP weights file (no download)")
    p.add_argument("--finetune", action="store_true", help="train the backbone too")
    p.add_argument("--data", required=True, help=DATA_HELP)
    p.add_argument("--out", required=True, help="output folder (checkpoint, logs, state)")
    p.add_argument("--val", default=None, help="validation data spec (test protocol)")
    p.add_argument("--val-every", type=int, default=None, help="steps between validations")
    p.add_argument("--val-limit", type=int, default=64, help="validation samples scored")
    p.add_argument("--steps", type=int, default=1000, help="optimiser steps (default 1000)")
    p.add_argument("--batch-size", type=int, default=16, help="micro-batch per process")
    p.add_argument("--accum", type=int, default=1, help="micro-batches per optimiser step")
    p.add_argument(
        "--prompts-per-view",
        type=int,
        default=1,
        help="dense supervision: prompts per view per step, one image forward (workspace; 1)",
    )
    p.add_argument("--lr", type=float, default=1e-3, help="peak learning rate (1e-3)")
    p.add_argument("--lr-min", type=float, default=1e-4, help="final cosine rate (1e-4)")
    p.add_argument("--warmup", type=int, default=0, help="linear warm-up steps (0)")
    p.add_argument("--weight-decay", type=float, default=1e-4, help="AdamW weight decay")
    p.add_argument("--loss", choices=("hybrid", "bce"), default="hybrid", help="loss (hybrid)")
    p.add_argument("--input-size", type=int, default=None, help="native input size in pixels")
    p.add_argument(
        "--workers",
        type=int,
        default=0,
        help="DataLoader worker processes; a workspace set not yet in --cache is also rendered "
        "in this many processes before training",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of init, samples and prompts")
    p.add_argument(
        "--amp",
        choices=("auto", "bf16", "fp16", "off"),
        default="auto",
        help="mixed precision (auto: bf16/fp16 on CUDA, off on CPU)",
    )
    p.add_argument("--resume", action="store_true", help="continue from OUT/state/latest.pt")
    p.add_argument(
        "--reschedule",
        action="store_true",
        help="with --resume: accept a new --steps; the cosine continues from the saved step "
        "towards the new end",
    )
    p.add_argument("--device", default="auto", help="auto, cpu, cuda, cuda:1 ...")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads per process")
    p.add_argument("--cache", default=None, help="folder keeping rendered workspace views")
    p.add_argument("--log-every", type=int, default=10, help="steps between CSV rows")
    p.add_argument("--save-every", type=int, default=500, help="steps between checkpoints")
    p.add_argument("--no-augment", action="store_true", help="no flips / colour jitter")
    p.add_argument(
        "--model-arg",
        action="append",
        metavar="KEY=VALUE",
        help="decoder option (JSON value), repeatable, e.g. film=all or widths=[8,16,32,64]",
    )
    p.add_argument(
        "--init",
        default=None,
        metavar="DIR",
        help="warm-start from a checkpoint folder's weights (new modules keep their init)",
    )
    p.add_argument(
        "--text-warmup",
        type=int,
        default=0,
        metavar="STEPS",
        help="first teach the text tower to tell referents apart (kind/colour/part heads on "
        "world prompts; no images); the stand-in for CLIP pretraining (0: off)",
    )
    p.add_argument("--text-warmup-lr", type=float, default=1e-3, help="its peak rate (1e-3)")
    p.add_argument(
        "--freeze-text", action="store_true", help="hold the text tower fixed while training"
    )
    p.add_argument(
        "--freeze-image",
        action="store_true",
        help="hold the image tower fixed (with --finetune only the text tower trains)",
    )
    p.add_argument(
        "--align-weight",
        type=float,
        default=0.0,
        metavar="W",
        help="add W x a token-text alignment loss: each prompt's mask supervises the image "
        "tower's last-tap tokens directly, LSeg-style; a training-only head, not exported (0)",
    )
    p.set_defaults(func=_train)


def _register_train_text(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train-text",
        help="teach a trained model's text tower new wordings (paraphrase matching), and with "
        "--absent-null to draw nothing for things outside the catalogue",
        description=(
            "Fine-tune only the text tower of a checkpoint so that other wordings of a referent "
            "(commands, politeness, synonyms, uses, typos: the rich grammar's training pool) "
            "land on the embedding its template prompts already have, while the templates keep "
            "theirs. The image tower and decoder are untouched, so the model still does what it "
            "did with templates. Minutes on a CPU (no images, except the few views --absent-null "
            "renders to fit its null embedding). Prints, and writes to "
            "OUT/paraphrase.json, how far held-out wordings (never trained on) lie from their "
            "referent before and after. Score the result with `promptservo evaluate --data "
            "workspace:...,wording=heldout`."
        ),
    )
    p.add_argument("--checkpoint", default=None, help="checkpoint folder (default: shipped)")
    p.add_argument("--out", required=True, help="folder for the new checkpoint")
    p.add_argument("--steps", type=int, default=2000, help="optimiser steps (2000)")
    p.add_argument("--batch-size", type=int, default=256, help="wordings per step (256)")
    p.add_argument("--lr", type=float, default=3e-4, help="peak learning rate, one-cycle (3e-4)")
    p.add_argument(
        "--pool", type=int, default=16384, help="training wordings drawn from random scenes (16384)"
    )
    p.add_argument(
        "--heldout", type=int, default=2048, help="held-out wordings scored before/after (2048)"
    )
    p.add_argument(
        "--temperature", type=float, default=0.1, help="InfoNCE temperature of the contrast (0.1)"
    )
    p.add_argument(
        "--contrast-weight", type=float, default=0.2, help="weight of the contrastive term (0.2)"
    )
    p.add_argument(
        "--anchor-weight",
        type=float,
        default=1.0,
        help="weight of keeping template embeddings where they were (1.0)",
    )
    p.add_argument(
        "--absent-null",
        action="store_true",
        help="also teach prompts about things outside the catalogue ('the laptop') to land on a "
        "null embedding, one fitted first so that the decoder draws nothing on rendered views",
    )
    p.add_argument(
        "--null-views", type=int, default=64, help="views rendered to fit the null embedding (64)"
    )
    p.add_argument(
        "--absent-weight", type=float, default=1.0, help="weight of the absent-object term (1.0)"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the wordings and batches (0)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_train_text)


def _register_train_presence(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train-presence",
        help="give a trained model a presence head: an empty map, not a false one, for a "
        "prompt about nothing in view",
        description=(
            "Attach a small presence head to a clipunetr checkpoint and train it, everything "
            "else frozen, to say whether the prompt's referent is in view at all. Where it says "
            "absent, the segmenter returns an empty map and the servo ends the task as 'target "
            "not found'. The maps of the prompts it lets through do not change. The labels come "
            "from --data's prompt sampler (p_negative: prompts about kinds not in the scene; "
            "grammar=rich adds things outside the catalogue). The threshold is set on --val "
            "(test views with absent=1) to keep --keep of the present prompts whose map is "
            "non-empty. One image forward per view, then seconds per 1000 steps. Writes "
            "OUT/presence.json with the gate's rates on --val."
        ),
    )
    p.add_argument("--checkpoint", default=None, help="checkpoint folder (default: shipped)")
    p.add_argument("--out", required=True, help="folder for the new checkpoint")
    p.add_argument(
        "--data",
        default=None,
        help="training views and prompts (default: workspace:seed=0,n=VIEWS,size=NATIVE,"
        "grammar=rich,p_negative=0.5)",
    )
    p.add_argument(
        "--val",
        default=None,
        help="threshold and report set (default: workspace:split=test,seed=3,n=100,"
        "size=NATIVE,absent=1)",
    )
    p.add_argument("--views", type=int, default=6000, help="training views used (6000)")
    p.add_argument(
        "--prompts-per-view", type=int, default=1, help="prompts drawn per training view (1)"
    )
    p.add_argument("--steps", type=int, default=1500, help="optimiser steps (1500)")
    p.add_argument("--batch-size", type=int, default=128, help="prompts per step (128)")
    p.add_argument("--lr", type=float, default=2e-3, help="peak learning rate, one-cycle (2e-3)")
    p.add_argument("--hidden", type=int, default=64, help="hidden width of the head (64)")
    p.add_argument(
        "--keep",
        type=float,
        default=0.975,
        help="share of --val's present prompts with a non-empty map that the gate must pass "
        "(0.975)",
    )
    p.add_argument("--cache", default=None, help="folder of rendered workspace views to reuse")
    p.add_argument("--seed", type=int, default=0, help="seed of the prompts and batches (0)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_train_presence)


def _register_evaluate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "evaluate",
        help="the paper's test protocol: MAE, Sm, wF, maxF overall and per prompt kind",
        description=(
            "Score a checkpoint on a test set: each image/referent once with an object-oriented "
            "and once with an affordance-enriched prompt; overall is the mean of the two kinds' "
            "scores. workspace:split=test,seed=S,n=N renders a test split on the fly."
        ),
    )
    p.add_argument("--checkpoint", default=None, help="checkpoint folder (default: shipped)")
    p.add_argument("--data", required=True, help=DATA_HELP)
    p.add_argument("--json", default=None, help="write overall/object/affordance results here")
    p.add_argument("--figure", default=None, help="write a qualitative grid PNG here")
    p.add_argument("--figure-rows", type=int, default=6, help="rows of the figure (6)")
    p.add_argument("--batch-size", type=int, default=8, help="inference batch (8)")
    p.add_argument("--limit", type=int, default=None, help="score only the first N samples")
    p.add_argument(
        "--per-object",
        action="store_true",
        help="also score each object kind on its own (workspace test splits; in --json as "
        "'groups'), weakest first, so a weak class shows instead of hiding in the mean",
    )
    p.add_argument(
        "--grounding",
        action="store_true",
        help="also count where each prediction's confident pixels lie: the target, the rest of "
        "the referred object, another object, the background, or nowhere (workspace test "
        "splits; per object kind with --per-object; in --json as 'grounding'), which tells "
        "grounding errors from shape errors",
    )
    p.add_argument("--seed", type=int, default=0, help="prompt seed of the test protocol")
    p.add_argument(
        "--no-presence-gate",
        action="store_true",
        help="score the decoder's maps as they are, without the presence head's gate (for a "
        "model that has one)",
    )
    p.add_argument("--cache", default=None, help="folder keeping rendered workspace views")
    p.add_argument("--device", default="cpu", help="torch device: cpu, cuda, cuda:1 ...")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.set_defaults(func=_evaluate)
