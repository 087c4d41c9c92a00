"""``promptservo evaluate``: the paper's §IV protocol on a test set, per prompt kind and overall.

Protocol (paper §IV-A): each test image/referent is predicted twice, once with an
object-oriented prompt and once with an affordance-enriched one (the test datasets yield the
two as consecutive samples sharing a ``source_id``). Each kind is scored over its own
predictions with :class:`~services.segmenter.metrics.SODMetrics` (the PySODMetrics
definitions), and **overall is the mean of the two kinds' scores**, metric by metric:
``overall[m] = (object[m] + affordance[m]) / 2`` ("we take the average metric scores of the two
predictions"). For the per-image metrics (MAE, Sm, wF, adaptive F/E) that equals the mean over
all predictions when both kinds have the same count, as in the protocol; for the curve maxima
(maxF, maxE) it is the mean of the two kinds' maxima, not the maximum of a pooled curve.
``overall.n`` counts the predictions of both kinds. A dataset without affordance samples
(PhraseCut) has overall = object. Predictions are scored at the dataset images' size: the
model runs at its native size and its fused map is resized back bilinearly
(:class:`~services.segmenter.inference.Segmenter`).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from services.segmenter.metrics import RESULT_KEYS, ImageMetrics, SODMetrics, format_table

SCORED_KINDS: tuple[str, ...] = ("object", "affordance")
TABLE_KEYS: tuple[str, ...] = ("mae", "sm", "wfm", "maxf")
#: Where a prediction's confident pixels can mostly lie (see :func:`locate`).
LOCATIONS: tuple[str, ...] = ("target", "rest of object", "other object", "background", "empty")


def locate(
    pred: np.ndarray,
    target: np.ndarray,
    referent: np.ndarray,
    others: Sequence[np.ndarray],
    threshold: float = 0.5,
) -> str:
    """Where most of ``pred``'s confident pixels (>= ``threshold``) lie: one of :data:`LOCATIONS`.

    ``target`` is the ground truth, ``referent`` the whole referred object (a superset of the
    target for a part prompt), ``others`` the other objects' masks, disjoint from it and from
    each other as the renderer's labels are. "other object" counts the single other object
    holding the most pixels, so a map split over distractors still reads as a grounding error;
    "background" is what lies on no object (a map bled past a thin target); "empty" is a map
    with no confident pixel. Ties go to the earlier location.
    """
    sel = np.asarray(pred) >= threshold
    if not sel.any():
        return "empty"
    target = target.astype(bool)
    on_target = int((sel & target).sum())
    on_referent = int((sel & (referent.astype(bool) | target)).sum())
    on_others = [int((sel & o).sum()) for o in others]
    counts = {
        "target": on_target,
        "rest of object": on_referent - on_target,
        "other object": max(on_others, default=0),
        "background": int(sel.sum()) - on_referent - sum(on_others),
    }
    return max(counts, key=lambda k: counts[k])


#: The per-sample scalars whose group value is a plain mean over samples, and so can skip the
#: samples where the reference definition is undefined (NaN).
PER_SAMPLE_KEYS: tuple[str, ...] = ("mae", "sm", "wfm", "adpf", "adpe")


def _scalars(m: ImageMetrics) -> dict[str, float]:
    return {
        "mae": m.mae,
        "sm": m.sm,
        "wfm": m.wfm,
        "adpf": m.fm.adaptive,
        "adpe": m.em.adaptive,
    }


class GroupMeter:
    """A group's metrics where undefined per-sample scores are counted, not averaged in.

    Each sample is scored by :class:`SODMetrics` (the PySODMetrics values, unchanged); the group
    value of a per-sample metric (:data:`PER_SAMPLE_KEYS`) is then the mean over the samples
    where it is defined, and :attr:`undefined` counts the others per metric. PySODMetrics itself
    would return NaN for the whole group as soon as one sample's S-measure is undefined (a mask
    whose centroid lies on the last row or column leaves an empty quadrant), which says nothing
    about the other samples. The curve metrics (maxF, meanF, maxE, meanE) are finite for every
    sample and stay PySODMetrics' averaged curves.
    """

    def __init__(self) -> None:
        self.meter = SODMetrics()
        self.values: dict[str, list[float]] = {k: [] for k in PER_SAMPLE_KEYS}

    def __len__(self) -> int:
        return len(self.meter)

    def step(self, pred: np.ndarray, gt: np.ndarray) -> ImageMetrics:
        m = self.meter.step(pred, gt)
        for k, v in _scalars(m).items():
            self.values[k].append(float(v))
        return m

    @property
    def undefined(self) -> dict[str, int]:
        """Per metric, how many samples have an undefined (NaN) value; only non-zero counts."""
        out = {
            k: int(np.isnan(np.asarray(v, dtype=np.float64)).sum()) for k, v in self.values.items()
        }
        return {k: n for k, n in out.items() if n}

    def results(self) -> dict[str, float]:
        """The keys of :meth:`SODMetrics.results`; a per-sample metric is its mean over the
        samples where it is defined (NaN only when it is defined for none)."""
        out = self.meter.results()
        for k, v in self.values.items():
            arr = np.asarray(v, dtype=np.float64)
            ok = arr[~np.isnan(arr)]
            out[k] = float(np.mean(ok)) if ok.size else float("nan")
        return out


@dataclass
class Example:
    """One prediction kept for the qualitative figure."""

    image: np.ndarray
    mask: np.ndarray
    pred: np.ndarray
    prompt: str
    kind: str


@dataclass
class Evaluation:
    """Per-kind and overall results (each a dict with the keys of ``promptservo metrics``)."""

    results: dict[str, dict[str, float]]
    examples: list[Example] = field(default_factory=list)
    seconds: float = 0.0
    #: Per referent group (e.g. object kind "marker"): that group's per-kind and overall results.
    groups: dict[str, dict[str, dict[str, float]]] = field(default_factory=dict)
    #: Per group ("all" without groups), per prompt kind: how many predictions :func:`locate`
    #: puts in each of :data:`LOCATIONS`.
    grounding: dict[str, dict[str, dict[str, int]]] = field(default_factory=dict)
    #: Per prompt kind, per metric: how many predictions have an undefined score (left out of
    #: that metric's mean). Only kinds and metrics with at least one.
    undefined: dict[str, dict[str, int]] = field(default_factory=dict)
    #: Absent-object prompts (negative samples) and present-object ones: see :func:`absent_report`.
    absent: dict[str, Any] = field(default_factory=dict)

    def undefined_note(self) -> str:
        """One line per (prompt kind, metric) with undefined per-sample scores, or ''."""
        lines = []
        for kind, counts in self.undefined.items():
            n = int(self.results[kind]["n"])
            for key, c in counts.items():
                lines.append(
                    f"note: {kind} {key}: undefined for {c} of {n} predictions (e.g. a mask whose "
                    f"centroid lies on the image border, where PySODMetrics' S is NaN); the mean "
                    f"is over the {n - c} where it is defined"
                )
        return "\n".join(lines)

    def table(self) -> str:
        rows = {k: self.results[k] for k in ("overall", *SCORED_KINDS) if k in self.results}
        return format_table(rows)

    def weakest_first(self) -> list[str]:
        """The groups, worst object-prompt Sm first."""

        def order(name: str) -> float:
            sm = self.groups[name].get("object", self.groups[name]["overall"]).get("sm", 0.0)
            return -1.0 if math.isnan(sm) else sm

        return sorted(self.groups, key=order)

    def group_table(self) -> str:
        """One row per (group, prompt kind), worst object-prompt Sm first, so weak classes lead."""
        rows = {
            f"{name} {kind}": r[kind]
            for name in self.weakest_first()
            for kind in SCORED_KINDS
            if kind in (r := self.groups[name])
        }
        return format_table(rows)

    def grounding_table(self) -> str:
        """One row per (group, prompt kind): the share of predictions in each location, the
        rows in the order of :meth:`group_table` (or by prompt kind without groups)."""
        names = [g for g in self.weakest_first() if g in self.grounding] or list(self.grounding)
        head = f"{'':<24}{'n':>5}" + "".join(f"{loc:>16}" for loc in LOCATIONS)
        lines = [head]
        for name in names:
            for kind in SCORED_KINDS:
                counts = self.grounding[name].get(kind)
                if not counts:
                    continue
                n = sum(counts.values())
                cells = "".join(f"{100 * counts.get(loc, 0) / n:>15.0f}%" for loc in LOCATIONS)
                lines.append(f"{name + ' ' + kind:<24}{n:>5}{cells}")
        return "\n".join(lines)

    def to_json(self) -> dict[str, Any]:
        def clean(r: dict[str, float]) -> dict[str, Any]:
            out: dict[str, Any] = {}
            for k in RESULT_KEYS:
                v = r.get(k)
                out[k] = None if isinstance(v, float) and math.isnan(v) else v
            return out

        payload: dict[str, Any] = {k: clean(v) for k, v in self.results.items()}
        if self.groups:
            payload["groups"] = {
                name: {k: clean(v) for k, v in r.items()} for name, r in self.groups.items()
            }
        if self.grounding:
            payload["grounding"] = self.grounding
        if self.undefined:
            payload["undefined"] = self.undefined
        if self.absent:
            payload["absent"] = self.absent
        return payload


EMPTY_THRESHOLD = 0.5


def is_empty(pred: np.ndarray, threshold: float = EMPTY_THRESHOLD) -> bool:
    """No pixel reaches ``threshold``: the map says "not here" (what the servo stops on)."""
    return not bool((np.asarray(pred) >= threshold).any())


def is_found(pred: np.ndarray, target: np.ndarray, threshold: float = EMPTY_THRESHOLD) -> bool:
    """The map is not empty and at least half of its confident pixels lie on the target."""
    sel = np.asarray(pred) >= threshold
    total = int(sel.sum())
    return total > 0 and 2 * int((sel & target.astype(bool)).sum()) >= total


def absent_report(tally: dict[str, list[int]]) -> dict[str, Any]:
    """Rates from per-kind counts ``[n, empty, found]``: ``negative`` holds absent-object prompts
    (``empty_rate``: share of empty maps, the right answer), the positive kinds hold
    ``found_rate`` (:func:`is_found`) and ``empty_rate`` (maps that miss a present object)."""
    out: dict[str, Any] = {}
    for kind, (n, empty, found) in tally.items():
        if not n:
            continue
        row: dict[str, Any] = {"n": n, "empty_rate": empty / n}
        if kind != "negative":
            row["found_rate"] = found / n
        out[kind] = row
    return out


def combine(per_kind: dict[str, dict[str, float]]) -> dict[str, float]:
    """Overall = the metric-wise mean of the scored kinds' results (see the module docstring)."""
    kinds = [k for k in SCORED_KINDS if k in per_kind]
    if not kinds:
        raise ValueError("nothing to combine: no object or affordance results")
    out: dict[str, float] = {"n": sum(int(per_kind[k]["n"]) for k in kinds)}
    for key in RESULT_KEYS:
        if key != "n":
            out[key] = float(np.mean([per_kind[k][key] for k in kinds]))
    return out


def evaluate_segmenter(
    segmenter: Any,
    samples: Sequence[Any],
    *,
    batch_size: int = 8,
    limit: int | None = None,
    keep_examples: int = 0,
    progress: bool = True,
    group_of: Callable[[int], str] | None = None,
    regions_of: Callable[[int], tuple[np.ndarray, list[np.ndarray]]] | None = None,
) -> Evaluation:
    """Score ``segmenter.predict`` on ``samples`` (``Sample`` s), per kind and overall.

    ``limit`` scores only the first ``limit`` samples (pairs stay whole when it is even);
    ``keep_examples`` keeps that many predictions, alternating kinds, for :func:`save_figure`.
    ``group_of(i)`` names sample i's group (the workspace's ``referent_kind``): each group is
    also scored on its own, into ``Evaluation.groups``. ``regions_of(i)`` gives sample i's
    referred object's mask and the other objects' (the workspace's ``referent_regions``): each
    prediction is then :func:`locate` d and tallied into ``Evaluation.grounding``.
    Negative samples (absent-object prompts, empty ground truth) are not part of the paper's
    protocol: they are predicted and only tallied into ``Evaluation.absent`` (the share of empty
    maps), beside the present objects' found and empty rates (:func:`absent_report`).
    Per-sample scores the reference leaves undefined are counted in ``Evaluation.undefined`` and
    left out of their group's mean (:class:`GroupMeter`).
    """
    from tqdm import tqdm

    n = len(samples) if limit is None else min(limit, len(samples))
    if n == 0:
        raise ValueError("the test set is empty")
    meters: dict[str, GroupMeter] = {}
    group_meters: dict[str, dict[str, GroupMeter]] = {}
    absent_tally: dict[str, list[int]] = {}
    grounding: dict[str, dict[str, dict[str, int]]] = {}
    examples: list[Example] = []
    start = time.perf_counter()
    bar = tqdm(total=n, desc="evaluating", unit="sample", disable=not progress, leave=False)
    with bar:
        for lo in range(0, n, batch_size):
            indexed = [(i, samples[i]) for i in range(lo, min(n, lo + batch_size))]
            indexed = [(i, s) for i, s in indexed if s.kind in (*SCORED_KINDS, "negative")]
            batch = [s for _, s in indexed]
            if batch:
                preds = segmenter.predict([s.image for s in batch], [s.prompt for s in batch])
                for (i, s), p in zip(indexed, preds, strict=True):
                    t = absent_tally.setdefault(s.kind, [0, 0, 0])
                    t[0] += 1
                    t[1] += is_empty(p)
                    if s.kind == "negative":
                        continue
                    t[2] += is_found(p, s.mask)
                    meters.setdefault(s.kind, GroupMeter()).step(p, s.mask)
                    group = group_of(i) if group_of is not None else "all"
                    if group_of is not None:
                        g = group_meters.setdefault(group, {})
                        g.setdefault(s.kind, GroupMeter()).step(p, s.mask)
                    if regions_of is not None:
                        where = locate(p, s.mask, *regions_of(i))
                        tally = grounding.setdefault(group, {})
                        counts = tally.setdefault(s.kind, dict.fromkeys(LOCATIONS, 0))
                        counts[where] += 1
                    if len(examples) < keep_examples:
                        examples.append(Example(s.image, s.mask, p, s.prompt, s.kind))
            bar.update(min(n, lo + batch_size) - lo)
    if not meters:
        raise ValueError("no object or affordance samples to score in the test set")
    per_kind = {k: meters[k].results() for k in SCORED_KINDS if k in meters}
    undefined = {k: u for k in SCORED_KINDS if k in meters and (u := meters[k].undefined)}
    results = {"overall": combine(per_kind), **per_kind}
    groups: dict[str, dict[str, dict[str, float]]] = {}
    for name, gm in group_meters.items():
        g = {k: gm[k].results() for k in SCORED_KINDS if k in gm}
        groups[name] = {"overall": combine(g), **g}
    seconds = time.perf_counter() - start
    absent = absent_report(absent_tally) if "negative" in absent_tally else {}
    return Evaluation(results, examples, seconds, groups, grounding, undefined, absent)


def save_figure(examples: Sequence[Example], path: str | Path, title: str = "") -> Path:
    """A qualitative grid: one row per example (image | ground truth | prediction), the prompt
    and its kind as the row's caption."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not examples:
        raise ValueError("no examples to draw")
    rows = len(examples)
    fig, axes = plt.subplots(rows, 3, figsize=(7.5, 2.6 * rows), squeeze=False)
    for r, ex in enumerate(examples):
        cells = (
            (ex.image, "image"),
            (ex.mask.astype(np.float32), "ground truth"),
            (ex.pred, "prediction"),
        )
        for c, (img, name) in enumerate(cells):
            ax = axes[r][c]
            if img.ndim == 2:
                ax.imshow(img, cmap="gray", vmin=0, vmax=1)
            else:
                ax.imshow(img)
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(name, fontsize=9)
        axes[r][0].set_ylabel(ex.kind, fontsize=8)
        axes[r][1].set_xlabel(f'"{ex.prompt}"', fontsize=8)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def run_evaluate_command(args: argparse.Namespace) -> int:
    """The handler of ``promptservo evaluate``."""
    import torch

    from services.cli import CliError
    from services.segmenter.checkpoint import CheckpointError
    from services.segmenter.data.spec import SpecError, open_dataset
    from services.segmenter.inference import Segmenter, default_model_dir

    if args.threads:
        torch.set_num_threads(args.threads)
    checkpoint = Path(args.checkpoint) if args.checkpoint else default_model_dir()
    try:
        segmenter = Segmenter.load(
            checkpoint,
            device=args.device,
            batch_size=args.batch_size,
            presence_gate=not getattr(args, "no_presence_gate", False),
        )
    except CheckpointError as exc:
        raise CliError(str(exc)) from exc
    try:
        samples = open_dataset(args.data, train=False, seed=args.seed, cache=args.cache)
    except (SpecError, FileNotFoundError, ValueError) as exc:
        raise CliError(str(exc)) from exc
    prerender = getattr(samples, "prerender", None)
    if prerender is not None:
        prerender()

    def needs(flag: str, method: str, what: str) -> Any:
        """The dataset's ``method`` that ``flag`` needs, or a clear error."""
        found = getattr(samples, method, None)
        if found is None:
            raise CliError(
                f"{flag} needs a dataset that knows {what}; {args.data!r} does not (use a "
                f"workspace: test split)"
            )
        return found

    group_of = (
        needs("--per-object", "referent_kind", "each referent's object kind")
        if args.per_object
        else None
    )
    regions_of = (
        needs("--grounding", "referent_regions", "every object's mask") if args.grounding else None
    )
    ev = evaluate_segmenter(
        segmenter,
        samples,
        batch_size=args.batch_size,
        limit=args.limit,
        keep_examples=args.figure_rows if args.figure else 0,
        group_of=group_of,
        regions_of=regions_of,
    )
    h, w = segmenter.size
    print(f"checkpoint {checkpoint} ({segmenter.config.model}, native {h}x{w}) on {args.data}")
    if segmenter.model.has_presence:
        state = (
            f"on (maps emptied below presence {segmenter.presence_threshold:.3f})"
            if segmenter.presence_gate
            else "off (--no-presence-gate: the decoder's maps as they are)"
        )
        print(f"presence gate {state}")
    print(ev.table())
    if ev.groups:
        print("\nper object kind (weakest object-prompt Sm first):")
        print(ev.group_table())
    if ev.grounding:
        print("\nwhere each prediction's confident pixels (>= 0.5) mostly lie:")
        print(ev.grounding_table())
    print(
        f"overall = mean of the object and affordance scores; {ev.results['overall']['n']} "
        f"predictions in {ev.seconds:.1f} s"
    )
    if ev.undefined:
        print(ev.undefined_note())
    if ev.absent:
        print("\nabsent-object prompts (negative) and present objects, maps at >= 0.5:")
        for kind, row in ev.absent.items():
            found = f", found {100 * row['found_rate']:.1f} %" if "found_rate" in row else ""
            print(f"  {kind:<11} n {row['n']:>4}: empty {100 * row['empty_rate']:.1f} %{found}")
    if args.json:
        out = Path(args.json)
        out.parent.mkdir(parents=True, exist_ok=True)
        payload = {
            **ev.to_json(),
            "checkpoint": str(checkpoint),
            "data": args.data,
            "presence_gate": segmenter.presence_gate,
        }
        out.write_text(json.dumps(payload, indent=2) + "\n", encoding="utf-8")
        print(f"wrote {out}")
    if args.figure:
        save_figure(ev.examples, args.figure, title=f"{checkpoint.name} on {args.data}")
        print(f"wrote {args.figure}")
    sys.stdout.flush()
    return 0
