"""UMD part-affordance images (the real-image basis of UMD+GT) with referring prompts.

Layout under ROOT (either the ``part-affordance-dataset`` folder or its parent)::

    tools/<category>_<NN>/<category>_<NN>_<frame>_rgb.jpg     (``*_depth.png`` ignored)
    tools/<category>_<NN>/<category>_<NN>_<frame>_label.mat   ``gt_label``: 0 background,
        1..7 = grasp, cut, scoop, contain, pound, support, wrap-grasp
    category_split.txt / novel_split.txt (optional)           lines "<1|2> <tool folder>"

The paper re-annotates UMD with 39 prompt templates. Here each frame offers these prompts:
an object-oriented prompt for the whole tool (mask = every non-zero label) and, for each
affordance label present, an affordance-enriched prompt (mask = that label). Both come from the
world's templates over the category name (``services.world.prompts.object_prompt_for`` and
``affordance_prompt_for``), so simulated and real data share one prompt vocabulary.

Training: each access picks the kind 50/50 (so both kinds that the test averages are equally
trained), then a present affordance uniformly; with probability ``p_negative`` the prompt
instead names a different, non-confusable tool category and the mask is empty.

Test (the paper's protocol): frame k gives samples 2k (object-oriented, whole tool) and 2k+1
(affordance-enriched, one present affordance chosen by the seed), sharing a ``source_id``.

Splits are by tool instance folder, never by frame (frames of one tool are turntable views of
the same object, so a frame split would leak). With ``category_split.txt`` (``protocol=
category``, the novel-instance split of the AffordanceNet lineage) or ``novel_split.txt``
(``protocol=novel``, held-out categories) present, id 1 is train and id 2 is test; those files
define no validation split. Without the file, the k-th folder (0-based) of each category in
sorted order is test when ``k % 4 == 1``, else val when ``k % 10 == 3``, else train; every
category with at least two instances thus appears in both train and test.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.io

from services.segmenter.data.phrasecut import load_image_rgb
from services.segmenter.data.sample import Sample, access_rng, check_index, pick

#: ``gt_label`` values 1..7 in the dataset's order.
UMD_AFFORDANCES: tuple[str, ...] = (
    "grasp",
    "cut",
    "scoop",
    "contain",
    "pound",
    "support",
    "wrap-grasp",
)

#: The 17 UMD tool categories.
UMD_CATEGORIES: tuple[str, ...] = (
    "bowl",
    "cup",
    "hammer",
    "knife",
    "ladle",
    "mallet",
    "mug",
    "pot",
    "saw",
    "scissors",
    "scoop",
    "shears",
    "shovel",
    "spoon",
    "tenderizer",
    "trowel",
    "turner",
)

#: Categories close enough that naming one on an image of the other is not a true negative.
CONFUSABLE: tuple[frozenset[str], ...] = (
    frozenset({"cup", "mug"}),
    frozenset({"bowl", "pot"}),
    frozenset({"hammer", "mallet", "tenderizer"}),
    frozenset({"scissors", "shears"}),
    frozenset({"ladle", "scoop", "spoon"}),
    frozenset({"shovel", "trowel"}),
    frozenset({"knife", "saw"}),
)

#: Natural names for categories whose dataset names read oddly in a sentence.
DISPLAY_NAMES: dict[str, str] = {"tenderizer": "meat tenderizer", "turner": "spatula"}

UMD_SPLITS: tuple[str, ...] = ("train", "val", "test", "all")
UMD_PROTOCOLS: dict[str, str] = {"category": "category_split.txt", "novel": "novel_split.txt"}

_FOLDER = re.compile(r"^(?P<category>.+?)_(?P<nn>\d+)$")
_LABEL_SUFFIX = "_label.mat"


def tool_category(folder: str) -> str:
    """``"knife_01" -> "knife"``; an error if the folder does not end in ``_NN``."""
    m = _FOLDER.match(folder)
    if m is None:
        raise ValueError(f"UMD tool folder {folder!r} does not look like <category>_<NN>")
    return m.group("category")


def load_label(path: Path) -> np.ndarray:
    """``gt_label`` of a ``*_label.mat`` as a uint8 HxW map, validated to 0..7."""
    try:
        data = scipy.io.loadmat(str(path))
    except (OSError, ValueError) as exc:
        raise ValueError(f"cannot read UMD label file {path}: {exc}") from None
    if "gt_label" not in data:
        keys = sorted(k for k in data if not k.startswith("__"))
        raise ValueError(f"{path} has no 'gt_label' variable (it has {keys})")
    label = np.asarray(data["gt_label"])
    if label.ndim != 2:
        raise ValueError(f"{path}: gt_label must be HxW, got shape {label.shape}")
    if label.size and (label.min() < 0 or label.max() > len(UMD_AFFORDANCES)):
        raise ValueError(
            f"{path}: gt_label values must be 0..{len(UMD_AFFORDANCES)}, got "
            f"{label.min()}..{label.max()}"
        )
    return label.astype(np.uint8)


def _dataset_root(root: Path) -> Path:
    for candidate in (root, root / "part-affordance-dataset"):
        if (candidate / "tools").is_dir():
            return candidate
    raise FileNotFoundError(
        f"UMD root {root} has no tools/ folder: point it at part-affordance-dataset/ (or its "
        "parent), which holds tools/<category>_<NN>/*_rgb.jpg and *_label.mat"
    )


def _read_split_file(path: Path) -> dict[str, int]:
    ids: dict[str, int] = {}
    for n, line in enumerate(path.read_text().splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) != 2 or parts[0] not in ("1", "2"):
            raise ValueError(f"{path}:{n}: expected '<1|2> <tool folder>', got {line!r}")
        ids[parts[1]] = int(parts[0])
    return ids


def deterministic_split(folders: list[str]) -> dict[str, str]:
    """Folder -> "train" | "val" | "test" by the position rule in the module docstring."""
    by_category: dict[str, list[str]] = {}
    for folder in folders:
        by_category.setdefault(tool_category(folder), []).append(folder)
    out: dict[str, str] = {}
    for members in by_category.values():
        for k, folder in enumerate(sorted(members)):
            out[folder] = "test" if k % 4 == 1 else "val" if k % 10 == 3 else "train"
    return out


def _object_prompt(category: str, rng: np.random.Generator) -> str:
    from services.world.prompts import object_prompt_for

    return object_prompt_for(DISPLAY_NAMES.get(category, category), rng)


def _affordance_prompt(category: str, affordance: str, rng: np.random.Generator) -> str:
    from services.world.prompts import affordance_prompt_for

    return affordance_prompt_for(DISPLAY_NAMES.get(category, category), affordance, rng)


@dataclass(frozen=True)
class UMDFrame:
    folder: str
    stem: str  # file name before "_rgb.jpg" / "_label.mat"

    @property
    def category(self) -> str:
        return tool_category(self.folder)


class UMDDataset:
    """UMD frames of one split as :class:`Sample` s (see the module docstring)."""

    name = "umd"

    def __init__(
        self,
        root: str | Path,
        split: str = "train",
        *,
        train: bool,
        seed: int = 0,
        p_negative: float = 0.2,
        protocol: str = "category",
        stride: int = 1,
    ) -> None:
        if split not in UMD_SPLITS:
            raise ValueError(f"UMD split {split!r} is not one of {UMD_SPLITS}")
        if protocol not in UMD_PROTOCOLS:
            raise ValueError(f"UMD protocol {protocol!r} is not one of {tuple(UMD_PROTOCOLS)}")
        if stride < 1:
            raise ValueError(f"UMD stride must be >= 1, got {stride}")
        self.root = _dataset_root(Path(root))
        self.split, self.protocol, self.stride = split, protocol, stride
        self.train, self.seed = train, seed
        self.p_negative = p_negative if train else 0.0
        self.epoch = 0
        folders = sorted(p.name for p in (self.root / "tools").iterdir() if p.is_dir())
        if not folders:
            raise FileNotFoundError(f"{self.root / 'tools'} holds no tool folders")
        self.categories = sorted({tool_category(f) for f in folders})
        self.split_source = self._split_source()
        chosen = self._select(folders)
        self.frames: list[UMDFrame] = []
        for folder in chosen:
            stems = sorted(
                p.name[: -len(_LABEL_SUFFIX)]
                for p in (self.root / "tools" / folder).glob(f"*{_LABEL_SUFFIX}")
            )
            self.frames.extend(UMDFrame(folder, s) for s in stems[::stride])
        if not self.frames:
            raise ValueError(
                f"UMD split {split!r} ({self.split_source}) under {self.root} has no "
                f"*{_LABEL_SUFFIX} frames"
            )
        known = set(UMD_CATEGORIES) | set(self.categories)
        self._negative_pool = {
            c: tuple(sorted(o for o in known if o != c and not _confusable(c, o)))
            for c in self.categories
        }
        self._last: tuple[int, np.ndarray, np.ndarray] | None = None

    def _split_source(self) -> str:
        path = self.root / UMD_PROTOCOLS[self.protocol]
        return path.name if path.is_file() else "deterministic by folder"

    def _select(self, folders: list[str]) -> list[str]:
        if self.split == "all":
            return folders
        path = self.root / UMD_PROTOCOLS[self.protocol]
        if path.is_file():
            if self.split == "val":
                raise ValueError(
                    f"{path.name} defines only train (1) and test (2); use split=train or "
                    "split=test, or remove the file to get the deterministic train/val/test split"
                )
            ids = _read_split_file(path)
            unknown = sorted(set(ids) - set(folders))
            if unknown:
                raise ValueError(f"{path} names tool folders not under tools/: {unknown[:5]}")
            want = 1 if self.split == "train" else 2
            return [f for f in folders if ids.get(f) == want]
        assignment = deterministic_split(folders)
        return [f for f in folders if assignment[f] == self.split]

    @property
    def kinds(self) -> tuple[str, ...]:
        if self.train and self.p_negative > 0:
            return ("object", "affordance", "negative")
        return ("object", "affordance")

    def __len__(self) -> int:
        return len(self.frames) * (1 if self.train else 2)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def paths(self, frame: UMDFrame) -> tuple[Path, Path]:
        folder = self.root / "tools" / frame.folder
        return folder / f"{frame.stem}_rgb.jpg", folder / f"{frame.stem}{_LABEL_SUFFIX}"

    def load_frame(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(RGB image, label map) of frame k; the last frame is kept for the test pair."""
        if self._last is not None and self._last[0] == k:
            return self._last[1], self._last[2]
        rgb_path, label_path = self.paths(self.frames[k])
        image, label = load_image_rgb(rgb_path), load_label(label_path)
        if label.shape != image.shape[:2]:
            raise ValueError(
                f"{label_path.name}: gt_label is {label.shape} but {rgb_path.name} is "
                f"{image.shape[:2]}"
            )
        self._last = (k, image, label)
        return image, label

    def __getitem__(self, index: int) -> Sample:
        i = check_index(index, len(self), "UMD")
        k, which = (i, None) if self.train else divmod(i, 2)
        frame = self.frames[k]
        image, label = self.load_frame(k)
        present = [int(v) for v in np.unique(label) if v != 0]
        source_id = f"umd/{frame.folder}/{frame.stem}"
        category = frame.category
        # Test samples depend on the seed only; training samples also on the epoch.
        rng = access_rng(self.name, self.seed, self.epoch if self.train else 0, k)
        if self.train:
            if rng.random() < self.p_negative:
                other = pick(rng, self._negative_pool[category])
                prompt = _object_prompt(other, rng)
                return Sample(image, np.zeros_like(label, bool), prompt, "negative", source_id)
            kind = "affordance" if present and rng.random() < 0.5 else "object"
        else:
            kind = "object" if which == 0 else "affordance"
        if kind == "object":
            return Sample(image, label > 0, _object_prompt(category, rng), "object", source_id)
        if present:
            value = present[int(rng.integers(len(present)))]
        else:  # an unlabelled frame: any affordance names nothing here
            value = 1 + int(rng.integers(len(UMD_AFFORDANCES)))
        affordance = UMD_AFFORDANCES[value - 1]
        prompt = _affordance_prompt(category, affordance, rng)
        return Sample(image, label == value, prompt, "affordance", source_id)


def _confusable(a: str, b: str) -> bool:
    return any(a in group and b in group for group in CONFUSABLE)
