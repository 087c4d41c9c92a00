"""The procedural workspace dataset: tabletop views rendered by ``services.world``.

View k of ``workspace:seed=S,n=N,split=P`` is a pure function of (S, P, k): a random scene,
camera and image-level randomisation from ``render_sample``. A view is kept only if at least
one object in it can serve as a test referent (enough visible pixels, a visible part with an
affordance, and a description that tells it apart from the other visible objects); otherwise
the next attempt for the same k is rendered, so every index has a usable view.

Training accesses draw a prompt per (prompt seed, epoch, k) with the world's
``sample_training_prompt`` (object-oriented or affordance-enriched, half each, or a negative
with probability ``p_negative``; a fraction ``p_hard`` of those negatives are hard ones that
share a colour or a kind with what is in view, see ``hard_negative_pairs``). Testing follows
the paper: view k yields samples 2k (an object-oriented prompt for one referent, its whole
visible mask) and 2k+1 (an affordance-enriched prompt for a visible part of the same
referent), from ``test_prompt_samples``.

Rendering costs tens of milliseconds per view on one core, so each view is rendered once and
kept: in memory by default, or under ``cache=DIR`` on disk (``images.npy`` and ``labels.npy``
as memory-mapped arrays plus one small JSON per view with its scene, camera and part table).
The cache folder's name hashes the render parameters and the world package's source, so a
changed renderer never serves stale views; a view's JSON is written after its pixels are
flushed, so an interrupted pre-render resumes where it stopped. With ``DataLoader`` workers
and no disk cache, each worker keeps its own in-memory renders: prefer ``cache=DIR`` (or
``prerender()`` before forking) for multi-worker training.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from services.segmenter.data.sample import Sample, access_rng, check_index
from services.world import (
    CameraPose,
    Scene,
    View,
    get_kind,
    mask_for,
    render_sample,
    rich_prompts,
    sample_training_prompt,
    scene_from_json,
    scene_to_json,
    test_prompt_samples,
)

WORKSPACE_SPLITS: dict[str, int] = {"train": 0, "test": 1}
RENDER_FORMAT = 1
MAX_ATTEMPTS = 32
_REFERENCE_SIZE = 224
_REFERENCE_MIN_PIXELS = 30


def min_pixels_for(size: int) -> int:
    """Smallest visible area (pixels) for a referent: 30 px at 224 px, scaled with the area."""
    return max(4, round(_REFERENCE_MIN_PIXELS * (size / _REFERENCE_SIZE) ** 2))


@dataclass(frozen=True)
class RenderedView:
    """A rendered view with its scene and the object ids that can be test referents."""

    view: View
    scene: Scene
    eligible: tuple[int, ...]


def eligible_referents(view: View, scene: Scene, min_pixels: int) -> tuple[int, ...]:
    """Objects the test protocol can refer to unambiguously, with both prompt kinds."""
    visible = view.visible_pixels()
    part_px = view.part_pixels()
    out: list[int] = []
    for obj in scene.objects:
        if visible.get(obj.id, 0) < min_pixels:
            continue
        parts = [p.name for p in get_kind(obj.kind).parts if p.affordance is not None]
        if not any(part_px.get((obj.id, p), 0) > 0 for p in parts):
            continue
        try:
            test_prompt_samples(scene, obj, np.random.default_rng(0), view=view)
        except ValueError:  # no description singles it out among the visible objects
            continue
        out.append(obj.id)
    return tuple(out)


def render_index(
    seed: int, split: str, index: int, size: int, *, effects_strength: float = 1.0
) -> RenderedView:
    """View ``index`` of a workspace dataset (the first attempt that has a test referent)."""
    split_id = WORKSPACE_SPLITS[split]
    min_pixels = min_pixels_for(size)
    for attempt in range(MAX_ATTEMPTS):
        rng = np.random.default_rng([RENDER_FORMAT, seed, split_id, index, attempt])
        view, scene, _ = render_sample(rng, (size, size), effects_strength=effects_strength)
        eligible = eligible_referents(view, scene, min_pixels)
        if eligible:
            return RenderedView(view, scene, eligible)
    raise RuntimeError(
        f"workspace view {index} (seed {seed}, {split}): no attempt of {MAX_ATTEMPTS} showed an "
        f"object of at least {min_pixels} px; use a larger size"
    )


def _meta(rv: RenderedView) -> dict[str, Any]:
    v = rv.view
    return {
        "scene": json.loads(scene_to_json(rv.scene, indent=None)),
        "parts": [[oid, name] for oid, name in v.parts],
        "object_ids": list(v.object_ids),
        "camera": v.camera.to_dict(),
        "metres_per_pixel": v.metres_per_pixel,
        "homography": np.asarray(v.homography).tolist(),
        "eligible": list(rv.eligible),
    }


def _from_meta(image: np.ndarray, labels: np.ndarray, meta: dict[str, Any]) -> RenderedView:
    view = View(
        image=image,
        labels=labels,
        parts=tuple((int(oid), str(name)) for oid, name in meta["parts"]),
        object_ids=tuple(int(o) for o in meta["object_ids"]),
        camera=CameraPose.from_dict(meta["camera"]),
        metres_per_pixel=float(meta["metres_per_pixel"]),
        homography=np.asarray(meta["homography"], dtype=np.float64),
    )
    scene = scene_from_json(meta["scene"])
    return RenderedView(view, scene, tuple(int(o) for o in meta["eligible"]))


def _render_job(args: tuple[int, str, int, int, float]) -> tuple[int, RenderedView]:
    seed, split, index, size, strength = args
    return index, render_index(seed, split, index, size, effects_strength=strength)


#: World modules that write prompts or resolve them, not pixels: left out of the cache key, so
#: a richer grammar keeps the rendered views.
NOT_RENDERING: frozenset[str] = frozenset({"prompts.py", "grammar.py", "referent.py"})


def world_fingerprint() -> str:
    """A hash of the world package's rendering source: part of the cache key, so renders never
    go stale (the prompt modules, :data:`NOT_RENDERING`, do not change a view)."""
    import services.world as world

    h = hashlib.blake2b(digest_size=8)
    for path in sorted(Path(world.__file__).parent.glob("*.py")):
        if path.name in NOT_RENDERING:
            continue
        h.update(path.name.encode())
        h.update(path.read_bytes())
    return h.hexdigest()


class _MemoryStore:
    def __init__(self) -> None:
        self.views: dict[int, RenderedView] = {}

    def get(self, k: int) -> RenderedView | None:
        return self.views.get(k)

    def put(self, k: int, rv: RenderedView) -> None:
        self.views[k] = rv

    def done(self, k: int) -> bool:
        return k in self.views


class _DiskStore:
    """Memory-mapped pixels plus one JSON per view; the JSON's presence marks a view done."""

    def __init__(self, folder: Path, n: int, size: int, params: dict[str, Any]) -> None:
        self.folder, self.n, self.size = folder, n, size
        self.meta_dir = folder / "meta"
        self._arrays: tuple[np.memmap, np.memmap] | None = None
        self._meta: dict[int, dict[str, Any]] = {}
        self.meta_dir.mkdir(parents=True, exist_ok=True)
        with self._locked():
            params_path = folder / "params.json"
            if not params_path.exists():
                params_path.write_text(json.dumps(params, indent=2))
            for name, shape, dtype in self._layout():
                path = folder / name
                if not path.exists():
                    tmp = path.with_suffix(".tmp.npy")
                    np.lib.format.open_memmap(tmp, mode="w+", dtype=dtype, shape=shape).flush()
                    os.replace(tmp, path)

    def _layout(self) -> list[tuple[str, tuple[int, ...], Any]]:
        n, s = self.n, self.size
        return [("images.npy", (n, s, s, 3), np.uint8), ("labels.npy", (n, s, s), np.int16)]

    @contextmanager
    def _locked(self) -> Iterator[None]:
        with (self.folder / ".lock").open("a") as fh:
            fcntl.flock(fh, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(fh, fcntl.LOCK_UN)

    def arrays(self) -> tuple[np.memmap, np.memmap]:
        if self._arrays is None:
            # Read-only when the folder is (a shared, fully rendered cache); writes then fail.
            mode = "r+" if os.access(self.folder / "images.npy", os.W_OK) else "r"
            images = np.load(self.folder / "images.npy", mmap_mode=mode)
            labels = np.load(self.folder / "labels.npy", mmap_mode=mode)
            for arr, (name, shape, dtype) in zip((images, labels), self._layout(), strict=True):
                if arr.shape != shape or arr.dtype != dtype:
                    raise ValueError(
                        f"cache {self.folder / name} holds {arr.dtype} {arr.shape}, expected "
                        f"{np.dtype(dtype)} {shape}: delete the folder to rebuild it"
                    )
            self._arrays = (images, labels)
        return self._arrays

    def _meta_path(self, k: int) -> Path:
        return self.meta_dir / f"{k:08d}.json"

    def done(self, k: int) -> bool:
        return k in self._meta or self._meta_path(k).exists()

    def get(self, k: int) -> RenderedView | None:
        meta = self._meta.get(k)
        if meta is None:
            path = self._meta_path(k)
            if not path.exists():
                return None
            meta = json.loads(path.read_text())
            self._meta[k] = meta
        images, labels = self.arrays()
        return _from_meta(np.array(images[k]), np.array(labels[k]), meta)

    def put(self, k: int, rv: RenderedView) -> None:
        images, labels = self.arrays()
        images[k] = rv.view.image
        labels[k] = rv.view.labels
        images.flush()
        labels.flush()
        meta = _meta(rv)
        path = self._meta_path(k)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(meta))
        os.replace(tmp, path)
        self._meta[k] = meta

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_arrays"] = None  # memory maps are reopened in each process
        return state


class WorkspaceDataset:
    """Rendered workspace views as :class:`Sample` s (see the module docstring)."""

    name = "workspace"

    def __init__(
        self,
        *,
        seed: int,
        n: int,
        size: int = 224,
        split: str = "train",
        p_negative: float = 0.2,
        p_hard: float = 0.0,
        train: bool,
        prompt_seed: int = 0,
        cache: str | Path | None = None,
        progress: bool = True,
        effects_strength: float = 1.0,
        grammar: str = "basic",
        wording: str = "template",
        absent: bool = False,
        fresh: bool = False,
    ) -> None:
        if split not in WORKSPACE_SPLITS:
            raise ValueError(f"workspace split {split!r} is not one of {tuple(WORKSPACE_SPLITS)}")
        if n < 1 or size < 16:
            raise ValueError(f"workspace needs n >= 1 and size >= 16, got n={n}, size={size}")
        if not 0.0 <= p_negative <= 1.0:
            raise ValueError(f"p_negative must be in [0, 1], got {p_negative}")
        if not 0.0 <= p_hard <= 1.0:
            raise ValueError(f"p_hard must be in [0, 1], got {p_hard}")
        if p_hard > 0 and grammar != "basic":
            raise ValueError("p_hard (hard negatives) applies to grammar=basic only")
        if grammar not in rich_prompts.GRAMMARS:
            raise ValueError(f"grammar must be one of {rich_prompts.GRAMMARS}, got {grammar!r}")
        if wording not in ("template", "heldout"):
            raise ValueError(f"wording must be 'template' or 'heldout', got {wording!r}")
        if fresh and not train:
            raise ValueError("fresh=1 (a new view every access) is for training splits only")
        if (absent or wording != "template") and train:
            raise ValueError(
                "wording= and absent= shape the test protocol: use them with train=False"
            )
        self.grammar, self.wording, self.absent, self.fresh = grammar, wording, absent, fresh
        #: Test samples per view: object, affordance, and with ``absent`` an absent-object one.
        self.per_view = 3 if absent else 2
        self.seed, self.n, self.size, self.split = seed, n, size, split
        self.train, self.prompt_seed = train, prompt_seed
        self.p_negative = p_negative if train else 0.0
        self.p_hard = p_hard if train else 0.0
        self.effects_strength = effects_strength
        self.progress = progress
        self.min_pixels = min_pixels_for(size)
        self.epoch = 0
        self._rng_name = f"{self.name}/{split}/{seed}"
        self.store: _MemoryStore | _DiskStore
        if cache is None:
            self.store = _MemoryStore()
            self.cache_dir: Path | None = None
        else:
            params = {
                "format": RENDER_FORMAT,
                "seed": seed,
                "n": n,
                "size": size,
                "split": split,
                "effects_strength": effects_strength,
                "world": world_fingerprint(),
            }
            key = hashlib.blake2b(json.dumps(params, sort_keys=True).encode(), digest_size=6)
            self.cache_dir = Path(cache).expanduser() / f"workspace-{split}-{key.hexdigest()}"
            self.store = _DiskStore(self.cache_dir, n, size, params)

    @property
    def kinds(self) -> tuple[str, ...]:
        if (self.train and self.p_negative > 0) or self.absent:
            return ("object", "affordance", "negative")
        return ("object", "affordance")

    def __len__(self) -> int:
        return self.n if self.train else self.per_view * self.n

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def rendered(self, k: int) -> RenderedView:
        """View k, rendered on first use and kept in the store."""
        k = check_index(k, self.n, "workspace view")
        rv = self.store.get(k)
        if rv is None:
            rv = render_index(
                self.seed, self.split, k, self.size, effects_strength=self.effects_strength
            )
            self.store.put(k, rv)
        return rv

    def prerender(self, processes: int = 1, progress: bool | None = None) -> int:
        """Render every view not yet stored (with a progress bar); returns how many it rendered.

        ``processes > 1`` renders in worker processes; the results are stored by this one.
        """
        todo = [k for k in range(self.n) if not self.store.done(k)]
        show = self.progress if progress is None else progress
        bar = tqdm(
            total=len(todo),
            desc=f"rendering workspace {self.split} views",
            unit="view",
            disable=not show or not todo,
        )
        jobs = [(self.seed, self.split, k, self.size, self.effects_strength) for k in todo]
        with bar:
            if processes > 1 and len(todo) > 1:
                with ProcessPoolExecutor(max_workers=processes) as pool:
                    for k, rv in pool.map(_render_job, jobs, chunksize=8):
                        self.store.put(k, rv)
                        bar.update()
            else:
                for job in jobs:
                    k, rv = _render_job(job)
                    self.store.put(k, rv)
                    bar.update()
        return len(todo)

    def _test_referent(self, k: int, rv: RenderedView) -> tuple[np.random.Generator, int]:
        """View k's test-protocol generator (advanced past the pick) and its picked referent."""
        rng = access_rng(self._rng_name, self.prompt_seed, 0, k)
        return rng, rv.eligible[int(rng.integers(len(rv.eligible)))]

    def _test_view(self, index: int, what: str) -> tuple[RenderedView, int]:
        """Test sample ``index``'s view and referent object id (test splits only: training
        prompts may be negatives that refer to nothing)."""
        if self.train:
            raise ValueError(f"{what} is defined for test splits only (train=False)")
        i = check_index(index, len(self), "workspace")
        if i % self.per_view == 2:
            raise ValueError(f"{what}: sample {index} is an absent-object prompt (no referent)")
        rv = self.rendered(i // self.per_view)
        return rv, self._test_referent(i // self.per_view, rv)[1]

    def referent_kind(self, index: int) -> str:
        """The object kind ("marker", "mug", ...) test sample ``index`` refers to.

        Lets the evaluator score each kind of object on its own, so a weak class (thin markers,
        say) shows instead of hiding in the mean.
        """
        rv, referent = self._test_view(index, "referent_kind")
        return rv.scene.object(referent).kind

    def referent_regions(self, index: int) -> tuple[np.ndarray, list[np.ndarray]]:
        """The visible mask of the object test sample ``index`` refers to (the whole object, also
        for a part prompt) and those of the view's other objects.

        Lets the evaluator tell a prediction on the wrong object (grounding) from one on the
        right object with the wrong shape.
        """
        rv, referent = self._test_view(index, "referent_regions")
        masks = rv.view.object_masks
        h, w = rv.view.labels.shape
        others = [m for oid, m in masks.items() if oid != referent]
        return masks.get(referent, np.zeros((h, w), bool)), others

    def prompt_group(self, index: int, count: int) -> list[Sample]:
        """``count`` training samples of view ``index`` (this epoch's): the first is
        ``self[index]``, the others further prompts drawn independently for the same view, so
        one image forward can supervise several referents (dense supervision)."""
        if not self.train:
            raise ValueError("prompt_group is for training splits (the test protocol is fixed)")
        k = check_index(index, len(self), "workspace")
        rv = self._train_view(k)  # rendered once for all of them (fresh=1)
        source_id = self._train_source(k)
        out = []
        for j in range(count):
            name = self._rng_name if j == 0 else f"{self._rng_name}/{j}"
            rng = access_rng(name, self.prompt_seed, self.epoch, k)
            out.append(self._train_sample(rv, rng, source_id))
        return out

    def _train_source(self, k: int) -> str:
        view_k = self.epoch * self.n + k if self.fresh else k
        return f"workspace/{self.split}/{self.seed}/{view_k}"

    def _train_view(self, k: int) -> RenderedView:
        if self.fresh:
            # Data without end: access (epoch, k) renders view epoch * n + k, never seen before.
            view_k = self.epoch * self.n + k
            return render_index(
                self.seed, self.split, view_k, self.size, effects_strength=self.effects_strength
            )
        return self.rendered(k)

    def _train_sample(self, rv: RenderedView, rng: np.random.Generator, source_id: str) -> Sample:
        sampler = (
            rich_prompts.sample_rich_training_prompt
            if self.grammar == "rich"
            else sample_training_prompt
        )
        extra = {"p_hard": self.p_hard} if self.p_hard > 0 else {}
        ps = sampler(
            rv.scene, rng, self.p_negative, view=rv.view, min_pixels=self.min_pixels, **extra
        )
        return Sample(rv.view.image, mask_for(rv.view, ps.referent), ps.prompt, ps.kind, source_id)

    def __getitem__(self, index: int) -> Sample:
        i = check_index(index, len(self), "workspace")
        k, which = (i, 0) if self.train else divmod(i, self.per_view)
        if self.train:
            rng = access_rng(self._rng_name, self.prompt_seed, self.epoch, k)
            return self._train_sample(self._train_view(k), rng, self._train_source(k))
        rv = self.rendered(k)
        image = rv.view.image
        source_id = f"workspace/{self.split}/{self.seed}/{k}"
        if which == 2:
            rng = access_rng(self._rng_name + "/absent", self.prompt_seed, 0, k)
            prompt = rich_prompts.absent_test_prompt(rv.scene, rng)
            h, w = rv.view.labels.shape
            return Sample(image, np.zeros((h, w), bool), prompt, "negative", f"{source_id}/absent")
        rng, referent = self._test_referent(k, rv)
        if self.wording == "heldout":
            pair = rich_prompts.heldout_test_prompt_samples(rv.scene, referent, rng, view=rv.view)
        else:
            pair = test_prompt_samples(rv.scene, referent, rng, view=rv.view)
        ps = pair[which]
        return Sample(
            image, mask_for(rv.view, ps.referent), ps.prompt, ps.kind, f"{source_id}/{referent}"
        )
