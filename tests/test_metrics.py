"""The salient-object metrics agree with PySODMetrics 1.6.2 itself, per image and per dataset."""

from __future__ import annotations

import math
import subprocess
import sys
import warnings

import cv2
import numpy as np
import py_sod_metrics
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from services.segmenter.metrics import (
    EPS,
    N_THRESHOLDS,
    RESULT_KEYS,
    SODMetrics,
    e_measure,
    f_measure,
    image_metrics,
    kernels,
    mae,
    normalize,
    s_measure,
    sod,
    to_uint8,
    weighted_f_measure,
)

TOL = 1e-9

# ---------------------------------------------------------------------------------------------
# The reference, through its own classes


def reference(pairs: list[tuple[np.ndarray, np.ndarray]]) -> dict[str, object]:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # Fmeasure's deprecation notice, empty-slice means
        evaluators = {
            "mae": py_sod_metrics.MAE(),
            "sm": py_sod_metrics.Smeasure(),
            "wfm": py_sod_metrics.WeightedFmeasure(),
            "fm": py_sod_metrics.Fmeasure(),
            "em": py_sod_metrics.Emeasure(),
        }
        for pred, gt in pairs:
            for ev in evaluators.values():
                ev.step(pred, gt)
        fm = evaluators["fm"].get_results()
        em = evaluators["em"].get_results()["em"]
    return {
        "n": len(pairs),
        "mae": evaluators["mae"].get_results()["mae"],
        "sm": evaluators["sm"].get_results()["sm"],
        "wfm": evaluators["wfm"].get_results()["wfm"],
        "maxf": fm["fm"]["curve"].max(),
        "meanf": fm["fm"]["curve"].mean(),
        "adpf": fm["fm"]["adp"],
        "maxe": em["curve"].max(),
        "meane": em["curve"].mean(),
        "adpe": em["adp"],
        "fm_curve": fm["fm"]["curve"],
        "em_curve": em["curve"],
        "precision": fm["pr"]["p"],
        "recall": fm["pr"]["r"],
    }


def ours(pairs: list[tuple[np.ndarray, np.ndarray]]) -> SODMetrics:
    acc = SODMetrics()
    for pred, gt in pairs:
        acc.step(pred, gt)
    return acc


def assert_close(got: float, want: float, what: str) -> None:
    want = float(want)
    if math.isnan(want) or math.isnan(got):
        assert math.isnan(want) and math.isnan(got), f"{what}: ours {got}, reference {want}"
    else:
        assert abs(got - want) <= TOL, f"{what}: ours {got!r}, reference {want!r}"


def assert_matches_reference(pairs: list[tuple[np.ndarray, np.ndarray]], label: str) -> None:
    acc = ours(pairs)
    got, want = acc.results(), reference(pairs)
    assert list(got) == list(RESULT_KEYS)
    for key in RESULT_KEYS:
        assert_close(got[key], want[key], f"{label} {key}")
        assert type(got[key]) is (int if key == "n" else float)
    curves = acc.curves()
    for key, ref_key in (
        ("fm", "fm_curve"),
        ("em", "em_curve"),
        ("precision", "precision"),
        ("recall", "recall"),
    ):
        assert curves[key].shape == (N_THRESHOLDS,)
        np.testing.assert_allclose(curves[key], want[ref_key], rtol=0, atol=TOL, err_msg=key)


# ---------------------------------------------------------------------------------------------
# Test images


def u8(mask: np.ndarray) -> np.ndarray:
    return mask.astype(np.uint8) * 255


def blob_pair(rng: np.random.Generator, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Elliptic objects and a blurred, noisy sigmoid prediction of them."""
    yy, xx = np.mgrid[:h, :w]
    gt = np.zeros((h, w), bool)
    for _ in range(rng.integers(1, 4)):
        cy, cx = rng.uniform(0.1, 0.9) * h, rng.uniform(0.1, 0.9) * w
        ry, rx = rng.uniform(2, h / 3), rng.uniform(2, w / 3)
        gt |= ((yy - cy) / ry) ** 2 + ((xx - cx) / rx) ** 2 < 1
    noise = cv2.GaussianBlur(rng.normal(size=(h, w)), (0, 0), 3) * 3
    logit = cv2.GaussianBlur(gt.astype(np.float64), (0, 0), 2) * 8 - 4 + noise
    return np.rint(255 / (1 + np.exp(-logit))).astype(np.uint8), u8(gt)


def edge_cases() -> dict[str, tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(7)
    h, w = 37, 61
    zero = np.zeros((h, w), np.uint8)
    noise = rng.integers(0, 256, (h, w)).astype(np.uint8)
    one_px = zero.copy()
    one_px[17, 23] = 255
    hline = zero.copy()
    hline[9, 4:50] = 255
    vline = zero.copy()
    vline[3:30, 40] = 255
    cross = np.maximum(hline, vline)
    diag = u8(np.eye(h, w, dtype=bool))
    near_line = zero.copy()
    near_line[8:11, 2:52] = 200  # a blurry guess around the horizontal line
    blob_pred, blob_gt = blob_pair(rng, h, w)
    two_levels = np.where(rng.random((h, w)) < 0.5, 90, 170).astype(np.uint8)
    return {
        "empty gt, noise": (noise, zero),
        "empty gt, constant": (zero + 40, zero),
        "full gt, noise": (noise, zero + 255),
        "full gt, constant": (zero + 3, zero + 255),
        "constant 128, one pixel": (zero + 128, one_px),
        "constant 77, blob": (zero + 77, blob_gt),
        "constant 0, cross": (zero, cross),
        "constant 255, line": (zero + 255, hline),
        "noise, one pixel": (noise, one_px),
        "exact one pixel": (one_px, one_px),
        "one pixel shifted": (np.roll(one_px, 2, axis=1), one_px),
        "hline guess": (near_line, hline),
        "vline noise": (noise, vline),
        "diagonal exact": (diag, diag),
        "diagonal noise": (noise, diag),
        "cross exact": (cross, cross),
        "two levels, blob": (two_levels, blob_gt),
        "gt as prediction": (blob_gt, blob_gt),
        "inverted": (255 - blob_gt, blob_gt),
        "blob": (blob_pred, blob_gt),
        "gt with grey levels": (blob_pred, np.where(blob_gt > 0, 129, 128).astype(np.uint8)),
    }


def dataset() -> list[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(0)
    sizes = [(48, 48), (33, 90), (101, 27), (64, 80), (17, 23), (120, 95)]
    pairs = [blob_pair(rng, *sizes[i % len(sizes)]) for i in range(18)]
    return pairs + list(edge_cases().values())


# ---------------------------------------------------------------------------------------------
# Agreement with the reference


def test_dataset_aggregates_match_reference() -> None:
    assert_matches_reference(dataset(), "dataset")


@pytest.mark.parametrize("name", sorted(edge_cases()))
def test_single_image_matches_reference(name: str) -> None:
    pred, gt = edge_cases()[name]
    assert_matches_reference([(pred, gt)], name)


def test_per_metric_functions_match_reference() -> None:
    rng = np.random.default_rng(3)
    pairs = [blob_pair(rng, 40, 70)] + list(edge_cases().values())[:6]
    for pred, gt in pairs:
        want = reference([(pred, gt)])
        assert_close(mae(pred, gt), want["mae"], "mae")
        assert_close(s_measure(pred, gt), want["sm"], "sm")
        assert_close(weighted_f_measure(pred, gt), want["wfm"], "wfm")
        fm, em = f_measure(pred, gt), e_measure(pred, gt)
        np.testing.assert_allclose(fm.curve, want["fm_curve"], rtol=0, atol=TOL)
        np.testing.assert_allclose(fm.precision, want["precision"], rtol=0, atol=TOL)
        np.testing.assert_allclose(fm.recall, want["recall"], rtol=0, atol=TOL)
        np.testing.assert_allclose(em.curve, want["em_curve"], rtol=0, atol=TOL)
        assert_close(fm.adaptive, want["adpf"], "adpf")
        assert_close(em.adaptive, want["adpe"], "adpe")
        everything = image_metrics(pred, gt)
        assert everything.mae == mae(pred, gt)
        assert everything.wfm == weighted_f_measure(pred, gt)


def test_object_on_the_last_column_gives_nan_like_the_reference() -> None:
    """The reference averages an empty quadrant when the centroid rounds onto the border."""
    gt = np.zeros((20, 30), np.uint8)
    gt[5:15, 29] = 255
    pred = np.zeros((20, 30), np.uint8)
    pred[4:12, 25:] = 200
    assert math.isnan(s_measure(pred, gt))
    bottom = np.zeros((20, 30), np.uint8)
    bottom[19, 10:20] = 255
    assert math.isnan(s_measure(pred, bottom))
    assert_matches_reference([(pred, gt), (pred, bottom)], "border objects")


def test_reference_tie_rule_for_nearest_object_pixel() -> None:
    """wF takes background errors from SciPy's choice of nearest object pixel, ties included."""
    from scipy.ndimage import distance_transform_edt

    rng = np.random.default_rng(11)
    for density in (0.02, 0.2, 0.6):
        gt = rng.random((40, 53)) < density
        band = np.flatnonzero(cv2.dilate(gt.view(np.uint8), np.ones((7, 7), np.uint8)) > gt)
        _, (iy, ix) = distance_transform_edt(~gt, return_indices=True)
        want = (iy * gt.shape[1] + ix).ravel()[band]
        got = kernels.nearest_objects(gt, band, sod._OFF_DY, sod._OFF_DX)
        np.testing.assert_array_equal(got, want)


def test_squared_edt_is_scipys_exactly() -> None:
    """The compiled EDT gives the integers SciPy's float distances square to, on any mask."""
    from scipy.ndimage import distance_transform_edt

    rng = np.random.default_rng(5)
    masks = [rng.random((h, w)) < d for h, w, d in ((1, 1, 1), (1, 40, 0.1), (40, 1, 0.1))]
    masks += [np.ones((9, 13), bool), np.eye(30, 17, dtype=bool)]
    for _ in range(150):
        h, w = rng.integers(1, 60, 2)
        masks.append(rng.random((h, w)) < rng.choice([0.001, 0.01, 0.1, 0.5, 0.95]))
    for gt in masks:
        if not gt.any():
            gt[rng.integers(gt.shape[0]), rng.integers(gt.shape[1])] = True
        want = np.rint(distance_transform_edt(~gt) ** 2).astype(np.int64)
        np.testing.assert_array_equal(kernels.squared_edt(gt), want, err_msg=str(gt.shape))
    empty = kernels.squared_edt(np.zeros((4, 6), bool))
    assert (empty > (4 - 1) ** 2 + (6 - 1) ** 2).all()  # nothing to be near


def test_far_pixels_beyond_the_importance_table_agree(monkeypatch: pytest.MonkeyPatch) -> None:
    """Distances past the precomputed table (huge images) are computed one by one, the same."""
    pairs = dataset()[::3]
    fast = ours(pairs).results()
    monkeypatch.setattr(sod, "_IMPORTANCE", sod._IMPORTANCE[:3].copy())
    slow = ours(pairs).results()
    for key in RESULT_KEYS:
        assert_close(slow[key], fast[key], key)


def test_mae_fast_path_agrees_with_the_histogram() -> None:
    """``mae`` alone sums levels in one pass; ``image_metrics`` uses the histogram."""
    for pred, gt in [*edge_cases().values(), *dataset()[:6]]:
        for g in (gt, gt > 128):
            assert abs(mae(pred, g) - image_metrics(pred, g).mae) <= 1e-15


def test_adaptive_threshold_exactly_on_a_level_matches_reference() -> None:
    """2 * mean landing exactly on a present level: the exact mean decides, as the reference."""
    rng = np.random.default_rng(2)
    gt = u8(rng.random((20, 20)) < 0.5)
    cases = []
    half = np.zeros((20, 20), np.uint8)
    half[:, :10] = 255  # mean 0.5: threshold exactly 1.0, the top level
    cases.append(half)
    quarter = np.zeros((20, 20), np.uint8)
    quarter[:, :5] = 255
    quarter[:, 5:10] = 127  # levels 0, 127/255 and 1 after the stretch
    cases.append(quarter)
    thirds = np.full((3, 3), 0, np.uint8)
    thirds[0] = 255
    cases.append(thirds)
    for pred in cases:
        g = gt[: pred.shape[0], : pred.shape[1]]
        want = reference([(pred, g)])
        assert_close(f_measure(pred, g).adaptive, want["adpf"], "adpf")
        assert_close(e_measure(pred, g).adaptive, want["adpe"], "adpe")


def test_image_metrics_without_e_measure() -> None:
    pred, gt = edge_cases()["blob"]
    full, lean = image_metrics(pred, gt), image_metrics(pred, gt, with_e=False)
    assert lean.em is None and full.em is not None
    assert (lean.mae, lean.sm, lean.wfm) == (full.mae, full.sm, full.wfm)
    with pytest.raises(ValueError, match="E-measure"):
        SODMetrics().add(lean)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    shape=st.tuples(st.integers(1, 12), st.integers(1, 12)),
    data=st.data(),
)
def test_random_small_images_match_reference(shape: tuple[int, int], data: st.DataObject) -> None:
    levels = data.draw(st.lists(st.integers(0, 255), min_size=1, max_size=4))
    pred = data.draw(arrays(np.uint8, shape, elements=st.sampled_from(levels)))
    gt = data.draw(arrays(np.uint8, shape, elements=st.sampled_from([0, 128, 129, 255])))
    assert_matches_reference([(pred, gt)], f"pred {pred.tolist()} gt {gt.tolist()}")


# ---------------------------------------------------------------------------------------------
# Inputs


def test_normalize_is_the_reference_prepare_data_bit_for_bit() -> None:
    from py_sod_metrics.utils import prepare_data

    for pred, gt in dataset():
        ours_pred, ours_gt = normalize(pred, gt)
        ref_pred, ref_gt = prepare_data(pred, gt)
        assert ours_pred.dtype == np.float64
        np.testing.assert_array_equal(ours_pred, ref_pred)
        np.testing.assert_array_equal(ours_gt, ref_gt)


def test_to_uint8_rounds_like_a_png_writer() -> None:
    prob = np.array([[0.0, 0.5 / 255, 1.5 / 255, 0.2, 0.999, 1.0]])
    assert to_uint8(prob).tolist() == [[0, 0, 2, 51, 255, 255]]
    assert to_uint8(prob.astype(np.float32)).dtype == np.uint8
    ok, png = cv2.imencode(".png", to_uint8(prob))
    assert ok
    np.testing.assert_array_equal(cv2.imdecode(png, cv2.IMREAD_GRAYSCALE), to_uint8(prob))
    raw = np.array([[3, 200]], np.uint8)
    assert to_uint8(raw) is raw


@pytest.mark.parametrize(
    ("bad", "error"),
    [
        (np.array([[0.5, 1.5]]), ValueError),
        (np.array([[-0.1, 0.5]]), ValueError),
        (np.array([[np.nan, 0.5]]), ValueError),
        (np.array([[1, 2]], np.int64), TypeError),
        (np.array([[True, False]]), TypeError),
    ],
)
def test_to_uint8_rejects_what_is_not_a_probability_map(bad: np.ndarray, error: type) -> None:
    with pytest.raises(error):
        to_uint8(bad)


def test_float_maps_are_scored_as_their_png() -> None:
    rng = np.random.default_rng(5)
    pred, gt = blob_pair(rng, 30, 40)
    prob = pred / 255.0
    a, b = SODMetrics(), SODMetrics()
    a.step(prob, gt)
    b.step(to_uint8(prob), gt)
    assert a.results() == b.results()


def test_bool_gt_means_object() -> None:
    rng = np.random.default_rng(6)
    pred, gt = blob_pair(rng, 30, 40)
    assert image_metrics(pred, gt > 0).wfm == image_metrics(pred, gt).wfm


def test_input_errors_say_what_is_wrong() -> None:
    pred = np.zeros((4, 5), np.uint8)
    with pytest.raises(ValueError, match="shape mismatch"):
        mae(pred, np.zeros((5, 4), np.uint8))
    with pytest.raises(TypeError, match="ground truth"):
        mae(pred, np.zeros((4, 5), np.float64))
    with pytest.raises(ValueError, match="2-D"):
        mae(np.zeros((4, 5, 3), np.uint8), np.zeros((4, 5, 3), np.uint8))
    with pytest.raises(ValueError, match="no image pairs"):
        SODMetrics().results()


def test_accumulator_counts_and_eps() -> None:
    acc = ours(dataset()[:4])
    assert len(acc) == 4
    assert acc.results()["n"] == 4
    assert np.spacing(1) == EPS


def test_importing_metrics_does_not_import_torch() -> None:
    code = "import sys, services.segmenter.metrics; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
