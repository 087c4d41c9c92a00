"""The token-text alignment loss (``--align-weight``): its targets, its head, and its place in
training (the image tower gets its gradient, resume is exact, the export leaves it out)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from services.segmenter import build_model
from services.segmenter.data.torch_dataset import SegmentationDataset, collate
from services.segmenter.loss import HybridLoss
from services.segmenter.train import TrainConfig
from services.segmenter.train.align import TokenTextAlign, alignment_loss, token_targets
from services.segmenter.train.curves import read_log
from services.segmenter.train.loop import LogitsModule, Tokenizer, accumulate_gradients, train
from tests.test_train import GroupedSquares, square_samples, straight_and_resumed, tiny_config


def test_targets_are_each_token_cells_covered_fraction_in_row_major_order() -> None:
    masks = torch.zeros(2, 1, 8, 12)  # a 2 x 3 grid of 4 x 4 cells
    masks[0, 0, 0:4, 4:8] = 1  # row 0, column 1: token 1
    masks[1, 0, 4:8, 0:2] = 1  # half of row 1, column 0: token 3
    t = token_targets(masks, (2, 3), per_view=2)
    assert t.shape == (1, 2, 6)
    assert t[0, 0].tolist() == [0, 1, 0, 0, 0, 0]
    assert t[0, 1].tolist() == [0, 0, 0, 0.5, 0, 0]
    with pytest.raises(ValueError, match="B\\*3"):
        token_targets(masks, (2, 3), per_view=3)


def test_head_scores_each_prompt_against_each_token_of_its_own_view() -> None:
    torch.manual_seed(0)
    head = TokenTextAlign(width=8, embed_dim=4)
    tokens, text = torch.randn(2, 5, 8), torch.randn(2, 3, 4)
    logits = head(tokens, text)
    assert logits.shape == (2, 3, 5)
    # View 1's scores do not depend on view 0's prompts.
    other = text.clone()
    other[0] = torch.randn(3, 4)
    torch.testing.assert_close(head(tokens, other)[1], logits[1])
    # scale * cosine + bias: within [-15, 5] at the start, and an unrelated pair is negative.
    assert logits.min() >= -15 - 1e-4 and logits.max() <= 5 + 1e-4
    with torch.no_grad():
        assert float(head(tokens, torch.zeros(2, 3, 4))[0, 0, 0]) == pytest.approx(-5)
    with pytest.raises(ValueError, match="same B"):
        head(tokens, text[:1])
    loss = alignment_loss(logits, torch.zeros_like(logits))
    assert loss.ndim == 0 and 0 < float(loss.detach()) < math.log(2)
    with pytest.raises(ValueError, match="targets"):
        alignment_loss(logits, torch.zeros(2, 3, 4))


def _dense_batch(model: torch.nn.Module):
    mcfg = model.config
    kw = dict(size=32, mean=mcfg.mean, std=mcfg.std, tokenizer=Tokenizer(16), augment=None)
    dense = SegmentationDataset(GroupedSquares(3), prompts_per_view=2, **kw)
    return collate([dense[i] for i in range(3)])


def test_the_alignment_loss_reaches_the_image_tower_and_only_adds_to_the_loss() -> None:
    torch.manual_seed(0)
    model = build_model("clipunetr", "tabletop-micro", finetune=True, input_size=32)
    head = TokenTextAlign(model.backbone.width, model.backbone.embed_dim)
    batch = _dense_batch(model)
    net = LogitsModule(model, head)
    criterion = HybridLoss()
    conv = model.backbone.clip.visual.conv1.weight

    def run(weight: float) -> tuple[dict[str, float], torch.Tensor]:
        model.zero_grad()
        head.zero_grad()
        parts = accumulate_gradients(
            net, criterion, [batch], torch.device("cpu"), align_weight=weight
        )
        return parts, conv.grad.clone()

    plain, g0 = run(0.0)
    aligned, g1 = run(1.0)
    assert "align" not in plain and aligned["align"] > 0
    assert aligned["loss"] == pytest.approx(plain["loss"] + aligned["align"], rel=1e-5)
    assert aligned["fused"] == pytest.approx(plain["fused"], rel=1e-5)
    assert head.proj.weight.grad is not None and head.proj.weight.grad.abs().sum() > 0
    assert not torch.allclose(g0, g1)  # the extra gradient lands on the image tower's stem
    # Without a head there is nothing to align.
    with pytest.raises(ValueError, match="align head"):
        LogitsModule(model)(batch.images, batch.tokens, with_align=True)


def test_training_with_alignment_logs_it_resumes_exactly_and_exports_without_the_head(
    tmp_path: Path,
) -> None:
    data = GroupedSquares(6)
    kw = dict(steps=4, save_every=2, prompts_per_view=2, batch_size=2, align_weight=0.5)
    straight, cut, summary = straight_and_resumed(tmp_path, data, **kw)
    assert summary["start"] == 2
    state = torch.load(Path(cut.out) / "state" / "latest.pt", weights_only=False)
    ref = torch.load(Path(straight.out) / "state" / "latest.pt", weights_only=False)
    for k, v in ref["align"].items():
        torch.testing.assert_close(state["align"][k], v, rtol=0, atol=0, msg=k)
    a = load_file(str(Path(straight.out) / "model.safetensors"))
    b = load_file(str(Path(cut.out) / "model.safetensors"))
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, msg=k)
    assert not any("align" in k for k in a)  # training-only: the model folder has no head
    rows = read_log(Path(cut.out) / "log.csv")
    assert [r["step"] for r in rows] == [1, 2, 3, 4]
    assert all(r["align"] > 0 for r in rows)
    with pytest.raises(ValueError, match="align_weight=0.5"):
        train(cut.replace(resume=True, align_weight=1.0), train_data=data)


def test_alignment_alone_learns_which_tokens_a_prompt_means(tmp_path: Path) -> None:
    """On the two-squares views the head must learn where each prompt's square is, not only
    the mean coverage (a bias alone would also lower the loss)."""
    data = GroupedSquares(4)
    cfg = tiny_config(
        tmp_path,
        steps=40,
        lr=3e-3,
        lr_min=1e-3,
        prompts_per_view=2,
        batch_size=4,
        align_weight=1.0,
        augment=False,
        save_every=40,
    )
    model = train(cfg, train_data=data)["model"].eval()
    align = [r["align"] for r in read_log(Path(cfg.out) / "log.csv")]
    assert np.mean(align[-3:]) < 0.7 * np.mean(align[:3])
    head = TokenTextAlign(model.backbone.width, model.backbone.embed_dim)
    state = torch.load(Path(cfg.out) / "state" / "latest.pt", weights_only=False)
    head.load_state_dict(state["align"])
    mcfg = model.config
    kw = dict(size=32, mean=mcfg.mean, std=mcfg.std, tokenizer=Tokenizer(16), augment=None)
    batch = collate([SegmentationDataset(data, prompts_per_view=2, **kw)[i] for i in range(4)])
    with torch.no_grad():
        _, logits = LogitsModule(model, head)(batch.images, batch.tokens, with_align=True)
    targets = token_targets(batch.masks, model.backbone.grid_for(32, 32), 2)
    corr = torch.corrcoef(torch.stack([logits.flatten(), targets.flatten()]))[0, 1]
    assert corr > 0.5
    # Where the red square covers more than the blue, the red prompt scores higher, and back.
    own = (logits[:, 0] - logits[:, 1]) * (targets[:, 0] - targets[:, 1])
    assert own.sum() > 0


@pytest.mark.parametrize("weight", [-1.0, float("nan")])
def test_the_weight_must_be_a_number_at_least_zero(weight: float) -> None:
    with pytest.raises(ValueError, match="align-weight"):
        TrainConfig(model="clipunetr", data="x", out="y", align_weight=weight)


def test_plain_square_views_still_train_without_the_head(tmp_path: Path) -> None:
    cfg = tiny_config(tmp_path, steps=2, save_every=0)
    train(cfg, train_data=square_samples(4))
    assert "align" not in read_log(Path(cfg.out) / "log.csv")[-1]


def test_the_bench_reference_losses_are_the_constant_and_the_perfect_predictions() -> None:
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "bench" / "align_floor.py"
    spec = importlib.util.spec_from_file_location("align_floor", path)
    assert spec is not None and spec.loader is not None
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    t = torch.tensor([0.0, 0.0, 1.0, 0.5])
    p, constant, perfect = bench.reference_losses(t)
    assert p == pytest.approx(0.375)
    by_hand = -(1.5 * math.log(0.375) + 2.5 * math.log(0.625)) / 4
    assert constant == pytest.approx(by_hand)
    assert perfect == pytest.approx(math.log(2) / 4)  # only the half-covered cell is uncertain
    # A logged loss at the constant closes none of the gap; the perfect one all of it.
    assert constant > perfect
    with pytest.raises(ValueError, match="coverage"):
        bench.reference_losses(torch.zeros(4))
