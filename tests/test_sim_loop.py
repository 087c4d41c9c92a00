"""The closed grasp loop end to end through the services' cores: oracle and analytic grasps,
determinism, the honest start and verdict (what is grasped follows from the masks alone; the
referent only judges), the sim CLI with its JSON, video and plot, and a real (random-init,
tiny) checkpoint through the plumbing."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

from services.bus.messages import CameraFrame
from services.cli import CliError
from services.segmenter.masks import Presence
from services.sim import cli as sim_cli
from services.sim.loop import GroundTruth, LoopConfig, OracleSegmenter, run_grasp
from services.sim.robot import SimRobot
from services.sim.scenes import sample_grasp_scene
from services.sim.task import FAILURES
from services.world import ROBOT_KINDS

SEED, TARGET = 8, "lemon"  # a short grasp (~17 Broyden steps); an apple and a pepper in view too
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


class WrongSegmenter:
    """A segmenter that grounds every prompt on one fixed other object (a model that misreads
    the words): the harness must grasp that object and the verdict must say so."""

    name = "always-the-pepper"
    size = (224, 224)

    def __call__(self, frame: CameraFrame, prompt: str, truth: GroundTruth) -> np.ndarray:
        return truth(frame.frame_id, "the yellow pepper").astype(np.float32) / 255.0


@pytest.fixture(scope="module")
def oracle_runs():
    gs = sample_grasp_scene(SEED)
    cfg = LoopConfig(max_steps=60)
    return [run_grasp(gs, OracleSegmenter(), cfg, target=TARGET) for _ in range(2)]


def test_oracle_broyden_grasp_succeeds_end_to_end(oracle_runs) -> None:
    run = oracle_runs[0]
    assert run.success and run.failure is None and run.correct is True, run.reason
    assert run.verdict.grasped == run.verdict.referent and run.verdict.grasped.startswith(TARGET)
    assert run.converged_at == run.steps and run.final_error_px < 2.0
    assert abs(run.final_par_deg) < 2.0 and run.constraints == ("p2p", "par")
    states = [s["state"] for s in run.states]
    assert states[:3] == ["probing", "servoing", "grasping"]
    assert states[-1] == "succeeded"
    assert run.prompt == "the yellow lemon" and run.sim_time_s > 0


def test_the_simulator_is_deterministic_for_a_seed(oracle_runs) -> None:
    a, b = oracle_runs
    assert a.records == b.records
    assert _no_wall(a.to_json(trajectory=True)) == _no_wall(b.to_json(trajectory=True))


def test_the_start_pose_comes_from_the_scene_seed_never_from_the_prompt() -> None:
    gs = sample_grasp_scene(SEED)
    assert gs.q0 is not None
    robots = [SimRobot("r", gs, video=False) for _ in range(2)]
    frames = []
    for robot, (prompt, target) in zip(robots, [("the lemon", 1), ("the pepper", 2)], strict=True):
        robot.begin_task("t", prompt, True, ("p2p", "par"), target=target)
        assert robot.q0 == tuple(gs.q0)
        frames.append(robot.camera_frame(1).image)
    assert np.array_equal(frames[0], frames[1])


def test_what_is_grasped_follows_from_the_masks_and_the_verdict_says_it_was_wrong() -> None:
    run = run_grasp(
        sample_grasp_scene(SEED), WrongSegmenter(), LoopConfig(max_steps=60), target=TARGET
    )
    assert run.success is True  # the robot grasped and carried something...
    assert run.correct is False and run.failure == "wrong_object"  # ...but not the referent
    assert run.verdict.grasped.startswith("pepper") and run.verdict.referent.startswith(TARGET)
    assert "prompt refers to" in run.reason


def test_the_referent_comes_from_the_world_grammar_without_target() -> None:
    gs = sample_grasp_scene(SEED)
    run = run_grasp(gs, OracleSegmenter(), LoopConfig(max_steps=60), prompt="Grab the LEMON!")
    assert run.verdict.referent_status == "resolved" and run.correct is True, run.reason
    absent = run_grasp(gs, OracleSegmenter(), LoopConfig(max_steps=30), prompt="the scissors")
    assert absent.verdict.referent_status == "absent" and absent.verdict.grasped is None
    assert absent.correct is True and absent.failure == "target_lost"  # nothing to grasp
    unknown = run_grasp(gs, WrongSegmenter(), LoopConfig(max_steps=60), prompt="0")
    assert unknown.verdict.referent_status == "unknown" and unknown.correct is None
    assert unknown.verdict.grasped.startswith("pepper") and "unknown" in unknown.reason


class JudgingOracle(OracleSegmenter):
    """Ground truth with a presence judgement, as a model with a presence head sends: present
    exactly when the referent is visible (the map is empty otherwise, as the gate makes it)."""

    def __call__(self, frame: CameraFrame, prompt: str, truth: GroundTruth):
        prob = super().__call__(frame, prompt, truth)
        return prob, Presence(0.9 if prob.max() > 0.5 else 0.02, 0.25)


def test_an_absent_referent_ends_the_task_saying_the_model_judged_it_not_in_view() -> None:
    gs = sample_grasp_scene(SEED)
    absent = run_grasp(gs, JudgingOracle(), LoopConfig(max_steps=30), prompt="a pair of scissors")
    assert absent.failure == "target_lost" and absent.verdict.grasped is None
    assert "judged 'a pair of scissors' not in view (presence 0.020 < 0.250)" in absent.reason
    assert absent.steps <= 12  # a bounded look: a handful of frames, not max_steps
    present = run_grasp(gs, JudgingOracle(), LoopConfig(max_steps=60), target=TARGET)
    assert present.correct is True and "not in view" not in present.reason


def test_a_model_with_a_presence_head_gates_the_loop_through_the_real_segmenter(
    tmp_path: Path, capsys
) -> None:
    torch = pytest.importorskip("torch")
    from services.segmenter import build_model
    from services.segmenter.checkpoint import save_checkpoint

    torch.manual_seed(0)
    # threshold 1: every prompt is judged absent, so every map is emptied by the gate
    model = build_model("clipunetr", backbone="tabletop-micro", presence=8, presence_threshold=1.0)
    folder = save_checkpoint(model, tmp_path / "m")
    argv = ["sim", "run", "--scene", f"seed:{SEED}", "--target", TARGET, "--segmenter",
            str(folder), "--max-steps", "20", "--json"]  # fmt: skip
    code = sim(argv)
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert code == 1 and out["failure"] == "target_lost", out
    assert "the segmenter judged 'the yellow lemon' not in view (presence " in out["reason"]
    assert "< 1.000)" in out["reason"]


def test_analytic_controller_converges_and_is_faster_than_probing(oracle_runs) -> None:
    run = run_grasp(
        sample_grasp_scene(SEED), OracleSegmenter(), LoopConfig(controller="analytic"),
        target=TARGET,
    )  # fmt: skip
    assert run.success and run.correct, run.reason
    assert run.states[0]["state"] == "servoing"  # no probing
    assert run.converged_at < oracle_runs[0].converged_at


def test_sim_run_json_last_line_video_and_plot(tmp_path: Path, capsys) -> None:
    video, plot = tmp_path / "run.mp4", tmp_path / "err.png"
    argv = ["sim", "run", "--scene", f"seed:{SEED}", "--target", "Lemon", "--segmenter", "oracle"]
    code = sim([*argv, "--json", "--video", str(video), "--plot", str(plot), "--max-steps", "60"])
    lines = capsys.readouterr().out.strip().splitlines()
    out = json.loads(lines[-1])
    assert code == 0 and out["success"] is True and out["correct"] is True
    for key in ("success", "correct", "grasped", "referent", "referent_status", "reason", "steps",
                "final_error_px", "prompt", "controller", "states", "wall_s"):  # fmt: skip
        assert key in out
    assert out["controller"] == "broyden" and out["image_size"] == [224, 224]
    assert video.stat().st_size > 10_000 and plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_sim_run_errors_are_clear(capsys, monkeypatch, tmp_path: Path) -> None:
    assert sim(["sim", "run", "--scene", "seed:1", "--target", "umbrella", "--segmenter",
                "oracle"]) == 2  # fmt: skip
    err = capsys.readouterr().out
    assert "has no 'umbrella'" in err
    assert sim(["sim", "run", "--scene", "seed:1", "--segmenter", "oracle"]) == 2
    assert "--prompt" in capsys.readouterr().out
    assert sim(["sim", "run", "--scene", "seed:1", "--prompt", "  ", "--segmenter", "oracle"]) == 2
    assert "empty" in capsys.readouterr().out
    monkeypatch.setenv("PROMPTSERVO_MODEL", str(tmp_path / "no-model"))
    assert sim(["sim", "run", "--scene", "seed:1", "--prompt", "the carrot"]) == 2
    assert "--segmenter oracle" in capsys.readouterr().out
    assert sim(["sim", "run", "--scene", "seed:1", "--prompt", "x", "--constraints",
                "p2p,xx", "--segmenter", "oracle"]) == 2  # fmt: skip
    assert "unknown constraint" in capsys.readouterr().out


def test_sim_show_lists_the_scene_and_draws_it(tmp_path: Path, capsys) -> None:
    png = tmp_path / "show.png"
    assert sim(["sim", "show", "--scene", f"seed:{SEED}", "--out", str(png), "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert sum(o["in_start_view"] for o in out["objects"]) >= 3
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # a folder-like --out (no picture suffix) is refused with what to type, not an OpenCV error
    assert sim(["sim", "show", "--scene", f"seed:{SEED}", "--out", str(tmp_path / "pic")]) == 2
    assert "name a picture file" in capsys.readouterr().out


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
    assert code == 1 and out["correct"] is not True  # random weights cannot grasp the lemon
    assert out["failure"] in (*FAILURES, "wrong_object") and out["reason"]
    assert out["segmenter"] == str(folder) and out["image_size"] == [64, 64]
    assert out["steps"] <= 12 and out["prompt"] == "the yellow lemon"


def test_sim_batch_reports_both_rates_reasons_and_median(capsys) -> None:
    code = sim(["sim", "batch", "--n", "1", "--seed0", "8", "--segmenter", "oracle",
                "--max-steps", "40", "--json", "--quiet",
                "--wording", "grab the {noun}"])  # fmt: skip
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert code == 0 and out["n"] == 1 and [r["seed"] for r in out["runs"]] == [8]
    assert out["correct_rate"] == out["correct"] and out["success_rate"] == out["successes"]
    assert out["median_steps"] == out["total_steps"] and out["wording"] == "grab the {noun}"
    assert sum(out["failures"].values()) == 1 - out["correct"]
    run = out["runs"][0]
    assert run["target"] in ROBOT_KINDS and out["segmenter"] == "oracle"
    assert run["prompt"].startswith("grab the ") and run["referent"].startswith(run["target"])
    by = out["by_target"][run["target"]]
    assert by == {"n": 1, "correct": out["correct"], "successes": out["successes"]}


def test_batch_summary_counts_correct_apart_from_any_grasp() -> None:
    from services.sim.batch import summarize

    def row(target: str, ok: bool, correct: bool | None) -> dict:
        failure = None if ok and correct else ("wrong_object" if ok else "target_lost")
        return {"target": target, "success": ok, "correct": correct, "failure": failure,
                "steps": 10, "converged_at": 9 if ok else None}  # fmt: skip

    rows = [row("marker", False, False), row("marker", True, True), row("mug", True, True)]
    rows += [row("apple", True, True), row("apple", True, False), row("knife", False, False)]
    s = summarize(rows, wall_s=1.0)
    assert (s.correct, s.successes) == (3, 4)
    assert s.failures == {"target_lost": 2, "wrong_object": 1}
    assert list(s.by_target) == ["knife", "apple", "marker", "mug"]
    assert s.by_target["apple"] == {"n": 2, "correct": 1, "successes": 2}
    assert s.to_json()["by_target"] == s.by_target
