"""The evaluation protocol and `promptservo evaluate` on a tiny checkpoint."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from services.cli import main
from services.segmenter import build_model
from services.segmenter.checkpoint import save_checkpoint
from services.segmenter.data.sample import Sample
from services.segmenter.evaluate import (
    LOCATIONS,
    combine,
    evaluate_segmenter,
    locate,
    save_figure,
)
from services.segmenter.metrics import RESULT_KEYS

KEYS = set(RESULT_KEYS)


def pair_samples(n: int, size: int = 24) -> list[Sample]:
    """n referents, each an object sample then an affordance sample (a part of the object)."""
    rng = np.random.default_rng(0)
    out = []
    for k in range(n):
        img = rng.integers(0, 255, (size, size, 3), dtype=np.uint8)
        whole = np.zeros((size, size), bool)
        whole[4:16, 3 + k : 15 + k] = True
        part = whole.copy()
        part[10:] = False
        out.append(Sample(img, whole, "the mug", "object", f"s/{k}"))
        out.append(Sample(img, part, "the part of the mug you hold", "affordance", f"s/{k}"))
    return out


class Oracle:
    """Predicts the ground truth (or its complement): the protocol's extreme scores."""

    def __init__(self, samples: list[Sample], invert: bool = False) -> None:
        self.by_prompt = {(s.image.tobytes(), s.prompt): s.mask for s in samples}
        self.invert = invert
        self.calls = 0

    def predict(self, images: list[np.ndarray], prompts: list[str]) -> list[np.ndarray]:
        self.calls += 1
        out = []
        for img, p in zip(images, prompts, strict=True):
            m = self.by_prompt[(img.tobytes(), p)].astype(np.float32)
            out.append(1 - m if self.invert else m)
        return out


def test_overall_is_the_mean_of_the_two_kinds() -> None:
    obj = {k: 0.2 for k in KEYS} | {"n": 3}
    aff = {k: 0.6 for k in KEYS} | {"n": 3}
    overall = combine({"object": obj, "affordance": aff})
    assert overall["n"] == 6
    assert all(overall[k] == pytest.approx(0.4) for k in KEYS - {"n"})
    assert combine({"object": obj}) == obj
    with pytest.raises(ValueError):
        combine({})


def test_perfect_and_inverted_predictions_score_the_extremes() -> None:
    samples = pair_samples(4)
    perfect = evaluate_segmenter(Oracle(samples), samples, batch_size=3, progress=False)
    assert set(perfect.results) == {"overall", "object", "affordance"}
    for kind in ("object", "affordance"):
        r = perfect.results[kind]
        assert r["n"] == 4 and r["mae"] == 0 and r["sm"] == pytest.approx(1.0)
        assert r["maxf"] == pytest.approx(1.0, abs=1e-3)
    inverted = evaluate_segmenter(Oracle(samples, invert=True), samples, progress=False)
    assert inverted.results["overall"]["mae"] == pytest.approx(1.0)
    assert inverted.results["overall"]["sm"] < 0.1
    table = perfect.table().splitlines()
    assert table[0].split()[:5] == ["n", "MAE", "Sm", "wF", "maxF"]
    assert [line.split()[0] for line in table[1:]] == ["overall", "object", "affordance"]


def test_limit_and_negative_samples(tmp_path: Path) -> None:
    samples = pair_samples(3)
    neg = Sample(samples[0].image, np.zeros((24, 24), bool), "the banana", "negative", "n/0")
    ev = evaluate_segmenter(
        Oracle(samples + [neg]), [neg, *samples], limit=5, keep_examples=2, progress=False
    )
    assert ev.results["object"]["n"] == 2 and ev.results["affordance"]["n"] == 2
    assert [e.kind for e in ev.examples] == ["object", "affordance"]
    fig = save_figure(ev.examples, tmp_path / "grid.png", title="t")
    assert fig.read_bytes()[:4] == b"\x89PNG"


def test_evaluate_command_prints_table_and_writes_json_and_figure(tmp_path: Path, capsys) -> None:
    torch.manual_seed(0)
    model = build_model("clipunetr", "tabletop-micro", input_size=64)
    ckpt = save_checkpoint(model, tmp_path / "ckpt")
    out_json, fig = tmp_path / "r" / "eval.json", tmp_path / "r" / "grid.png"
    rc = main(
        [
            "evaluate",
            "--checkpoint", str(ckpt),
            "--data", "workspace:split=test,seed=3,n=3,size=64",
            "--json", str(out_json),
            "--figure", str(fig),
            "--figure-rows", "4",
            "--batch-size", "4",
        ]
    )  # fmt: skip
    assert rc == 0
    text = capsys.readouterr().out
    header = next(line for line in text.splitlines() if "MAE" in line)
    assert header.split()[:5] == ["n", "MAE", "Sm", "wF", "maxF"]
    for label in ("overall", "object", "affordance"):
        assert any(line.startswith(label) for line in text.splitlines())
    data = json.loads(out_json.read_text())
    for kind in ("overall", "object", "affordance"):
        assert set(data[kind]) == KEYS
    assert data["object"]["n"] == data["affordance"]["n"] == 3 and data["overall"]["n"] == 6
    assert data["overall"]["mae"] == pytest.approx(
        (data["object"]["mae"] + data["affordance"]["mae"]) / 2
    )
    assert fig.read_bytes()[:4] == b"\x89PNG"


def test_evaluate_command_explains_a_missing_checkpoint(tmp_path: Path, capsys) -> None:
    rc = main(
        ["evaluate", "--checkpoint", str(tmp_path / "nope"), "--data", "workspace:seed=0,n=1"]
    )
    assert rc == 2
    assert "does not exist" in capsys.readouterr().err


def test_groups_are_scored_on_their_own_and_the_weakest_leads() -> None:
    samples = pair_samples(4)

    class HalfOracle(Oracle):
        """Perfect on referents 0-1 (group "mug"), inverted on 2-3 (group "marker")."""

        def predict(self, images: list[np.ndarray], prompts: list[str]) -> list[np.ndarray]:
            out = []
            for img, p in zip(images, prompts, strict=True):
                k = next(i for i, s in enumerate(samples) if s.image.tobytes() == img.tobytes())
                m = self.by_prompt[(img.tobytes(), p)].astype(np.float32)
                out.append(m if k // 2 < 2 else 1 - m)
            return out

    ev = evaluate_segmenter(
        HalfOracle(samples),
        samples,
        batch_size=3,
        progress=False,
        group_of=lambda i: "mug" if i // 2 < 2 else "marker",
    )
    assert set(ev.groups) == {"mug", "marker"}
    mug, marker = ev.groups["mug"], ev.groups["marker"]
    assert mug["object"]["n"] == mug["affordance"]["n"] == 2 and mug["overall"]["n"] == 4
    assert mug["object"]["mae"] == 0 and mug["object"]["sm"] == pytest.approx(1.0)
    assert marker["object"]["mae"] == pytest.approx(1.0)
    # The pooled result sits between the groups; the table puts the weak group first.
    assert 0 < ev.results["object"]["mae"] < 1
    rows = [line.split()[:2] for line in ev.group_table().splitlines()[1:]]
    assert rows == [
        ["marker", "object"],
        ["marker", "affordance"],
        ["mug", "object"],
        ["mug", "affordance"],
    ]
    assert set(ev.to_json()["groups"]["marker"]) == {"overall", "object", "affordance"}
    # Without group_of there are no groups, and the JSON keeps its three keys.
    plain = evaluate_segmenter(Oracle(samples), samples, progress=False)
    assert plain.groups == {} and set(plain.to_json()) == {"overall", "object", "affordance"}


def test_workspace_referent_kind_names_the_object_each_test_prompt_refers_to() -> None:
    from services.segmenter.data.workspace import WorkspaceDataset

    ds = WorkspaceDataset(seed=3, n=4, size=64, split="test", train=False, progress=False)
    for i in range(len(ds)):
        s = ds[i]
        referent = int(s.source_id.rsplit("/", 1)[1])
        assert ds.referent_kind(i) == ds.rendered(i // 2).scene.object(referent).kind
        assert ds.referent_kind(i) == ds.referent_kind(i ^ 1)  # a pair shares its referent
    train = WorkspaceDataset(seed=3, n=2, size=64, train=True, progress=False)
    with pytest.raises(ValueError, match="test splits only"):
        train.referent_kind(0)


def test_evaluate_per_object_prints_and_writes_groups(tmp_path: Path, capsys) -> None:
    torch.manual_seed(0)
    ckpt = save_checkpoint(
        build_model("clipunetr", "tabletop-micro", input_size=64), tmp_path / "ckpt"
    )
    out_json = tmp_path / "eval.json"
    args = ["evaluate", "--checkpoint", str(ckpt), "--json", str(out_json), "--per-object"]
    data = ["--data", "workspace:split=test,seed=3,n=3,size=64"]
    assert main([*args, *data, "--grounding"]) == 0
    text = capsys.readouterr().out
    assert "per object kind" in text and "confident pixels" in text
    payload = json.loads(out_json.read_text())
    groups, grounding = payload["groups"], payload["grounding"]
    assert sum(g["object"]["n"] for g in groups.values()) == 3
    assert set(grounding) == set(groups)
    for kind in ("object", "affordance"):
        assert sum(sum(g[kind].values()) for g in grounding.values()) == 3


def test_locate_names_where_the_confident_pixels_lie() -> None:
    z = np.zeros((10, 10), bool)
    obj, part, other = z.copy(), z.copy(), z.copy()
    obj[0:4, 0:4] = True
    part[0:2, 0:4] = True
    other[6:9, 6:9] = True
    pred = np.zeros((10, 10), np.float32)
    assert locate(pred, part, obj, [other]) == "empty"
    pred[0:2, 0:4] = 0.9
    assert locate(pred, part, obj, [other]) == "target"
    pred[:] = 0
    pred[2:4, 0:4] = 0.7  # the referred object, not the part asked for
    assert locate(pred, part, obj, [other]) == "rest of object"
    pred[6:9, 6:9] = 0.8  # 9 px on a distractor beat 8 on the object
    assert locate(pred, part, obj, [other]) == "other object"
    pred[:] = 0
    pred[0:1, 0:4] = 0.6  # 4 px on target, 6 px on the table
    pred[5, 0:6] = 0.6
    assert locate(pred, part, obj, [other]) == "background"
    pred[5, 0:6] = 0.4  # below the threshold: not counted
    assert locate(pred, part, obj, [other]) == "target"


def test_evaluate_tallies_grounding_per_group_and_kind() -> None:
    samples = pair_samples(3)
    size = samples[0].mask.shape[0]

    def regions(i: int) -> tuple[np.ndarray, list[np.ndarray]]:
        other = np.zeros((size, size), bool)
        other[18:22, 18:22] = True
        return samples[i - i % 2].mask, [other]

    ev = evaluate_segmenter(
        Oracle(samples),
        samples,
        progress=False,
        group_of=lambda i: "mug",
        regions_of=regions,
    )
    assert ev.grounding == {
        "mug": {
            kind: {loc: 3 if loc == "target" else 0 for loc in LOCATIONS}
            for kind in ("object", "affordance")
        }
    }
    assert ev.to_json()["grounding"] == ev.grounding
    lines = ev.grounding_table().splitlines()
    assert lines[1].split()[:3] == ["mug", "object", "3"] and "100%" in lines[1]
    # An inverted map covers mostly the table; without groups the tally is under "all".
    inv = evaluate_segmenter(
        Oracle(samples, invert=True), samples, progress=False, regions_of=regions
    )
    assert inv.grounding["all"]["object"]["background"] == 3


def test_workspace_referent_regions_hold_the_referred_object_and_the_others() -> None:
    from services.segmenter.data.workspace import WorkspaceDataset

    ds = WorkspaceDataset(seed=3, n=3, size=64, split="test", train=False, progress=False)
    for i in range(len(ds)):
        s = ds[i]
        referent, others = ds.referent_regions(i)
        assert not (s.mask & ~referent).any()  # the target (object or part) lies on the object
        assert s.mask.any() and all(not (referent & o).any() for o in others)
        assert len(others) == len(ds.rendered(i // 2).view.object_masks) - 1
    with pytest.raises(ValueError, match="test splits only"):
        WorkspaceDataset(seed=3, n=2, size=64, train=True, progress=False).referent_regions(0)


# ---- undefined per-sample scores, absent objects, held-out wordings -------------------------


def test_undefined_scores_are_counted_not_averaged_and_match_pysodmetrics(capsys) -> None:
    import py_sod_metrics

    from services.segmenter.evaluate import GroupMeter
    from services.segmenter.metrics import to_uint8

    rng = np.random.default_rng(3)
    size = 24
    gts, preds = [], []
    for k in range(5):
        gt = np.zeros((size, size), bool)
        if k == 2:
            gt[:, -1] = True  # centroid on the last column: the reference S is undefined
        else:
            gt[3 + k : 12 + k, 4:15] = True
        gts.append(gt)
        preds.append(np.clip(gt * 0.7 + rng.random((size, size)) * 0.3, 0, 1))
    meter = GroupMeter()
    ref_sm = []
    for p, g in zip(preds, gts, strict=True):
        m = meter.step(p, g)
        ref = py_sod_metrics.Smeasure()
        ref.step(pred=to_uint8(p), gt=g.astype(np.uint8) * 255)
        ref_value = float(ref.get_results()["sm"])
        ref_sm.append(ref_value)
        if np.isnan(ref_value):
            assert np.isnan(m.sm)
        else:
            assert m.sm == pytest.approx(ref_value, abs=1e-10)
    assert sum(np.isnan(ref_sm)) == 1
    assert meter.undefined == {"sm": 1}
    r = meter.results()
    assert r["sm"] == pytest.approx(np.nanmean(ref_sm), abs=1e-10)
    assert not any(isinstance(v, float) and np.isnan(v) for v in r.values())
    # through the evaluator: the kind's Sm is finite and the note says what was left out
    samples = [
        Sample(np.zeros((size, size, 3), np.uint8), g, f"p{k}", "object", f"s/{k}")
        for k, g in enumerate(gts)
    ]

    class Fixed:
        def predict(self, images, prompts):
            return [preds[int(p[1:])] for p in prompts]

    ev = evaluate_segmenter(Fixed(), samples, progress=False)
    assert ev.undefined == {"object": {"sm": 1}}
    assert "nan" not in ev.table()
    note = ev.undefined_note()
    assert "sm: undefined for 1 of 5" in note and "over the 4 where it is defined" in note
    assert ev.to_json()["undefined"] == {"object": {"sm": 1}}


def test_absent_prompts_are_tallied_as_empty_maps_and_present_ones_as_found() -> None:
    samples = pair_samples(3)
    empty = np.zeros((24, 24), bool)
    negs = [
        Sample(samples[0].image, empty, f"the laptop {k}", "negative", f"n/{k}") for k in range(4)
    ]

    class Half:
        """Oracle on positives; a confident blob on the first two negatives."""

        def __init__(self) -> None:
            self.oracle = Oracle(samples)

        def predict(self, images, prompts):
            out = []
            for img, p in zip(images, prompts, strict=True):
                if p.startswith("the laptop"):
                    m = np.zeros((24, 24), np.float32)
                    if p.endswith(("0", "1")):
                        m[2:6, 2:6] = 0.9
                    out.append(m)
                else:
                    out.append(self.oracle.predict([img], [p])[0])
            return out

    ev = evaluate_segmenter(Half(), [*samples, *negs], progress=False)
    assert ev.absent["negative"] == {"n": 4, "empty_rate": 0.5}
    assert ev.absent["object"]["found_rate"] == 1.0 and ev.absent["object"]["empty_rate"] == 0.0
    assert ev.results["object"]["n"] == 3  # negatives stay out of the protocol's scores


def test_workspace_heldout_and_absent_test_splits() -> None:
    from services.segmenter.data.spec import SpecError, parse_spec
    from services.segmenter.data.workspace import WorkspaceDataset

    base = WorkspaceDataset(seed=3, n=3, size=64, split="test", train=False, progress=False)
    held = WorkspaceDataset(
        seed=3,
        n=3,
        size=64,
        split="test",
        train=False,
        progress=False,
        wording="heldout",
        absent=True,
    )
    assert len(held) == 9 and "negative" in held.kinds
    for k in range(3):
        for which in range(2):
            a, b = base[2 * k + which], held[3 * k + which]
            assert a.kind == b.kind and a.source_id == b.source_id
            assert np.array_equal(a.mask, b.mask) and a.prompt != b.prompt
            assert held.referent_kind(3 * k + which) == base.referent_kind(2 * k + which)
        neg = held[3 * k + 2]
        assert neg.kind == "negative" and not neg.mask.any()
    with pytest.raises(ValueError, match="absent"):
        held.referent_kind(2)
    spec = parse_spec("workspace:seed=1,n=2,split=test,wording=heldout,absent=1")
    assert spec.wording == "heldout" and spec.absent == 1
    for bad in ("absent=2", "wording=odd", "grammar=fancy"):
        with pytest.raises(SpecError):
            parse_spec(f"workspace:seed=1,n=2,{bad}")
    with pytest.raises(ValueError):
        WorkspaceDataset(seed=3, n=2, size=64, train=True, wording="heldout", progress=False)
