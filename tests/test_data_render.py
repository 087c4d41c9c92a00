"""``promptservo data render`` end to end: files, meta.json, masks, determinism, errors."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from services.cli import build_parser, main


def render(out: Path, seed: int = 7, n: int = 3, *extra: str) -> int:
    return main(
        [
            "data",
            "render",
            "--seed",
            str(seed),
            "--n",
            str(n),
            "--out",
            str(out),
            "--size",
            "96",
            "--quiet",
            *extra,
        ]
    )


def read_mask(path: Path) -> np.ndarray:
    m = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert m is not None and m.ndim == 2, path
    assert set(np.unique(m)) <= {0, 255}
    return m > 0


def test_data_render_writes_images_masks_and_meta(tmp_path: Path) -> None:
    out = tmp_path / "ds"
    assert render(out) == 0
    meta = json.loads((out / "meta.json").read_text())
    assert meta["seed"] == 7 and meta["n"] == 3 and len(meta["images"]) == 3
    kinds_seen = set()
    for frame in meta["images"]:
        img = cv2.imread(str(out / frame["image"]))
        assert img.shape == (96, 96, 3)
        assert set(frame["camera"]) == {"x", "y", "heading", "height", "roll", "pitch"}
        assert frame["scene"]["objects"], "every frame has objects"
        for obj in frame["objects"]:
            assert {"id", "kind", "colour", "pose", "mask", "parts"} <= set(obj)
            if obj["mask"] is None:
                assert obj["visible_pixels"] == 0
                continue
            om = read_mask(out / obj["mask"])
            assert om.sum() == obj["visible_pixels"]
            union = np.zeros_like(om)
            for part in obj["parts"]:
                assert "name" in part and "affordance" in part
                if part["mask"] is None:
                    continue
                pm = read_mask(out / part["mask"])
                assert not (pm & ~om).any() and not (pm & union).any()
                union |= pm
            assert np.array_equal(union, om)
            kinds_seen.update(k for k, v in obj["prompts"].items() if v)
        tp = frame["training_prompt"]
        assert tp["kind"] in ("object", "affordance", "negative") and tp["prompt"]
        if tp["referent"] is not None:
            assert read_mask(out / tp["referent"]["mask"]).any()
    assert kinds_seen == {"object", "affordance"}
    n_masks = len(list((out / "masks").glob("*.png")))
    assert n_masks == sum(
        (o["mask"] is not None) + sum(p["mask"] is not None for p in o["parts"])
        for f in meta["images"]
        for o in f["objects"]
    )


def test_data_render_is_deterministic(tmp_path: Path) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    assert render(a, 11, 2) == 0 and render(b, 11, 2) == 0
    assert (a / "meta.json").read_bytes() == (b / "meta.json").read_bytes()
    files = sorted(p.relative_to(a) for p in a.rglob("*.png"))
    assert files == sorted(p.relative_to(b) for p in b.rglob("*.png"))
    for f in files:
        assert (a / f).read_bytes() == (b / f).read_bytes()
    c = tmp_path / "c"
    assert render(c, 12, 2) == 0
    assert (c / "meta.json").read_bytes() != (a / "meta.json").read_bytes()


def test_data_render_refuses_a_non_empty_folder(tmp_path: Path, capsys) -> None:
    out = tmp_path / "ds"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    assert render(out, n=1) == 2
    err = capsys.readouterr().err
    assert "not empty" in err and "--overwrite" in err
    assert render(out, n=1) == 2
    assert render(out, 3, 1, "--overwrite") == 0
    assert (out / "notes.txt").read_text() == "keep me"
    assert json.loads((out / "meta.json").read_text())["seed"] == 3


def test_data_render_rejects_bad_arguments(tmp_path: Path, capsys) -> None:
    assert render(tmp_path / "x", n=0) == 2
    assert "--n must be >= 1" in capsys.readouterr().err
    assert (
        main(
            [
                "data",
                "render",
                "--seed",
                "1",
                "--n",
                "1",
                "--out",
                str(tmp_path / "y"),
                "--size",
                "8",
                "--quiet",
            ]
        )
        == 2
    )
    assert "--size must be in" in capsys.readouterr().err


def test_data_group_is_registered_with_help() -> None:
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    assert "data" in sub.choices and sub.choices["data"].description
    with pytest.raises(SystemExit):
        parser.parse_args(["data"])
