"""Many random grasps: the scenes ``seed:S0 .. seed:S0+N-1``, each with a referent drawn by the
seed among the graspable objects of the scene's start view, the same cases for every
controller and segmenter (so comparisons are paired), and the summary numbers the docs report.

Two rates are reported side by side: **correct-object grasps** (the grasped object is the
prompt's referent: the honest figure) and **any-object grasps** (the robot grasped and carried
something: what the servoing alone achieved).
"""

from __future__ import annotations

import statistics
import time
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from services.sim.arm import ArmGeometry, forward_kinematics
from services.sim.camera_rig import EyeInHandCamera
from services.sim.loop import GraspRun, LoopConfig, SegmentFn, run_grasp
from services.sim.scenes import GraspScene, _rng_for, sample_grasp_scene, visible_ids
from services.world.catalogue import KINDS
from services.world.prompts import prompt_for_target

__all__ = ["BatchSummary", "GraspCase", "grasp_case", "grasp_cases", "run_batch", "summarize"]


@dataclass(frozen=True)
class GraspCase:
    seed: int
    scene: GraspScene
    target_id: int
    visible: frozenset[int] = frozenset()  # the objects of the start view

    @property
    def target_kind(self) -> str:
        return self.scene.scene.object(self.target_id).kind

    def prompt(self, wording: str = "template") -> str:
        """The case's prompt: the catalogue's template for its referent, ``"heldout"`` for a
        wording from the rich grammar's held-out pool (drawn by the seed, never trained on),
        or ``wording`` as a format with ``{noun}``, ``{colour}`` and ``{kind}`` (e.g.
        ``"grab the {noun}"``)."""
        obj = self.scene.scene.object(self.target_id)
        if wording == "template":
            return prompt_for_target(obj.kind, obj.colour)
        if wording == "heldout":
            return self._heldout_prompt()
        k = KINDS[obj.kind]
        return wording.format(noun=k.noun, colour=obj.colour, kind=obj.kind)

    def _heldout_prompt(self) -> str:
        """An object-oriented held-out wording that singles the referent out among the objects
        of the start view (the test protocol's decoration)."""
        from services.world import grammar as G
        from services.world.rich_prompts import rich_object_prompt

        scene = self.scene.scene
        obj = scene.object(self.target_id)
        seen = set(self.visible) or None
        rng = _rng_for(self.seed, 7)
        for _ in range(8):
            got = rich_object_prompt(
                obj, scene, rng, wording="heldout", visible=seen, deco=G.TEST_DECORATION
            )
            if got is not None:
                return got
        raise ValueError(f"seed {self.seed}: no held-out wording singles out the referent")


def grasp_case(seed: int, geometry: ArmGeometry | None = None) -> GraspCase:
    """Scene ``seed:S`` and its referent: one of the graspable objects in its start view,
    drawn by the seed (never by the run)."""
    g = geometry if geometry is not None else ArmGeometry()
    gs = sample_grasp_scene(seed, g)
    assert gs.q0 is not None  # seed scenes carry their start pose
    pose = forward_kinematics(g, np.asarray(gs.q0))
    seen = set(visible_ids(gs.scene, pose, EyeInHandCamera()))
    ids = [i for i in gs.graspable_ids(g) if i in seen]
    if not ids:  # sample_grasp_scene places only graspable objects, three or more in view
        raise RuntimeError(f"seed {seed}: the start view shows no graspable object")
    return GraspCase(seed, gs, ids[int(_rng_for(seed, 3).integers(len(ids)))], frozenset(seen))


def grasp_cases(n: int, seed0: int = 0) -> Iterable[GraspCase]:
    """The cases of a batch, built lazily (scene sampling is part of each case's time)."""
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    if seed0 < 0:
        raise ValueError(f"seed0 must be >= 0, got {seed0}")
    return (grasp_case(seed0 + i) for i in range(n))


@dataclass(frozen=True)
class BatchSummary:
    n: int
    correct: int
    successes: int
    failures: dict[str, int]
    median_steps: float | None
    median_converged_steps: float | None
    wall_s: float
    total_steps: int
    runs: list[dict[str, Any]]

    @property
    def correct_rate(self) -> float:
        return self.correct / self.n if self.n else 0.0

    @property
    def success_rate(self) -> float:
        return self.successes / self.n if self.n else 0.0

    @property
    def by_target(self) -> dict[str, dict[str, int]]:
        """Correct and any-object grasps per referent kind, worst correct rate first.

        A grasp rate hides which objects fail; a segmenter that misses one class (thin markers)
        shows up here as one bad row.
        """
        tally: dict[str, dict[str, int]] = {}
        for r in self.runs:
            t = tally.setdefault(str(r["target"]), {"n": 0, "correct": 0, "successes": 0})
            t["n"] += 1
            t["correct"] += r["correct"] is True
            t["successes"] += bool(r["success"])
        order = sorted(
            tally, key=lambda k: (tally[k]["correct"] / tally[k]["n"], -tally[k]["n"], k)
        )
        return {k: tally[k] for k in order}

    def to_json(self) -> dict[str, Any]:
        return {
            "n": self.n,
            "correct": self.correct,
            "correct_rate": self.correct_rate,
            "successes": self.successes,
            "success_rate": self.success_rate,
            "failures": self.failures,
            "by_target": self.by_target,
            "median_steps": self.median_steps,
            "median_converged_steps": self.median_converged_steps,
            "total_steps": self.total_steps,
            "wall_s": self.wall_s,
            "steps_per_s": self.total_steps / self.wall_s if self.wall_s > 0 else None,
            "runs": self.runs,
        }


def _row(case: GraspCase, run: GraspRun) -> dict[str, Any]:
    return {
        "seed": case.seed,
        "target": case.target_kind,
        "prompt": run.prompt,
        "success": run.success,
        "correct": run.correct,
        "grasped": run.verdict.grasped,
        "referent": run.verdict.referent,
        "failure": run.failure,
        "reason": run.reason,
        "steps": run.steps,
        "converged_at": run.converged_at,
        "final_error_px": run.final_error_px,
        "constraints": list(run.constraints),
    }


def summarize(rows: list[dict[str, Any]], wall_s: float) -> BatchSummary:
    """Both rates, the failure histogram (a grasp of the wrong object counts as
    ``wrong_object``) and medians of a list of run rows."""
    conv = [r["converged_at"] for r in rows if r["converged_at"] is not None]
    fails = Counter(r["failure"] for r in rows if r["correct"] is not True)
    return BatchSummary(
        n=len(rows),
        correct=sum(r["correct"] is True for r in rows),
        successes=sum(bool(r["success"]) for r in rows),
        failures=dict(fails.most_common()),
        median_steps=statistics.median(r["steps"] for r in rows) if rows else None,
        median_converged_steps=statistics.median(conv) if conv else None,
        wall_s=wall_s,
        total_steps=sum(r["steps"] for r in rows),
        runs=rows,
    )


def run_batch(
    cases: Iterable[GraspCase],
    segmenter: SegmentFn,
    config: LoopConfig,
    *,
    wording: str = "template",
    progress: Callable[[dict[str, Any]], None] | None = None,
    clock: Callable[[], float] = time.perf_counter,
) -> BatchSummary:
    """Run every case; the referent is stated to the verdict, the prompt to the segmenter, and
    ``progress`` is called with each run's row."""
    t0 = clock()
    rows = []
    for case in cases:
        run = run_grasp(
            case.scene, segmenter, config, prompt=case.prompt(wording), target=case.target_id
        )
        rows.append(_row(case, run))
        if progress is not None:
            progress(rows[-1])
    return summarize(rows, clock() - t0)
