"""PhraseCut (VGPhraseCut_v0) read from its released files.

Layout under ROOT::

    refer_{train,val,test,miniv}.json   list of tasks: task_id, image_id, phrase,
                                        instance_boxes (xywh), Polygons (per instance a list of
                                        polygons, each a list of [x, y])
    image_data_split.json               list of images: image_id, width, height, split
    images/<image_id>.jpg

The target mask of a task is the union of all its instances' polygons. PhraseCut phrases are
object-oriented referring expressions, so every positive sample is of kind ``"object"`` and the
paper's two-prompt test protocol (one object-oriented, one affordance-enriched prompt) does not
apply: at test time each task is one sample with its phrase as written.

Training follows the CLIPSeg recipe: the phrase is wrapped in a caption template with
probability ``p_template``, and with probability ``p_negative`` the phrase is swapped for one
from another image and the mask zeroed.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from services.segmenter.data.sample import Sample, access_rng, check_index
from services.segmenter.data.templates import caption_wrap

PHRASECUT_SPLITS: tuple[str, ...] = ("train", "val", "test", "miniv")


@dataclass(frozen=True)
class PhraseCutTask:
    """One referring task: a phrase and the polygons of every instance it refers to."""

    task_id: str
    image_id: int
    phrase: str
    polygons: tuple[tuple[np.ndarray, ...], ...]  # per instance, per polygon: (K, 2) float xy


@dataclass(frozen=True)
class ImageInfo:
    image_id: int
    width: int
    height: int
    split: str


def polygons_to_mask(
    polygons: Sequence[Sequence[np.ndarray]], height: int, width: int
) -> np.ndarray:
    """The union of all polygons (instances x polygons of (K, 2) xy points) as a bool mask.

    Points are rounded to the nearest pixel and filled with ``cv2.fillPoly`` (boundary pixels
    included). Polygons with fewer than 3 points enclose no area and are skipped.
    """
    canvas = np.zeros((height, width), dtype=np.uint8)
    rings = [
        np.round(np.asarray(poly, dtype=np.float64)).astype(np.int32).reshape(-1, 1, 2)
        for instance in polygons
        for poly in instance
        if len(poly) >= 3
    ]
    for ring in rings:
        # One call per ring: fillPoly with several rings applies even-odd filling, which
        # would cut overlapping instances out of each other instead of taking the union.
        cv2.fillPoly(canvas, [ring], 1)
    return canvas.astype(bool)


def _load_json(path: Path) -> Any:
    if not path.is_file():
        raise FileNotFoundError(
            f"PhraseCut file {path} not found: ROOT must be the VGPhraseCut_v0 folder holding "
            "refer_{train,val,test,miniv}.json, image_data_split.json and images/"
        )
    with path.open() as fh:
        return json.load(fh)


def _parse_task(raw: dict[str, Any], where: str) -> PhraseCutTask:
    try:
        instances = raw["Polygons"]
        polygons = tuple(
            tuple(np.asarray(poly, dtype=np.float64).reshape(-1, 2) for poly in instance)
            for instance in instances
        )
        return PhraseCutTask(
            task_id=str(raw["task_id"]),
            image_id=int(raw["image_id"]),
            phrase=str(raw["phrase"]).strip(),
            polygons=polygons,
        )
    except KeyError as exc:
        raise ValueError(f"{where}: task lacks the field {exc.args[0]!r}") from None
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{where}: malformed task {raw.get('task_id')!r}: {exc}") from None


def load_image_rgb(path: Path) -> np.ndarray:
    """An image file as uint8 HxWx3 RGB, with an error that names the file."""
    data = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if data is None:
        raise FileNotFoundError(f"cannot read image {path} (missing or not an image)")
    return np.ascontiguousarray(data[:, :, ::-1])


class PhraseCutDataset:
    """PhraseCut tasks of one split as :class:`Sample` s (see the module docstring)."""

    name = "phrasecut"

    def __init__(
        self,
        root: str | Path,
        split: str = "train",
        *,
        train: bool,
        seed: int = 0,
        p_negative: float = 0.2,
        p_template: float = 0.5,
    ) -> None:
        if split not in PHRASECUT_SPLITS:
            raise ValueError(f"PhraseCut split {split!r} is not one of {PHRASECUT_SPLITS}")
        self.root = Path(root)
        self.split = split
        self.train = train
        self.seed = seed
        self.p_negative = p_negative if train else 0.0
        self.p_template = p_template if train else 0.0
        self.epoch = 0
        refer_path = self.root / f"refer_{split}.json"
        raw_tasks = _load_json(refer_path)
        if not isinstance(raw_tasks, list):
            raise ValueError(f"{refer_path}: expected a list of tasks, got {type(raw_tasks)}")
        self.tasks: list[PhraseCutTask] = [
            _parse_task(t, f"{refer_path}[{i}]") for i, t in enumerate(raw_tasks)
        ]
        info_path = self.root / "image_data_split.json"
        self.images: dict[int, ImageInfo] = {}
        for rec in _load_json(info_path):
            info = ImageInfo(
                int(rec["image_id"]), int(rec["width"]), int(rec["height"]), str(rec["split"])
            )
            self.images[info.image_id] = info
        missing = sorted({t.image_id for t in self.tasks} - self.images.keys())
        if missing:
            raise ValueError(
                f"{info_path} has no entry for image ids {missing[:5]}"
                f"{' ...' if len(missing) > 5 else ''} used by {refer_path.name}"
            )
        if train and p_negative > 0 and len({t.image_id for t in self.tasks}) < 2:
            raise ValueError(
                "PhraseCut negatives need phrases from at least two images; "
                f"{refer_path.name} has one. Use p_negative=0."
            )

    @property
    def kinds(self) -> tuple[str, ...]:
        """The kinds this dataset can yield in its mode."""
        if self.train:
            return ("object", "negative") if self.p_negative > 0 else ("object",)
        return ("object",)

    def __len__(self) -> int:
        return len(self.tasks)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def image_path(self, image_id: int) -> Path:
        return self.root / "images" / f"{image_id}.jpg"

    def mask_of(self, task: PhraseCutTask) -> np.ndarray:
        info = self.images[task.image_id]
        return polygons_to_mask(task.polygons, info.height, info.width)

    def __getitem__(self, index: int) -> Sample:
        i = check_index(index, len(self.tasks), "PhraseCut")
        task = self.tasks[i]
        info = self.images[task.image_id]
        image = load_image_rgb(self.image_path(task.image_id))
        if image.shape[:2] != (info.height, info.width):
            raise ValueError(
                f"image {task.image_id}.jpg is {image.shape[1]}x{image.shape[0]} but "
                f"image_data_split.json says {info.width}x{info.height}"
            )
        source_id = f"phrasecut/{task.task_id}"
        if not self.train:
            return Sample(image, self.mask_of(task), task.phrase, "object", source_id)
        rng = access_rng(self.name, self.seed, self.epoch, i)
        if rng.random() < self.p_negative:
            phrase = self._foreign_phrase(task, rng)
            mask = np.zeros(image.shape[:2], dtype=bool)
            kind = "negative"
        else:
            phrase, mask, kind = task.phrase, self.mask_of(task), "object"
        if rng.random() < self.p_template:
            phrase = caption_wrap(phrase, rng)
        return Sample(image, mask, phrase, kind, source_id)

    def _foreign_phrase(self, task: PhraseCutTask, rng: np.random.Generator) -> str:
        """A phrase from a task on another image that does not repeat this task's phrase."""
        n = len(self.tasks)
        for _ in range(32):  # tasks are grouped by image: draw uniformly first
            other = self.tasks[int(rng.integers(n))]
            if other.image_id != task.image_id and other.phrase.lower() != task.phrase.lower():
                return other.phrase
        start = int(rng.integers(n))
        for k in range(n):
            other = self.tasks[(start + k) % n]
            if other.image_id != task.image_id and other.phrase.lower() != task.phrase.lower():
                return other.phrase
        raise ValueError("no phrase from another image differs from this task's phrase")
