"""Broyden UIBVS against the analytic-Jacobian reference on the same grasp scenes.

    python bench/servo.py [--n 100] [--seed0 0] [--segmenter oracle] [--constraints p2p,par]
                          [--max-steps 150] [--noise 0] [--json FILE] [--staircase]
                          [--paper-lambda]

Each case (scene ``seed:S``, its seeded referent, the scene's own start pose) is run
once with each controller, side by side, with the oracle segmenter by default so that only the
Jacobian differs. It prints both success rates, the median steps to convergence of each (over
the cases both converged on, so the medians are paired), the ratio Broyden / analytic (the
project's target is <= 2), steps/s and the time per 100 scenes. It asserts nothing.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections import Counter
from pathlib import Path

from tqdm import tqdm

from services.sim.batch import grasp_cases
from services.sim.commands import load_segment_fn
from services.sim.loop import LoopConfig, run_grasp
from services.sim.task import TaskConfig


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--seed0", type=int, default=0)
    ap.add_argument("--segmenter", default="oracle")
    ap.add_argument("--constraints", default="p2p,par")
    ap.add_argument("--max-steps", type=int, default=150)
    ap.add_argument("--noise", type=float, default=0.0)
    ap.add_argument("--json", metavar="FILE", help="also write every run's numbers here")
    ap.add_argument(
        "--staircase",
        action="store_true",
        help="also run Broyden with staircase probing (broyden-staircase: each probe starts "
        "where the last ended)",
    )
    ap.add_argument(
        "--paper-lambda",
        action="store_true",
        help="also run Broyden with the paper's fixed step size 0.05 (broyden-paper-lambda: "
        "with out-and-back probing, the paper's whole recipe; with --staircase also "
        "broyden-staircase-paper-lambda)",
    )
    args = ap.parse_args(argv)

    segment = load_segment_fn(args.segmenter)
    task = TaskConfig(constraints=tuple(args.constraints.split(",")))

    def loop(controller: str, probe_return: bool = True, lam_max: float = 1.0) -> LoopConfig:
        return LoopConfig(
            task=task,
            controller=controller,  # type: ignore[arg-type]
            max_steps=args.max_steps,
            noise_sigma=args.noise,
            probe_return=probe_return,
            broyden_lambda_max=lam_max,
        )

    configs = {"broyden": loop("broyden"), "analytic": loop("analytic")}
    if args.staircase:
        configs["broyden-staircase"] = loop("broyden", probe_return=False)
    if args.paper_lambda:
        configs["broyden-paper-lambda"] = loop("broyden", lam_max=0.05)
        if args.staircase:
            configs["broyden-staircase-paper-lambda"] = loop("broyden", False, 0.05)
    rows: list[dict] = []
    wall = dict.fromkeys(configs, 0.0)
    steps = dict.fromkeys(configs, 0)
    for case in tqdm(grasp_cases(args.n, args.seed0), total=args.n, desc="servo bench",
                     file=sys.stderr):  # fmt: skip
        row: dict = {"seed": case.seed, "target": case.target_kind}
        for name, cfg in configs.items():
            t0 = time.perf_counter()
            run = run_grasp(case.scene, segment, cfg, prompt=case.prompt(), target=case.target_id)
            wall[name] += time.perf_counter() - t0
            steps[name] += run.steps
            row[name] = {
                "success": run.success and run.correct is True,
                "failure": run.failure,
                "steps": run.steps,
                "converged_at": run.converged_at,
                "final_error_px": run.final_error_px,
            }
        rows.append(row)

    print(f"{args.n} scenes seed:{args.seed0}..{args.seed0 + args.n - 1}, segmenter "
          f"{segment.name}, constraints {args.constraints}")  # fmt: skip
    for name in configs:
        ok = sum(r[name]["success"] for r in rows)
        fails = Counter(r[name]["failure"] for r in rows if not r[name]["success"])
        conv = [r[name]["converged_at"] for r in rows if r[name]["converged_at"] is not None]
        med = statistics.median(conv) if conv else float("nan")
        print(
            f"{name:30s} success {ok}/{args.n} ({100 * ok / args.n:.1f}%), converged {len(conv)}, "
            f"median steps to convergence {med:g}, failures {dict(fails) or 'none'}, "
            f"{steps[name] / wall[name]:.1f} steps/s, {100 * wall[name] / args.n:.1f} s per "
            "100 scenes"
        )
    for name in (n for n in configs if n != "analytic"):
        both = [r for r in rows if r[name]["converged_at"] and r["analytic"]["converged_at"]]
        if not both:
            continue
        mb = statistics.median(r[name]["converged_at"] for r in both)
        ma = statistics.median(r["analytic"]["converged_at"] for r in both)
        ratios = [r[name]["converged_at"] / r["analytic"]["converged_at"] for r in both]
        print(
            f"paired over {len(both)} scenes both converged on: median steps {name} {mb:g}, "
            f"analytic {ma:g}, ratio of medians {mb / ma:.2f} (median per-scene ratio "
            f"{statistics.median(ratios):.2f}, worst {max(ratios):.2f})"
        )
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "runs": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
