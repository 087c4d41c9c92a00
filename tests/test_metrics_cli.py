"""``promptservo metrics`` end to end on small PNG folders."""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest

from services.cli import main
from services.segmenter.metrics import RESULT_KEYS, SODMetrics, format_table

HEADERS = ["MAE", "Sm", "wF", "maxF", "meanF", "adpF", "maxE", "meanE", "adpE"]


def make_pairs(n: int = 4, seed: int = 0) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    pairs = {}
    for i in range(n):
        h, w = 24 + 4 * i, 36 - 2 * i
        yy, xx = np.mgrid[:h, :w]
        gt = ((yy - h / 2) / (h / 4)) ** 2 + ((xx - w / 2 + i) / (w / 5)) ** 2 < 1
        pred = np.clip(gt * 200 + rng.normal(30, 25, (h, w)), 0, 255).astype(np.uint8)
        pairs[f"img_{i:02d}.png"] = (pred, gt.astype(np.uint8) * 255)
    return pairs


def write_folders(
    tmp_path: Path, pairs: dict[str, tuple[np.ndarray, np.ndarray]]
) -> tuple[Path, Path]:
    pred_dir, gt_dir = tmp_path / "pred", tmp_path / "gt"
    pred_dir.mkdir()
    gt_dir.mkdir()
    for name, (pred, gt) in pairs.items():
        assert cv2.imwrite(str(pred_dir / name), pred)
        assert cv2.imwrite(str(gt_dir / name), gt)
    return pred_dir, gt_dir


def run(pred_dir: Path, gt_dir: Path, *extra: str) -> int:
    return main(["metrics", "--pred", str(pred_dir), "--gt", str(gt_dir), *extra])


def test_json_last_line_matches_the_library_and_the_reference(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pairs = make_pairs()
    pred_dir, gt_dir = write_folders(tmp_path, pairs)
    (pred_dir / "notes.txt").write_text("ignored: not a PNG")

    assert run(pred_dir, gt_dir, "--json") == 0
    captured = capsys.readouterr()
    lines = captured.out.strip().splitlines()
    got = json.loads(lines[-1])
    assert list(got) == list(RESULT_KEYS)

    acc = SODMetrics()
    for pred, gt in pairs.values():
        acc.step(pred, gt)
    want = acc.results()
    assert got == pytest.approx(want, abs=0, rel=0)
    assert got["n"] == len(pairs)

    import py_sod_metrics

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref_wfm = py_sod_metrics.WeightedFmeasure()
        for pred, gt in pairs.values():
            ref_wfm.step(pred, gt)
    assert abs(got["wfm"] - ref_wfm.get_results()["wfm"]) <= 1e-9

    header = next(line for line in lines if "MAE" in line)
    assert header.split() == ["n", *HEADERS]
    row = lines[lines.index(header) + 1].split()
    assert row[0] == str(len(pairs))
    assert row[1:] == [f"{want[k]:.4f}" for k in RESULT_KEYS[1:]]
    assert "metrics" in captured.err  # the progress bar went to stderr


def test_without_json_the_table_is_the_last_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pred_dir, gt_dir = write_folders(tmp_path, make_pairs(2))
    assert run(pred_dir, gt_dir) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert not last.startswith("{")
    assert all(len(cell.split(".")[1]) == 4 for cell in last.split()[1:])


def test_colour_png_is_read_as_grey(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pairs = make_pairs(1)
    pred_dir, gt_dir = write_folders(tmp_path, pairs)
    name, (pred, gt) = next(iter(pairs.items()))
    cv2.imwrite(str(pred_dir / name), cv2.cvtColor(pred, cv2.COLOR_GRAY2BGR))
    assert run(pred_dir, gt_dir, "--json") == 0
    got = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    acc = SODMetrics()
    acc.step(pred, gt)
    assert got["mae"] == acc.results()["mae"]


def error_of(capsys: pytest.CaptureFixture[str], pred_dir: Path, gt_dir: Path) -> str:
    assert run(pred_dir, gt_dir, "--json") == 2
    captured = capsys.readouterr()
    assert not captured.out.strip()  # no table, no JSON on failure
    message = captured.err.strip().splitlines()[-1]  # after the progress bar, if it started
    assert message.startswith("promptservo metrics: error: ")
    return message


def test_missing_prediction_is_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pred_dir, gt_dir = write_folders(tmp_path, make_pairs(3))
    (pred_dir / "img_01.png").unlink()
    err = error_of(capsys, pred_dir, gt_dir)
    assert "img_01.png" in err
    assert "have no prediction" in err
    assert "add the missing files" in err


def test_extra_prediction_is_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pred_dir, gt_dir = write_folders(tmp_path, make_pairs(3))
    (gt_dir / "img_02.png").unlink()
    cv2.imwrite(str(pred_dir / "stray.png"), np.zeros((5, 5), np.uint8))
    err = error_of(capsys, pred_dir, gt_dir)
    assert "2 extra prediction(s)" in err
    assert "img_02.png" in err
    assert "stray.png" in err


def test_unreadable_file_is_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pred_dir, gt_dir = write_folders(tmp_path, make_pairs(3))
    (gt_dir / "img_00.png").write_bytes(b"this is not an image")
    err = error_of(capsys, pred_dir, gt_dir)
    assert str(gt_dir / "img_00.png") in err
    assert "not a PNG" in err


def test_damaged_png_is_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pred_dir, gt_dir = write_folders(tmp_path, make_pairs(3))
    path = pred_dir / "img_02.png"
    path.write_bytes(path.read_bytes()[:40])  # header intact, image data cut
    err = error_of(capsys, pred_dir, gt_dir)
    assert str(path) in err
    assert "damaged" in err


def test_size_mismatch_is_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pairs = make_pairs(3)
    pred_dir, gt_dir = write_folders(tmp_path, pairs)
    pred = pairs["img_01.png"][0]
    cv2.imwrite(str(pred_dir / "img_01.png"), cv2.resize(pred, (50, 20)))
    err = error_of(capsys, pred_dir, gt_dir)
    h, w = pred.shape
    assert f"img_01.png (pred 20x50, gt {h}x{w})" in err
    assert "resize each prediction" in err


def test_missing_or_empty_folders(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pred_dir, gt_dir = write_folders(tmp_path, make_pairs(1))
    assert "does not exist" in error_of(capsys, tmp_path / "nope", gt_dir)
    empty = tmp_path / "empty"
    empty.mkdir()
    assert "contains no .png files" in error_of(capsys, pred_dir, empty)
    assert "is not a folder" in error_of(capsys, pred_dir, gt_dir / "img_00.png")


def test_nan_s_measure_is_null_in_json_and_explained(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    gt = np.zeros((20, 30), np.uint8)
    gt[5:15, 29] = 255  # centroid on the last column
    pred = np.zeros((20, 30), np.uint8)
    pred[4:12, 25:] = 200
    pred_dir, gt_dir = write_folders(tmp_path, {"edge.png": (pred, gt)})
    assert run(pred_dir, gt_dir, "--json") == 0
    captured = capsys.readouterr()
    got = json.loads(captured.out.strip().splitlines()[-1])
    assert got["sm"] is None
    assert "edge.png" in captured.err
    assert "nan" in captured.out.splitlines()[-2]


def test_format_table_several_rows() -> None:
    row = dict(zip(RESULT_KEYS, [3, *np.linspace(0.1, 0.9, 9)], strict=True))
    text = format_table(
        {"overall": row, "object": {**row, "sm": math.nan}, "affordance": {"n": 1, "mae": 0.5}},
        title="eval",
    )
    lines = text.splitlines()
    assert lines[0] == "eval"
    assert lines[1].split() == ["n", *HEADERS]
    assert lines[2].split() == ["overall", "3"] + [f"{v:.4f}" for v in np.linspace(0.1, 0.9, 9)]
    assert lines[3].split()[3] == "nan"
    assert lines[4].split() == ["affordance", "1", "0.5000"] + ["-"] * 8
    assert len({len(line) for line in lines[1:]}) == 1  # columns line up
