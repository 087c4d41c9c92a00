"""Data-parallel training with 2 CPU processes on gloo (what torchrun sets up on GPUs)."""

from __future__ import annotations

import os
import socket
import sys
from pathlib import Path

import torch
import torch.multiprocessing as mp
from safetensors.torch import load_file

sys.path.insert(0, str(Path(__file__).resolve().parent))

from test_train import square_samples, tiny_config  # noqa: E402

from services.segmenter.train.curves import read_log  # noqa: E402
from services.segmenter.train.loop import train  # noqa: E402

STEPS = 3


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rank(rank: int, world: int, port: int, tmp: str) -> None:
    # What torchrun exports for each process.
    os.environ.update(
        MASTER_ADDR="127.0.0.1",
        MASTER_PORT=str(port),
        RANK=str(rank),
        LOCAL_RANK=str(rank),
        WORLD_SIZE=str(world),
    )
    cfg = tiny_config(Path(tmp), steps=STEPS, batch_size=2, save_every=2, device="cpu")
    summary = train(cfg, train_data=square_samples(8))
    assert summary["world_size"] == world and summary["step"] == STEPS
    state = {k: v.detach().clone() for k, v in summary["model"].state_dict().items()}
    torch.save(state, Path(tmp) / f"rank{rank}.pt")


def test_two_gloo_ranks_end_identical_and_match_one_process(tmp_path: Path) -> None:
    mp.spawn(_rank, args=(2, _free_port(), str(tmp_path)), nprocs=2, join=True)
    w0 = torch.load(tmp_path / "rank0.pt")
    w1 = torch.load(tmp_path / "rank1.pt")
    for k in w0:
        torch.testing.assert_close(w0[k], w1[k], rtol=0, atol=0, msg=k)
    out = tmp_path / "run"
    rows = read_log(out / "log.csv")
    assert [r["step"] for r in rows] == list(range(1, STEPS + 1))
    assert sorted(p.name for p in (out / "state").glob("step_*.pt")) == [
        "step_00000002.pt",
        "step_00000003.pt",
    ]
    state = torch.load(out / "state" / "latest.pt", weights_only=False)
    assert state["step"] == STEPS and state["world_size"] == 2 and len(state["rng"]) == 2
    saved = load_file(str(out / "model.safetensors"))
    for k in w0:
        torch.testing.assert_close(saved[k], w0[k], rtol=0, atol=0)

    # 2 ranks x batch 2 see the samples 1 process x batch 4 sees, and DDP averages the
    # gradients: the same trajectory up to rounding (Adam's sign on ~zero gradients aside).
    single = tiny_config(tmp_path / "single", steps=STEPS, batch_size=4, save_every=0)
    ref = train(single, train_data=square_samples(8))["model"].state_dict()
    same = total = 0
    for k in w0:
        same += int(((ref[k] - w0[k]).abs() <= 1e-5).sum())
        total += w0[k].numel()
    assert same >= 0.99 * total
