"""The trainer on tiny CPU configs: loss goes down, resume is exact, accumulation is exact,
the CSV/PNG/checkpoint are written, and the CLI trains on a rendered workspace."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from services.cli import main
from services.segmenter import Segmenter, build_model
from services.segmenter.data.sample import Sample
from services.segmenter.data.torch_dataset import SegmentationDataset, collate
from services.segmenter.loss import HybridLoss
from services.segmenter.train import TrainConfig
from services.segmenter.train.curves import COLUMNS, read_log
from services.segmenter.train.loop import Tokenizer, accumulate_gradients, train
from services.segmenter.train.sampling import StepBatchSampler
from services.segmenter.train.schedule import cosine_lr

COLOURS = {"red": (220, 40, 40), "blue": (40, 60, 220)}


def square_samples(n: int, size: int = 32, seed: int = 0) -> list[Sample]:
    """Images with a red and a blue square; the prompt names one of them."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        img = rng.integers(90, 140, (size, size, 3)).astype(np.uint8)
        masks = {}
        for j, (name, colour) in enumerate(COLOURS.items()):
            y, x = int(rng.integers(0, size // 2 - 4)), int(rng.integers(0, size - 12))
            y += j * size // 2
            img[y : y + 10, x : x + 10] = colour
            m = np.zeros((size, size), bool)
            m[y : y + 10, x : x + 10] = True
            masks[name] = m
        name = ("red", "blue")[i % 2]
        kind = "object" if i % 4 < 2 else "affordance"
        out.append(Sample(img, masks[name], f"the {name} square", kind, f"sq/{i}"))
    return out


def tiny_config(tmp_path: Path, **kw) -> TrainConfig:
    base = dict(
        model="clipunetr",
        backbone="tabletop-micro",
        finetune=True,
        data="squares",
        out=str(tmp_path / "run"),
        steps=4,
        batch_size=4,
        input_size=32,
        log_every=1,
        save_every=2,
        progress=False,
        threads=1,
    )
    base.update(kw)
    return TrainConfig(**base)


def test_cosine_schedule_runs_from_lr_to_lr_min() -> None:
    lrs = [cosine_lr(s, 10, 1e-3, 1e-4) for s in range(10)]
    assert lrs[0] == pytest.approx(1e-3) and lrs[-1] == pytest.approx(1e-4)
    assert all(a > b for a, b in zip(lrs, lrs[1:], strict=False))
    warm = [cosine_lr(s, 10, 1e-3, 1e-4, warmup=4) for s in range(5)]
    assert warm[:4] == pytest.approx([2.5e-4, 5e-4, 7.5e-4, 1e-3]) and warm[4] == pytest.approx(
        1e-3
    )


def test_batches_are_deterministic_sharded_and_resumable() -> None:
    full = StepBatchSampler(10, 2, seed=3)
    stream = iter(full)
    first = [next(stream) for _ in range(7)]  # 5 per epoch: crosses into epoch 1
    assert [e for e, _ in first[5]] == [1, 1]
    assert sorted(i for b in first[:5] for _, i in b) == list(range(10))
    resumed = iter(StepBatchSampler(10, 2, seed=3, start=4))
    assert [next(resumed) for _ in range(3)] == first[4:]
    ranks = [StepBatchSampler(10, 2, seed=3, rank=r, world_size=2).batch(0) for r in (0, 1)]
    assert not {i for _, i in ranks[0]} & {i for _, i in ranks[1]}
    with pytest.raises(ValueError, match="too few"):
        StepBatchSampler(3, 4, seed=0)


def test_loss_decreases_on_a_fixed_batch(tmp_path: Path) -> None:
    data = square_samples(4)
    cfg = tiny_config(tmp_path, steps=12, lr=3e-3, lr_min=1e-3, augment=False, save_every=0)
    train(cfg, train_data=data)
    losses = [r["loss"] for r in read_log(tmp_path / "run" / "log.csv")]
    assert len(losses) == 12
    assert np.mean(losses[-3:]) < 0.9 * np.mean(losses[:3])


def rewind(out: Path, to: int, last: int) -> None:
    """Pretend the run in ``out`` died after step ``to``: only that step's state is left."""
    state = out / "state"
    (state / f"step_{last:08d}.pt").unlink()
    (state / "latest.pt").unlink()
    os.link(state / f"step_{to:08d}.pt", state / "latest.pt")


def straight_and_resumed(
    tmp_path: Path, data: object, **kw: object
) -> tuple[TrainConfig, TrainConfig, dict]:
    """Train ``kw``'s 4-step recipe straight through, and again cut after step 2 and resumed;
    returns both configs and the resumed run's summary."""
    straight = tiny_config(tmp_path / "a", **kw)
    train(straight, train_data=data)
    interrupted = tiny_config(tmp_path / "b", **kw)
    train(interrupted, train_data=data)
    rewind(Path(interrupted.out), to=2, last=4)
    return straight, interrupted, train(interrupted.replace(resume=True), train_data=data)


def _weights(folder: Path) -> dict[str, torch.Tensor]:
    return load_file(str(folder / "model.safetensors"))


def test_resume_continues_exactly_and_writes_log_curve_and_checkpoint(tmp_path: Path) -> None:
    data = square_samples(12)
    # clipseg has dropout: an exact resume needs the RNG state back, not only the weights.
    kw = dict(model="clipseg", steps=4, save_every=2)
    straight, interrupted, summary = straight_and_resumed(tmp_path, data, **kw)
    assert summary["start"] == 2 and summary["resumed_from"].endswith("latest.pt")
    a, b = _weights(Path(straight.out)), _weights(Path(interrupted.out))
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, msg=k)

    out = Path(interrupted.out)
    rows = read_log(out / "log.csv")
    assert [r["step"] for r in rows] == [1, 2, 3, 4]
    header = (out / "log.csv").read_text().splitlines()[0].split(",")
    assert tuple(header) == COLUMNS
    assert rows[0]["lr"] == pytest.approx(1e-3) and rows[-1]["lr"] == pytest.approx(1e-4)
    assert (out / "curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    config = json.loads((out / "config.json").read_text())
    recipe = config["extra"]["train"]
    assert recipe["lr"] == 1e-3 and recipe["steps"] == 4 and config["extra"]["step"] == 4
    seg = Segmenter.load(out)
    pred = seg.predict(data[0].image, data[0].prompt)[0]
    assert pred.shape == (32, 32) and 0 <= pred.min() <= pred.max() <= 1


def test_resume_refuses_a_different_recipe(tmp_path: Path) -> None:
    data = square_samples(8)
    cfg = tiny_config(tmp_path, steps=2, save_every=1)
    train(cfg, train_data=data)
    with pytest.raises(ValueError, match="steps=2"):
        train(cfg.replace(steps=3, resume=True), train_data=data)
    with pytest.raises(ValueError, match="lr=0.001"):
        train(cfg.replace(lr=2e-3, resume=True), train_data=data)
    # --reschedule: a longer run continues from step 2 on the cosine of the new length.
    summary = train(cfg.replace(steps=5, resume=True, reschedule=True), train_data=data)
    assert summary["start"] == 2
    rows = read_log(Path(cfg.out) / "log.csv")
    assert [r["step"] for r in rows] == [1, 2, 3, 4, 5]
    assert rows[2]["lr"] == pytest.approx(cosine_lr(2, 5, 1e-3, 1e-4))
    assert rows[-1]["lr"] == pytest.approx(1e-4)
    history = json.loads((Path(cfg.out) / "config.json").read_text())["extra"]["history"]
    assert [(h["start"], h["steps"]) for h in history] == [(0, 2), (2, 5)]


def test_accumulation_gives_the_gradient_of_the_big_batch() -> None:
    torch.manual_seed(0)
    model = build_model("clipunetr", "tabletop-micro", finetune=True, input_size=32)
    mcfg = model.config
    ds = SegmentationDataset(
        square_samples(4), size=32, mean=mcfg.mean, std=mcfg.std, tokenizer=Tokenizer(16)
    )
    items = [ds[i] for i in range(4)]
    criterion = HybridLoss()

    def grads(micro: list) -> list[torch.Tensor]:
        model.zero_grad()
        from services.segmenter.train.loop import LogitsModule

        accumulate_gradients(LogitsModule(model), criterion, micro, torch.device("cpu"))
        return [p.grad.clone() for p in model.parameters() if p.grad is not None]

    big = grads([collate(items)])
    small = grads([collate(items[:2]), collate(items[2:])])
    assert len(big) == len(small) > 10
    for a, b in zip(big, small, strict=True):
        # Equal up to float32 rounding (in float64 the gap is ~1e-8).
        assert (a - b).norm() <= 1e-4 * a.norm() + 1e-9


def test_accumulated_run_takes_the_same_first_step(tmp_path: Path) -> None:
    data = square_samples(8)
    kw = dict(steps=1, lr=1e-3, lr_min=1e-3, augment=False, weight_decay=0.0)
    train(tiny_config(tmp_path / "big", batch_size=4, accum=1, **kw), train_data=data)
    train(tiny_config(tmp_path / "acc", batch_size=2, accum=2, **kw), train_data=data)
    torch.manual_seed(0)  # the trainer's seed: the same initial weights
    init = build_model("clipunetr", "tabletop-micro", finetune=True, input_size=32)
    a, b = _weights(tmp_path / "big" / "run"), _weights(tmp_path / "acc" / "run")
    moved = same = total = 0
    for k, p0 in init.state_dict().items():
        da, db = a[k] - p0, b[k] - p0
        # Adam's first step is ~lr * sign(g): equal gradients give equal steps, except where a
        # gradient is ~0 in theory (e.g. attention key biases) and rounding picks the sign.
        same += int(((da - db).abs() <= 1e-6).sum())
        total += da.numel()
        moved += int((da.abs() > 1e-4).sum())
    assert same >= 0.99 * total
    assert 1000 < moved < total


def test_train_command_on_a_rendered_workspace(tmp_path: Path, capsys) -> None:
    out = tmp_path / "cli"
    rc = main(
        [
            "train",
            "--model", "clip-deconv",
            "--backbone", "tabletop-micro",
            "--data", "workspace:seed=0,n=8,size=64",
            "--val", "workspace:split=test,seed=9,n=2,size=64",
            "--out", str(out),
            "--steps", "2",
            "--batch-size", "4",
            "--input-size", "64",
            "--log-every", "1",
            "--save-every", "0",
            "--threads", "1",
        ]
    )  # fmt: skip
    assert rc == 0
    assert "trained clip-deconv for 2 steps" in capsys.readouterr().out
    rows = read_log(out / "log.csv")
    assert rows[-1]["step"] == 2 and 0 <= rows[-1]["val_mae"] <= 1
    assert json.loads((out / "config.json").read_text())["extra"]["train"]["data"].startswith(
        "workspace:"
    )
    assert (out / "state" / "latest.pt").is_file()


def test_a_workspace_set_is_rendered_in_as_many_processes_as_workers(
    tmp_path: Path, monkeypatch
) -> None:
    from services.segmenter.data.workspace import WorkspaceDataset
    from services.segmenter.train.distributed import DistInfo
    from services.segmenter.train.loop import build_datasets

    calls: list[int] = []
    real = WorkspaceDataset.prerender

    def spy(self: WorkspaceDataset, processes: int = 1, progress: bool | None = None) -> int:
        calls.append(processes)
        return real(self, processes=processes, progress=progress)

    monkeypatch.setattr(WorkspaceDataset, "prerender", spy)
    cfg = tiny_config(
        tmp_path,
        data="workspace:seed=0,n=4,size=48",
        val="workspace:split=test,seed=9,n=2,size=48",
        cache=str(tmp_path / "cache"),
        workers=2,
    )
    train_ds, val_ds = build_datasets(cfg, DistInfo())
    assert calls == [2, 2]
    assert all(train_ds.store.done(k) for k in range(4)) and val_ds.store.done(1)
    # Rendered in worker processes or not, a view is the same.
    fresh = WorkspaceDataset(seed=0, n=4, size=48, train=True, progress=False)
    assert np.array_equal(fresh.rendered(3).view.image, train_ds.rendered(3).view.image)


def test_float16_export_halves_the_weights_and_loads_as_float32(tmp_path: Path) -> None:
    from services.segmenter.checkpoint import load_checkpoint, save_checkpoint
    from services.segmenter.train.export import main as export_main

    torch.manual_seed(0)
    model = build_model("clipunetr", "tabletop-micro", input_size=32).eval()
    src = save_checkpoint(model, tmp_path / "f32", extra={"step": 7})
    assert export_main([str(src), str(tmp_path / "f16")]) == 0
    f32, f16 = src / "model.safetensors", tmp_path / "f16" / "model.safetensors"
    assert f16.stat().st_size < 0.55 * f32.stat().st_size
    assert {t.dtype for t in load_file(str(f16)).values() if t.is_floating_point()} == {
        torch.float16
    }
    loaded = load_checkpoint(tmp_path / "f16")
    assert {p.dtype for p in loaded.parameters()} == {torch.float32}
    extra = json.loads((tmp_path / "f16" / "config.json").read_text())["extra"]
    assert extra["step"] == 7 and extra["dtype"] == "float16"
    x = torch.randn(1, 3, 32, 32)
    tok = model.tokenize(["the red square"])
    with torch.inference_mode():
        a, b = model(x, tok)[-1], loaded(x, tok)[-1]
    assert (a - b).abs().max() < 1e-2


class GroupedSquares:
    """Square images where each view has both a red and a blue prompt (``prompt_group``)."""

    def __init__(self, n: int) -> None:
        self.items = square_samples(2 * n)

    def __len__(self) -> int:
        return len(self.items) // 2

    def __getitem__(self, i: int) -> Sample:
        return self.items[2 * i]

    def set_epoch(self, epoch: int) -> None:
        pass

    def prompt_group(self, i: int, count: int) -> list[Sample]:
        a = self.items[2 * i]
        other = "blue" if "red" in a.prompt else "red"
        # the same image, the other square: its mask from the image's colour
        colour = np.array(COLOURS[other])
        m = np.all(a.image == colour, axis=-1)
        b = Sample(a.image, m, f"the {other} square", "object", a.source_id)
        return [a, b][:count] + [a] * max(0, count - 2)


def test_dense_batches_share_one_image_forward_and_equal_separate_ones() -> None:
    from services.segmenter.train.loop import LogitsModule

    torch.manual_seed(0)
    model = build_model("clipunetr", "tabletop-micro", finetune=True, input_size=32)
    mcfg = model.config
    kw = dict(size=32, mean=mcfg.mean, std=mcfg.std, tokenizer=Tokenizer(16), augment=None)
    dense = SegmentationDataset(GroupedSquares(3), prompts_per_view=2, **kw)
    batch = collate([dense[i] for i in range(3)])
    assert batch.images.shape[0] == 3 and batch.tokens.shape[0] == 6 and batch.per_view == 2
    assert batch.masks.shape == (6, 1, 32, 32) and len(batch.kinds) == 6
    assert not torch.equal(batch.masks[0], batch.masks[1])  # two referents of one view
    calls = []
    hook = model.backbone.register_forward_hook(lambda *a: calls.append(1))
    net = LogitsModule(model).eval()
    with torch.no_grad():
        shared = net(batch.images, batch.tokens)[-1]
        assert len(calls) <= 2  # the image tower ran on 3 images, not 6
        separate = model.forward_logits(batch.images.repeat_interleave(2, 0), batch.tokens)[-1]
    hook.remove()
    assert torch.allclose(shared, separate, atol=1e-4)
    with pytest.raises(ValueError, match="whole number"):
        net(batch.images, batch.tokens[:5])
    with pytest.raises(ValueError, match="prompt_group"):
        SegmentationDataset(square_samples(2), prompts_per_view=2, **kw)


def test_freeze_image_trains_only_the_text_tower_in_the_backbone(tmp_path: Path) -> None:
    from services.segmenter.train.text_warmup import text_tower_parameters

    cfg = tiny_config(tmp_path, freeze_image=True, prompts_per_view=2, steps=2, batch_size=2)
    torch.manual_seed(0)
    before = build_model("clipunetr", "tabletop-micro", finetune=True, input_size=32)
    out = train(cfg, train_data=GroupedSquares(4))
    model = out["model"]
    text = {id(p) for p in text_tower_parameters(model.backbone.clip)}
    moved_text = moved_image = 0
    for (name, p), q in zip(
        model.backbone.named_parameters(), before.backbone.parameters(), strict=True
    ):
        changed = not torch.equal(p.detach(), q.detach())
        if id(p) in text:
            moved_text += changed
        else:
            moved_image += changed
            assert not p.requires_grad, name
    assert moved_image == 0 and moved_text > 0
    assert cfg.effective_batch() == 4
