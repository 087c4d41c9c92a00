"""Dataset loaders on small fixtures written in exactly the released formats.

PhraseCut: refer_<split>.json + image_data_split.json + images/<id>.jpg.
UMD: tools/<category>_<NN>/<stem>_rgb.jpg, _depth.png and _label.mat (``gt_label``).
Workspace: the procedural renderer at a tiny size, with its render cache.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import scipy.io
import torch

from services.segmenter.data.phrasecut import PhraseCutDataset, polygons_to_mask
from services.segmenter.data.sample import KINDS, Sample, access_rng
from services.segmenter.data.spec import open_dataset
from services.segmenter.data.templates import (
    caption_wrap,
    has_left_right,
    swap_left_right,
)
from services.segmenter.data.torch_dataset import (
    Augment,
    SegmentationDataset,
    collate,
    resize_mask,
)

# --------------------------------------------------------------------------------- PhraseCut


def _rect(x0: int, y0: int, x1: int, y1: int) -> list[list[float]]:
    return [[x0, y0], [x1, y0], [x1, y1], [x0, y1]]


def _rect_mask(h: int, w: int, *rects: tuple[int, int, int, int]) -> np.ndarray:
    """Pixel-inclusive rectangles (fillPoly includes the boundary)."""
    m = np.zeros((h, w), bool)
    for x0, y0, x1, y1 in rects:
        m[y0 : y1 + 1, x0 : x1 + 1] = True
    return m


PC_IMAGES = {101: (40, 60), 102: (32, 48), 103: (36, 36)}  # id -> (height, width)


@pytest.fixture
def phrasecut_root(tmp_path: Path) -> Path:
    root = tmp_path / "VGPhraseCut_v0"
    (root / "images").mkdir(parents=True)
    rng = np.random.default_rng(0)
    for image_id, (h, w) in PC_IMAGES.items():
        img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        assert cv2.imwrite(str(root / "images" / f"{image_id}.jpg"), img)
    info = [
        {"image_id": 101, "width": 60, "height": 40, "split": "train"},
        {"image_id": 102, "width": 48, "height": 32, "split": "train"},
        {"image_id": 103, "width": 36, "height": 36, "split": "val"},
    ]
    (root / "image_data_split.json").write_text(json.dumps(info))
    train = [
        {  # two overlapping instances: the mask is their union
            "task_id": "101__1",
            "image_id": 101,
            "phrase": "black dog on left",
            "phrase_structure": {"name": "dog"},
            "instance_boxes": [[2, 3, 9, 6], [6, 5, 9, 8]],
            "Polygons": [[_rect(2, 3, 11, 9)], [_rect(6, 5, 15, 13)]],
            "ann_ids": [1, 2],
        },
        {  # one instance made of two disjoint polygons
            "task_id": "101__2",
            "image_id": 101,
            "phrase": "white clouds",
            "instance_boxes": [[30, 2, 20, 20]],
            "Polygons": [[_rect(30, 2, 40, 10), _rect(45, 20, 55, 30)]],
        },
        {
            "task_id": "102__1",
            "image_id": 102,
            "phrase": "apple on table",
            "instance_boxes": [[0, 0, 10, 10]],
            "Polygons": [[[[0, 0], [20, 0], [0, 20]]]],
        },
    ]
    (root / "refer_train.json").write_text(json.dumps(train))
    val = [
        {
            "task_id": "103__1",
            "image_id": 103,
            "phrase": "red car",
            "instance_boxes": [[5, 5, 10, 10]],
            "Polygons": [[_rect(5, 5, 15, 15)]],
        }
    ]
    (root / "refer_val.json").write_text(json.dumps(val))
    return root


def test_polygon_union_matches_pixel_rectangles() -> None:
    polys = [[np.array(_rect(2, 3, 11, 9))], [np.array(_rect(6, 5, 15, 13))]]
    mask = polygons_to_mask(polys, 20, 20)
    expected = _rect_mask(20, 20, (2, 3, 11, 9), (6, 5, 15, 13))
    assert mask.dtype == np.bool_
    np.testing.assert_array_equal(mask, expected)
    # The union, not the sum: the overlap is counted once.
    assert mask.sum() == 10 * 7 + 10 * 9 - 6 * 5


def test_polygon_degenerate_rings_are_skipped() -> None:
    polys = [[np.array([[1.0, 1.0], [5.0, 5.0]]), np.array(_rect(0, 0, 2, 2))]]
    assert polygons_to_mask(polys, 10, 10).sum() == 9


def test_phrasecut_test_mode_masks_and_prompts(phrasecut_root: Path) -> None:
    ds = open_dataset(f"phrasecut:{phrasecut_root}", train=False)
    assert len(ds) == 3
    s0, s1, s2 = ds[0], ds[1], ds[2]
    for s in (s0, s1, s2):
        assert isinstance(s, Sample)
        assert s.kind == "object"
        assert s.image.dtype == np.uint8 and s.image.shape[2] == 3
    assert s0.image.shape == (40, 60, 3)
    assert s0.prompt == "black dog on left"
    assert s0.source_id == "phrasecut/101__1"
    np.testing.assert_array_equal(s0.mask, _rect_mask(40, 60, (2, 3, 11, 9), (6, 5, 15, 13)))
    np.testing.assert_array_equal(s1.mask, _rect_mask(40, 60, (30, 2, 40, 10), (45, 20, 55, 30)))
    assert s2.image.shape == (32, 48, 3)
    assert 190 < s2.mask.sum() < 240  # right triangle with legs of 21 px: ~231 incl. boundary
    assert s2.mask[1, 1] and not s2.mask[19, 19]


def test_phrasecut_splits_read_their_own_file(phrasecut_root: Path) -> None:
    val = open_dataset(f"phrasecut:{phrasecut_root},split=val", train=False)
    assert len(val) == 1 and val[0].prompt == "red car"
    assert val[0].mask.sum() == 11 * 11
    with pytest.raises(FileNotFoundError, match="refer_test.json"):
        open_dataset(f"phrasecut:{phrasecut_root},split=test", train=False)


def test_phrasecut_train_negatives_and_templates(phrasecut_root: Path) -> None:
    ds = PhraseCutDataset(phrasecut_root, "train", train=True, seed=3, p_negative=0.5)
    phrases = {t.phrase for t in ds.tasks}
    kinds: set[str] = set()
    wrapped = 0
    for epoch in range(12):
        ds.set_epoch(epoch)
        for i in range(len(ds)):
            s = ds[i]
            kinds.add(s.kind)
            own = ds.tasks[i].phrase
            if s.kind == "negative":
                assert not s.mask.any()
                # another image's phrase, never this task's own
                assert own not in s.prompt
                assert any(p in s.prompt for p in phrases - {own})
                if i < 2:  # tasks 0 and 1 share image 101: the foreign phrase is 102's
                    assert "apple on table" in s.prompt
            else:
                assert own in s.prompt
                np.testing.assert_array_equal(s.mask, ds.mask_of(ds.tasks[i]))
            wrapped += s.prompt not in phrases
    assert kinds == {"object", "negative"}
    assert wrapped > 0  # caption templates were mixed in


def test_phrasecut_errors_name_the_problem(phrasecut_root: Path, tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="VGPhraseCut_v0"):
        open_dataset(f"phrasecut:{tmp_path / 'nowhere'}", train=False)
    bad = json.loads((phrasecut_root / "refer_train.json").read_text())
    del bad[1]["Polygons"]
    (phrasecut_root / "refer_train.json").write_text(json.dumps(bad))
    with pytest.raises(ValueError, match="Polygons"):
        open_dataset(f"phrasecut:{phrasecut_root}", train=False)


def test_phrasecut_image_size_mismatch_is_reported(phrasecut_root: Path) -> None:
    cv2.imwrite(str(phrasecut_root / "images" / "103.jpg"), np.zeros((10, 10, 3), np.uint8))
    ds = open_dataset(f"phrasecut:{phrasecut_root},split=val", train=False)
    with pytest.raises(ValueError, match="image_data_split.json says 36x36"):
        ds[0]


def test_evaluate_per_object_and_grounding_need_a_workspace(
    phrasecut_root: Path, tmp_path: Path, capsys
) -> None:
    """PhraseCut knows neither a referent's kind nor the other objects' masks: a clear error."""
    from services.cli import main
    from services.segmenter import build_model
    from services.segmenter.checkpoint import save_checkpoint

    ckpt = save_checkpoint(
        build_model("clipunetr", "tabletop-micro", input_size=32), tmp_path / "ckpt"
    )
    base = ["evaluate", "--checkpoint", str(ckpt), "--data", f"phrasecut:{phrasecut_root}"]
    for flag in ("--per-object", "--grounding"):
        assert main([*base, flag]) != 0
        assert f"{flag} needs a dataset" in capsys.readouterr().err


# --------------------------------------------------------------------------------------- UMD

UMD_TOOLS = (
    "knife_01",
    "knife_02",
    "mug_01",
    "mug_02",
    "mug_03",
    "mug_04",
    "hammer_01",
    "turner_01",
)
UMD_H, UMD_W = 24, 32


def _umd_label(folder: str, frame: int) -> np.ndarray:
    """A handle (grasp) on the left and a category-specific part on the right."""
    label = np.zeros((UMD_H, UMD_W), np.uint8)
    label[8:14, 2:12] = 1  # grasp
    part = {"knife": 2, "mug": 4, "hammer": 5, "turner": 6}[folder.rsplit("_", 1)[0]]
    label[6 : 16 + frame, 12:28] = part
    if folder == "mug_01":
        label[18:22, 2:6] = 7  # wrap-grasp
    return label


@pytest.fixture
def umd_root(tmp_path: Path) -> Path:
    root = tmp_path / "part-affordance-dataset"
    rng = np.random.default_rng(1)
    for folder in UMD_TOOLS:
        d = root / "tools" / folder
        d.mkdir(parents=True)
        for frame in (1, 2, 3):
            stem = f"{folder}_{frame:08d}"
            img = rng.integers(0, 256, (UMD_H, UMD_W, 3), dtype=np.uint8)
            assert cv2.imwrite(str(d / f"{stem}_rgb.jpg"), img)
            assert cv2.imwrite(str(d / f"{stem}_depth.png"), np.zeros((UMD_H, UMD_W), np.uint16))
            scipy.io.savemat(str(d / f"{stem}_label.mat"), {"gt_label": _umd_label(folder, frame)})
            # The release also ships per-affordance ranks; the loader reads *_label.mat only.
            ranks = np.zeros((UMD_H, UMD_W, 7), np.uint8)
            scipy.io.savemat(str(d / f"{stem}_label_rank.mat"), {"gt_label": ranks})
    return root


def _label_of(source_id: str) -> np.ndarray:
    _, folder, stem = source_id.split("/")
    return _umd_label(folder, int(stem.rsplit("_", 1)[1]))


def test_umd_test_protocol_gives_one_prompt_of_each_kind(umd_root: Path) -> None:
    ds = open_dataset(f"umd:{umd_root},split=all", train=False, seed=0)
    assert len(ds) == 2 * 3 * len(UMD_TOOLS)
    for k in range(len(ds) // 2):
        obj, aff = ds[2 * k], ds[2 * k + 1]
        assert (obj.kind, aff.kind) == ("object", "affordance")
        assert obj.source_id == aff.source_id
        np.testing.assert_array_equal(obj.image, aff.image)
        label = _label_of(obj.source_id)
        category = obj.source_id.split("/")[1].rsplit("_", 1)[0]
        noun = {"turner": "spatula"}.get(category, category)
        assert noun in obj.prompt
        np.testing.assert_array_equal(obj.mask, label > 0)
        # The affordance mask is exactly one present label's pixels.
        values = [v for v in np.unique(label) if v and np.array_equal(aff.mask, label == v)]
        assert len(values) == 1
        assert aff.prompt != obj.prompt


def test_umd_test_samples_are_deterministic_for_a_seed(umd_root: Path) -> None:
    a = open_dataset(f"umd:{umd_root},split=all", train=False, seed=4)
    b = open_dataset(f"umd:{umd_root},split=all", train=False, seed=4)
    a.set_epoch(7)  # the test protocol does not depend on the epoch
    for i in range(0, len(a), 3):
        sa, sb = a[i], b[i]
        assert (sa.prompt, sa.kind, sa.source_id) == (sb.prompt, sb.kind, sb.source_id)
        np.testing.assert_array_equal(sa.mask, sb.mask)


def test_umd_reads_parent_folder_and_image_matches_jpg(umd_root: Path) -> None:
    ds = open_dataset(f"umd:{umd_root.parent},split=all", train=False)
    s = ds[0]
    assert s.source_id == "umd/hammer_01/hammer_01_00000001"
    bgr = cv2.imread(str(umd_root / "tools" / "hammer_01" / "hammer_01_00000001_rgb.jpg"))
    np.testing.assert_array_equal(s.image, bgr[:, :, ::-1])
    assert s.image.shape == (UMD_H, UMD_W, 3)


def test_umd_training_draws_kinds_and_negatives(umd_root: Path) -> None:
    ds = open_dataset(f"umd:{umd_root},split=all,p_negative=0.3", train=True, seed=2)
    assert len(ds) == 3 * len(UMD_TOOLS)
    counts = dict.fromkeys(KINDS, 0)
    for epoch in range(6):
        ds.set_epoch(epoch)
        for i in range(len(ds)):
            s = ds[i]
            counts[s.kind] += 1
            label = _label_of(s.source_id)
            category = s.source_id.split("/")[1].rsplit("_", 1)[0]
            if s.kind == "negative":
                assert not s.mask.any()
                noun = {"turner": "spatula"}.get(category, category)
                assert noun not in s.prompt
                if category == "mug":
                    assert "cup" not in s.prompt  # confusable categories are no negatives
            elif s.kind == "object":
                np.testing.assert_array_equal(s.mask, label > 0)
            else:
                assert any(np.array_equal(s.mask, label == v) for v in np.unique(label) if v)
    total = sum(counts.values())
    assert all(counts[k] > 0 for k in KINDS)
    assert 0.15 < counts["negative"] / total < 0.45
    ds.set_epoch(0)
    first = [ds[i].prompt for i in range(len(ds))]
    ds.set_epoch(0)
    assert first == [ds[i].prompt for i in range(len(ds))]
    ds.set_epoch(1)
    assert first != [ds[i].prompt for i in range(len(ds))]


def test_umd_deterministic_split_by_instance_folder(umd_root: Path) -> None:
    def folders(split: str) -> set[str]:
        ds = open_dataset(f"umd:{umd_root},split={split}", train=True)
        return {f.folder for f in ds.frames}

    train, val, test = folders("train"), folders("val"), folders("test")
    # sorted per category: k % 4 == 1 -> test, k % 10 == 3 -> val
    assert test == {"knife_02", "mug_02"}
    assert val == {"mug_04"}
    assert train == {"knife_01", "mug_01", "mug_03", "hammer_01", "turner_01"}
    assert train | val | test == set(UMD_TOOLS) and not (train & test or train & val)


def test_umd_split_file_and_stride(umd_root: Path) -> None:
    (umd_root / "category_split.txt").write_text("1 knife_01\n2 knife_02\n1 mug_01\n\n2 mug_03\n")
    train = open_dataset(f"umd:{umd_root},split=train", train=True)
    assert {f.folder for f in train.frames} == {"knife_01", "mug_01"}
    test = open_dataset(f"umd:{umd_root},split=test", train=False)
    assert {f.folder for f in test.frames} == {"knife_02", "mug_03"}
    with pytest.raises(ValueError, match="only train"):
        open_dataset(f"umd:{umd_root},split=val", train=True)
    strided = open_dataset(f"umd:{umd_root},split=train,stride=2", train=True)
    assert [f.stem for f in strided.frames] == [
        "knife_01_00000001",
        "knife_01_00000003",
        "mug_01_00000001",
        "mug_01_00000003",
    ]
    (umd_root / "novel_split.txt").write_text("1 knife_01\n2 nonsense\n")
    with pytest.raises(ValueError, match="nonsense"):
        open_dataset(f"umd:{umd_root},split=train,protocol=novel", train=True)
    (umd_root / "novel_split.txt").write_text("train knife_01\n")
    with pytest.raises(ValueError, match="<1|2>"):
        open_dataset(f"umd:{umd_root},split=train,protocol=novel", train=True)


def test_umd_label_errors_are_clear(umd_root: Path) -> None:
    path = umd_root / "tools" / "knife_01" / "knife_01_00000001_label.mat"
    scipy.io.savemat(str(path), {"labels": np.zeros((UMD_H, UMD_W), np.uint8)})
    ds = open_dataset(f"umd:{umd_root},split=all", train=False)
    idx = next(i for i in range(len(ds)) if "knife_01_00000001" in ds.frames[i // 2].stem)
    with pytest.raises(ValueError, match="no 'gt_label' variable"):
        ds[idx]
    scipy.io.savemat(str(path), {"gt_label": np.full((UMD_H, UMD_W), 9, np.uint8)})
    ds = open_dataset(f"umd:{umd_root},split=all", train=False)
    with pytest.raises(ValueError, match="0..7"):
        ds[idx]
    scipy.io.savemat(str(path), {"gt_label": np.zeros((5, 5), np.uint8)})
    ds = open_dataset(f"umd:{umd_root},split=all", train=False)
    with pytest.raises(ValueError, match="gt_label is"):
        ds[idx]


# ---------------------------------------------------------------------------------- templates


def test_templates() -> None:
    rng = np.random.default_rng(0)
    texts = {caption_wrap("apple", rng) for _ in range(80)}
    assert len(texts) > 3 and all("apple" in t for t in texts)
    assert "an image of an apple." in texts or "a photo of an apple." in texts
    assert not any("a apple" in t for t in texts)
    assert any(
        t.startswith("a photo of a dog") for t in {caption_wrap("dog", rng) for _ in range(80)}
    )
    assert has_left_right("the cup on the Left") and not has_left_right("a bright upright lamp")
    assert swap_left_right("Left mug, right knife, leftmost") == "Right mug, left knife, rightmost"
    assert swap_left_right("a bright upright lamp") == "a bright upright lamp"


def test_access_rng_is_a_pure_function() -> None:
    a = access_rng("x", 1, 2, 3).random(4)
    np.testing.assert_array_equal(a, access_rng("x", 1, 2, 3).random(4))
    assert not np.array_equal(a, access_rng("x", 1, 3, 3).random(4))
    assert not np.array_equal(a, access_rng("y", 1, 2, 3).random(4))
    with pytest.raises(ValueError, match="epoch"):
        access_rng("x", 0, -1, 0)


def test_sample_validates_its_fields() -> None:
    img = np.zeros((4, 5, 3), np.uint8)
    Sample(img, np.zeros((4, 5), bool), "p", "object", "s")
    with pytest.raises(ValueError, match="mask shape"):
        Sample(img, np.zeros((5, 4), bool), "p", "object", "s")
    with pytest.raises(ValueError, match="bool"):
        Sample(img, np.zeros((4, 5), np.uint8), "p", "object", "s")
    with pytest.raises(ValueError, match="uint8"):
        Sample(img.astype(np.float32), np.zeros((4, 5), bool), "p", "object", "s")
    with pytest.raises(ValueError, match="kind"):
        Sample(img, np.zeros((4, 5), bool), "p", "thing", "s")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="negative"):
        Sample(img, np.ones((4, 5), bool), "p", "negative", "s")
    assert KINDS == ("object", "affordance", "negative")


# ------------------------------------------------------------------------ torch wrapper

MEAN = (0.48145466, 0.4578275, 0.40821073)
STD = (0.26862954, 0.26130258, 0.27577711)


def _char_tokenizer(prompts: list[str]) -> np.ndarray:
    """A stand-in for a model's tokenizer: (n, 32) character codes, zero padded."""
    out = np.zeros((len(prompts), 32), np.int32)
    for row, p in enumerate(prompts):
        codes = [ord(c) for c in p[:32]]
        out[row, : len(codes)] = codes
    return out


def _decode(tokens: object) -> str:
    return "".join(chr(int(c)) for c in np.asarray(tokens) if c)


def _half_samples() -> list[Sample]:
    """A 40x60 image whose left half is the referent (red) and the right half blue."""
    img = np.zeros((40, 60, 3), np.uint8)
    img[:, :30] = (255, 0, 0)
    img[:, 30:] = (0, 0, 255)
    mask = np.zeros((40, 60), bool)
    mask[:, :30] = True
    return [
        Sample(img, mask, "the red thing on the left", "object", "a"),
        Sample(img, mask, "the red thing", "affordance", "b"),
        Sample(img, np.zeros_like(mask), "a whale", "negative", "c"),
    ]


def test_torch_wrapper_shapes_dtypes_and_normalisation() -> None:

    ds = SegmentationDataset(
        _half_samples(), size=32, mean=MEAN, std=STD, tokenizer=_char_tokenizer
    )
    batch = collate([ds[i] for i in range(len(ds))])
    images, tokens, masks, kinds, per_view = batch
    assert per_view == 1  # one prompt per image
    assert images.shape == (3, 3, 32, 32) and images.dtype == torch.float32
    assert tokens.shape == (3, 32) and tokens.dtype == torch.int64
    assert masks.shape == (3, 1, 32, 32) and masks.dtype == torch.float32
    assert kinds == ["object", "affordance", "negative"]
    assert _decode(tokens[0]) == "the red thing on the left"
    # CLIP normalisation: a pure red pixel becomes ((1, 0, 0) - mean) / std.
    red = (torch.tensor([1.0, 0.0, 0.0]) - torch.tensor(MEAN)) / torch.tensor(STD)
    blue = (torch.tensor([0.0, 0.0, 1.0]) - torch.tensor(MEAN)) / torch.tensor(STD)
    torch.testing.assert_close(images[0, :, 5, 3], red)
    torch.testing.assert_close(images[0, :, 5, 30], blue)
    # Masks stay binary and keep the left half.
    assert set(masks.unique().tolist()) <= {0.0, 1.0}
    assert masks[0, 0, :, :16].all() and not masks[0, 0, :, 16:].any()
    assert masks[2].sum() == 0


def test_torch_wrapper_resizes_non_square_and_growing() -> None:

    ds = SegmentationDataset(
        _half_samples(), size=(48, 80), mean=MEAN, std=STD, tokenizer=_char_tokenizer
    )
    item = ds[0]
    assert item.image.shape == (3, 48, 80) and item.mask.shape == (1, 48, 80)
    assert item.mask[0, :, :40].all() and not item.mask[0, :, 40:].any()
    thin = np.zeros((40, 40), bool)
    thin[:, 10] = True  # a one-pixel line averages to 1/4 when shrunk 4x: dropped at > 0.5
    assert resize_mask(thin, (10, 10)).sum() == 0
    block = np.zeros((40, 40), bool)
    block[:20, :20] = True
    torch.testing.assert_close(resize_mask(block, (10, 10)).sum(), torch.tensor(25.0))


def test_torch_wrapper_flip_swaps_left_right_or_skips() -> None:

    no_jitter = {"brightness": 0.0, "contrast": 0.0, "saturation": 0.0}
    flip = SegmentationDataset(
        _half_samples(),
        size=32,
        mean=MEAN,
        std=STD,
        tokenizer=_char_tokenizer,
        augment=Augment(hflip=1.0, **no_jitter),
    )
    item = flip[0]
    assert item.mask[0, :, 16:].all() and not item.mask[0, :, :16].any()
    assert _decode(item.tokens) == "the red thing on the right"
    assert item.image[0, 5, 30] > item.image[0, 5, 3]  # red moved to the right
    assert _decode(flip[1].tokens) == "the red thing"
    skip = SegmentationDataset(
        _half_samples(),
        size=32,
        mean=MEAN,
        std=STD,
        tokenizer=_char_tokenizer,
        augment=Augment(hflip=1.0, flip_lr_prompts="skip", **no_jitter),
    )
    kept = skip[0]
    assert kept.mask[0, :, :16].all() and _decode(kept.tokens) == "the red thing on the left"
    assert skip[1].mask[0, :, 16:].all()  # no left/right word: flipped as usual


def test_torch_wrapper_jitter_is_small_and_seeded() -> None:

    samples = _half_samples()
    plain = SegmentationDataset(samples, size=32, mean=MEAN, std=STD, tokenizer=_char_tokenizer)

    def aug(seed: int) -> SegmentationDataset:
        return SegmentationDataset(
            samples,
            size=32,
            mean=MEAN,
            std=STD,
            tokenizer=_char_tokenizer,
            augment=Augment(hflip=0.0),
            seed=seed,
        )

    a, b = aug(5), aug(5)
    torch.testing.assert_close(a[1].image, b[1].image)
    a.set_epoch(1)
    assert not torch.equal(a[1].image, b[1].image)
    std = torch.tensor(STD).view(3, 1, 1)
    diff = ((a[1].image - plain[1].image) * std).abs().max()  # back in [0, 1] units
    assert 0 < diff < 0.35
    torch.testing.assert_close(a[1].mask, plain[1].mask)


def test_torch_wrapper_in_a_dataloader_and_bad_tokenizer() -> None:

    ds = SegmentationDataset(
        _half_samples(), size=16, mean=MEAN, std=STD, tokenizer=_char_tokenizer
    )
    loader = torch.utils.data.DataLoader(ds, batch_size=2, collate_fn=collate)
    shapes = [tuple(b.images.shape) for b in loader]
    assert shapes == [(2, 3, 16, 16), (1, 3, 16, 16)]
    bad = SegmentationDataset(
        _half_samples(), size=16, mean=MEAN, std=STD, tokenizer=lambda ps: np.zeros(5)
    )
    with pytest.raises(ValueError, match=r"\(n, L\)"):
        bad[0]
    with pytest.raises(ValueError, match="std must be positive"):
        SegmentationDataset(_half_samples(), size=16, mean=MEAN, std=(1, 0, 1), tokenizer=len)


# ---------------------------------------------------------------------------------- workspace

WS = "workspace:seed=5,n=4,size=64"


def test_workspace_test_protocol_pairs_one_referent(tmp_path: Path) -> None:
    ds = open_dataset(WS + ",split=test", train=False, seed=1)
    assert len(ds) == 8
    for k in range(4):
        obj, aff = ds[2 * k], ds[2 * k + 1]
        assert (obj.kind, aff.kind) == ("object", "affordance")
        assert obj.source_id == aff.source_id and obj.source_id.startswith(f"workspace/test/5/{k}/")
        assert obj.image.shape == (64, 64, 3) and obj.image.dtype == np.uint8
        np.testing.assert_array_equal(obj.image, aff.image)
        assert obj.mask.sum() >= ds.min_pixels
        # The affordance prompt names a visible part of the same referent.
        assert aff.mask.any() and not (aff.mask & ~obj.mask).any()
        assert obj.prompt != aff.prompt


def test_workspace_is_deterministic_per_seed_and_split() -> None:
    a = open_dataset(WS, train=False, seed=0)
    b = open_dataset(WS, train=False, seed=0)
    other = open_dataset("workspace:seed=6,n=4,size=64", train=False, seed=0)
    test_split = open_dataset(WS + ",split=test", train=False, seed=0)
    for i in (0, 3, 6):
        sa, sb = a[i], b[i]
        np.testing.assert_array_equal(sa.image, sb.image)
        np.testing.assert_array_equal(sa.mask, sb.mask)
        assert sa.prompt == sb.prompt
    assert not np.array_equal(a[0].image, other[0].image)
    assert not np.array_equal(a[0].image, test_split[0].image)


def test_workspace_training_prompts_per_epoch() -> None:
    ds = open_dataset(WS + ",p_negative=0.3", train=True, seed=2)
    assert len(ds) == 4
    seen: dict[str, int] = dict.fromkeys(KINDS, 0)
    prompts: list[list[str]] = []
    for epoch in range(8):
        ds.set_epoch(epoch)
        row = []
        for i in range(len(ds)):
            s = ds[i]
            seen[s.kind] += 1
            row.append(s.prompt)
            if s.kind == "negative":
                assert not s.mask.any()
            else:
                assert s.mask.any()
        prompts.append(row)
    assert all(seen[k] > 0 for k in KINDS)
    ds.set_epoch(0)
    assert [ds[i].prompt for i in range(4)] == prompts[0]
    assert len({tuple(r) for r in prompts}) > 1  # epochs draw different prompts


def test_workspace_disk_cache_is_reused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import services.segmenter.data.workspace as ws

    memory = open_dataset(WS, train=False, seed=0)
    expected = [memory[i] for i in range(len(memory))]
    cached = open_dataset(WS, train=False, seed=0, cache=tmp_path, progress=False)
    assert cached.prerender() == 4
    assert cached.prerender() == 0  # nothing left to render
    folder = cached.cache_dir
    assert folder is not None and folder.parent == tmp_path
    assert (folder / "images.npy").is_file() and len(list((folder / "meta").glob("*.json"))) == 4

    def no_rendering(*args: object, **kwargs: object) -> None:
        raise AssertionError("a cached view was rendered again")

    monkeypatch.setattr(ws, "render_index", no_rendering)
    again = open_dataset(WS, train=False, seed=0, cache=tmp_path, progress=False)
    assert again.cache_dir == folder
    for i in range(len(again)):
        s, m = again[i], expected[i]
        np.testing.assert_array_equal(s.image, m.image)
        np.testing.assert_array_equal(s.mask, m.mask)
        assert (s.prompt, s.kind, s.source_id) == (m.prompt, m.kind, m.source_id)
    # A worker process gets a picklable copy that reopens the memory maps.
    import pickle

    clone = pickle.loads(pickle.dumps(again))
    np.testing.assert_array_equal(clone[5].mask, expected[5].mask)
    # Different render parameters never share a folder.
    bigger = open_dataset("workspace:seed=5,n=4,size=80", train=False, cache=tmp_path)
    assert bigger.cache_dir != folder


def test_workspace_parallel_prerender_matches_sequential() -> None:
    seq = open_dataset("workspace:seed=9,n=3,size=48", train=True, progress=False)
    par = open_dataset("workspace:seed=9,n=3,size=48", train=True, progress=False)
    assert par.prerender(processes=2) == 3
    for k in range(3):
        np.testing.assert_array_equal(par.rendered(k).view.image, seq.rendered(k).view.image)
        np.testing.assert_array_equal(par.rendered(k).view.labels, seq.rendered(k).view.labels)


def test_workspace_through_the_torch_wrapper() -> None:
    ds = open_dataset(WS, train=False)
    wrapped = SegmentationDataset(ds, size=32, mean=MEAN, std=STD, tokenizer=_char_tokenizer)
    loader = torch.utils.data.DataLoader(wrapped, batch_size=4, collate_fn=collate)
    batch = next(iter(loader))
    assert batch.images.shape == (4, 3, 32, 32) and batch.masks.shape == (4, 1, 32, 32)
    assert batch.kinds == ["object", "affordance", "object", "affordance"]
    assert batch.masks.flatten(1).sum(1).min() > 0


def test_torch_wrapper_with_the_clip_tokenizer() -> None:
    open_clip = pytest.importorskip("open_clip")
    tokenizer = open_clip.SimpleTokenizer(context_length=77)  # the BPE ships in the wheel
    ds = SegmentationDataset(_half_samples(), size=16, mean=MEAN, std=STD, tokenizer=tokenizer)
    batch = collate([ds[0], ds[1]])
    assert batch.tokens.shape == (2, 77) and batch.tokens.dtype == torch.int64
    torch.testing.assert_close(batch.tokens[1], tokenizer(["the red thing"])[0].long())
