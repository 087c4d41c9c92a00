"""Many random grasps: the scenes ``seed:S0 .. seed:S0+N-1``, a random graspable robot object
as each one's target, the same cases for every controller and segmenter (so comparisons are
paired), and the summary numbers the docs report.
"""

from __future__ import annotations

import statistics
import time
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

from services.sim.loop import GraspRun, LoopConfig, SegmentFn, run_grasp
from services.sim.scenes import GraspScene, _rng_for, sample_grasp_scene

__all__ = ["BatchSummary", "GraspCase", "grasp_cases", "run_batch", "summarize"]


@dataclass(frozen=True)
class GraspCase:
    seed: int
    scene: GraspScene
    target_id: int

    @property
    def target_kind(self) -> str:
        return self.scene.scene.object(self.target_id).kind


def grasp_case(seed: int) -> GraspCase:
    """Scene ``seed:S`` and its target: one of its graspable robot objects, drawn by the seed."""
    gs = sample_grasp_scene(seed)
    ids = gs.graspable_ids()
    if not ids:  # sample_grasp_scene places only reachable, gripper-sized objects
        raise RuntimeError(f"seed {seed}: the scene has no graspable object")
    return GraspCase(seed, gs, ids[int(_rng_for(seed, 3).integers(len(ids)))])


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
    successes: int
    failures: dict[str, int]
    median_steps: float | None
    median_converged_steps: float | None
    wall_s: float
    total_steps: int
    runs: list[dict[str, Any]]

    @property
    def success_rate(self) -> float:
        return self.successes / self.n if self.n else 0.0

    @property
    def by_target(self) -> dict[str, dict[str, int]]:
        """Successes and scenes per target kind, lowest success rate first (ties: most scenes).

        A grasp rate hides which objects fail; a segmenter that misses one class (thin markers)
        shows up here as one bad row.
        """
        tally: dict[str, dict[str, int]] = {}
        for r in self.runs:
            t = tally.setdefault(str(r["target"]), {"n": 0, "successes": 0})
            t["n"] += 1
            t["successes"] += bool(r["success"])
        order = sorted(
            tally, key=lambda k: (tally[k]["successes"] / tally[k]["n"], -tally[k]["n"], k)
        )
        return {k: tally[k] for k in order}

    def to_json(self) -> dict[str, Any]:
        return {
            "n": self.n,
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
        "target": run.target["kind"],
        "success": run.success,
        "failure": run.failure,
        "reason": run.reason,
        "steps": run.steps,
        "converged_at": run.converged_at,
        "final_error_px": run.final_error_px,
        "constraints": list(run.constraints),
    }


def summarize(rows: list[dict[str, Any]], wall_s: float) -> BatchSummary:
    """Success count, failure histogram and medians of a list of run rows."""
    conv = [r["converged_at"] for r in rows if r["converged_at"] is not None]
    return BatchSummary(
        n=len(rows),
        successes=sum(bool(r["success"]) for r in rows),
        failures=dict(Counter(r["failure"] for r in rows if not r["success"]).most_common()),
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
    progress: Callable[[dict[str, Any]], None] | None = None,
    clock: Callable[[], float] = time.perf_counter,
) -> BatchSummary:
    """Run every case; ``progress`` is called with each run's row."""
    t0 = clock()
    rows = []
    for case in cases:
        run = run_grasp(case.scene, case.target_id, segmenter, config)
        rows.append(_row(case, run))
        if progress is not None:
            progress(rows[-1])
    return summarize(rows, clock() - t0)
