"""The closed grasp loop end to end: oracle and analytic grasps, determinism, the sim CLI with
its JSON, video and plot, and a real (random-init, tiny) checkpoint through the plumbing."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from services.cli import CliError
from services.sim import cli as sim_cli
from services.sim.loop import LoopConfig, OracleSegmenter, run_grasp
from services.sim.scenes import sample_grasp_scene
from services.sim.task import FAILURES
from services.world import ROBOT_KINDS

SEED, TARGET = 6, "lemon"  # a short grasp: ~16 Broyden steps
WALL_KEYS = ("wall_s", "steps_per_s")


def sim(argv: list[str]) -> int:
    """``promptservo`` with only the sim room's commands (what services.cli.main does)."""
    parser = argparse.ArgumentParser(prog="promptservo")
    sim_cli.register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except CliError as exc:
        print(f"promptservo {args.command}: error: {exc}")
        return 2


def _no_wall(d: dict) -> dict:
    return {k: v for k, v in d.items() if k not in WALL_KEYS}


@pytest.fixture(scope="module")
def oracle_runs():
    gs = sample_grasp_scene(SEED)
    cfg = LoopConfig(max_steps=60)
    return [run_grasp(gs, TARGET, OracleSegmenter(), cfg) for _ in range(2)]


def test_oracle_broyden_grasp_succeeds_end_to_end(oracle_runs) -> None:
    run = oracle_runs[0]
    assert run.success and run.failure is None, run.reason
    assert run.grasped and run.held == str(run.target["id"]) and run.target["kind"] == TARGET
    assert run.converged_at == run.steps and run.final_error_px < 2.0
    assert abs(run.final_par_deg) < 2.0 and run.constraints == ("p2p", "par")
    states = [s["state"] for s in run.states]
    assert states[:3] == ["probing", "servoing", "converged"]
    assert states[-1] == "succeeded" and "carry" in states
    assert run.prompt == "the yellow lemon"
    assert run.sim_time_s > run.wall_s  # faster than real time


def test_the_simulator_is_deterministic_for_a_seed(oracle_runs) -> None:
    a, b = oracle_runs
    assert a.records == b.records
    assert _no_wall(a.to_json(trajectory=True)) == _no_wall(b.to_json(trajectory=True))


def test_analytic_controller_converges_and_is_faster_than_probing(oracle_runs) -> None:
    run = run_grasp(
        sample_grasp_scene(SEED), TARGET, OracleSegmenter(), LoopConfig(controller="analytic")
    )
    assert run.success, run.reason
    assert run.states[0]["state"] == "servoing"  # no probing
    assert run.converged_at < oracle_runs[0].converged_at


def test_sim_run_json_last_line_video_and_plot(tmp_path: Path, capsys) -> None:
    video, plot = tmp_path / "run.mp4", tmp_path / "err.png"
    argv = ["sim", "run", "--scene", f"seed:{SEED}", "--target", TARGET, "--segmenter", "oracle"]
    code = sim([*argv, "--json", "--video", str(video), "--plot", str(plot), "--max-steps", "60"])
    lines = capsys.readouterr().out.strip().splitlines()
    out = json.loads(lines[-1])
    assert code == 0 and out["success"] is True
    for key in ("success", "reason", "steps", "final_error_px", "grasped", "target", "prompt",
                "controller", "states", "wall_s"):  # fmt: skip
        assert key in out
    assert out["controller"] == "broyden" and out["image_size"] == [224, 224]
    assert video.stat().st_size > 10_000 and plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_sim_run_errors_are_clear(capsys, monkeypatch, tmp_path: Path) -> None:
    assert sim(["sim", "run", "--scene", "seed:1", "--target", "umbrella", "--segmenter",
                "oracle"]) == 2  # fmt: skip
    err = capsys.readouterr().out
    assert "has no 'umbrella'" in err and "carrot" in err
    monkeypatch.setenv("PROMPTSERVO_MODEL", str(tmp_path / "no-model"))
    assert sim(["sim", "run", "--scene", "seed:1", "--target", "carrot"]) == 2
    assert "--segmenter oracle" in capsys.readouterr().out
    assert sim(["sim", "run", "--scene", "seed:1", "--target", "carrot", "--constraints",
                "p2p,xx", "--segmenter", "oracle"]) == 2  # fmt: skip
    assert "unknown constraint" in capsys.readouterr().out


def test_a_checkpoint_segments_the_loop_and_fails_cleanly(tmp_path: Path, capsys) -> None:
    torch = pytest.importorskip("torch")
    from services.segmenter import build_model
    from services.segmenter.checkpoint import save_checkpoint
    from services.segmenter.inference import default_model_dir
    from services.sim.commands import shipped_model_dir

    assert shipped_model_dir() == default_model_dir()
    torch.manual_seed(0)
    folder = save_checkpoint(build_model("clipunetr", backbone="tabletop-micro"), tmp_path / "m")
    argv = ["sim", "run", "--scene", f"seed:{SEED}", "--target", TARGET, "--segmenter",
            str(folder), "--max-steps", "12", "--json"]  # fmt: skip
    code = sim(argv)
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert code == 1 and out["success"] is False  # random weights cannot grasp
    assert out["failure"] in FAILURES and out["reason"]
    assert out["segmenter"] == str(folder) and out["image_size"] == [64, 64]
    assert out["steps"] <= 12 and out["prompt"] == "the yellow lemon"


def test_sim_batch_reports_rate_reasons_and_median(capsys) -> None:
    code = sim(["sim", "batch", "--n", "1", "--seed0", "40", "--segmenter", "oracle",
                "--max-steps", "40", "--json", "--quiet"])  # fmt: skip
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert code == 0 and out["n"] == 1 and [r["seed"] for r in out["runs"]] == [40]
    assert out["success_rate"] == out["successes"] and out["median_steps"] == out["total_steps"]
    assert sum(out["failures"].values()) == 1 - out["successes"]
    assert out["runs"][0]["target"] in ROBOT_KINDS and out["segmenter"] == "oracle"
    assert out["by_target"] == {out["runs"][0]["target"]: {"n": 1, "successes": out["successes"]}}


def test_batch_summary_by_target_puts_the_worst_kind_first() -> None:
    from services.sim.batch import summarize

    def row(target: str, ok: bool) -> dict:
        return {"target": target, "success": ok, "failure": None if ok else "target_lost",
                "steps": 10, "converged_at": 9 if ok else None}  # fmt: skip

    rows = [row("marker", False), row("marker", True), row("mug", True), row("apple", True)]
    rows += [row("apple", True), row("knife", False)]
    s = summarize(rows, wall_s=1.0)
    assert list(s.by_target) == ["knife", "marker", "apple", "mug"]
    assert s.by_target["marker"] == {"n": 2, "successes": 1}
    assert s.by_target["apple"] == {"n": 2, "successes": 2}
    assert s.to_json()["by_target"] == s.by_target
