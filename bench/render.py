"""The sim camera's two renderers side by side: exact (every frame drawn) and cut from the baked
table plane. Prints the time per frame of each, their ratio, how far the images differ, and
how the shipped segmenter scores on each (IoU with the true mask of the prompt's object).

    python bench/render.py --scenes 40 --poses 4 [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from services.segmenter.inference import Segmenter
from services.sim.robot import SimRobot
from services.sim.scenes import load_grasp_scene
from services.world.referent import object_label
from services.world.render import render_view
from services.world.render.plane import bake_plane, view_from_plane


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    union = int((a | b).sum())
    return 1.0 if union == 0 else float((a & b).sum()) / union


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenes", type=int, default=40, help="grasp scenes seed:0.. (40)")
    p.add_argument("--poses", type=int, default=4, help="random camera poses per scene (4)")
    p.add_argument("--checkpoint", default=None, help="segmenter folder (the shipped model)")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    args = p.parse_args(argv)
    seg = Segmenter.load(args.checkpoint)
    t_exact: list[float] = []
    t_cut: list[float] = []
    t_bake: list[float] = []
    diff: list[float] = []
    labels_agree: list[float] = []
    iou_exact: list[float] = []
    iou_cut: list[float] = []
    agree: list[float] = []
    for seed in range(args.scenes):
        r = SimRobot("robot-0", load_grasp_scene(f"seed:{seed}"), video=False)
        cam, fov = r.camera, r.camera.mount.fov_deg
        t0 = time.perf_counter()
        plane = bake_plane(r.scene, cam.metres_per_pixel())
        t_bake.append(time.perf_counter() - t0)
        rng = np.random.default_rng(seed)
        ee0 = np.asarray(r.capture().ee_pose)
        objs = r.scene.objects
        for k in range(args.poses):
            pose = cam.pose(ee0 + rng.normal(0.0, [0.02, 0.02, 0.2]))
            t0 = time.perf_counter()
            exact = render_view(r.scene, pose, cam.size, fov_deg=fov)
            t_exact.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            cut = view_from_plane(plane, pose, cam.size, fov_deg=fov)
            t_cut.append(time.perf_counter() - t0)
            if cut is None:
                continue
            diff.append(float(np.abs(exact.image.astype(np.float64) - cut.image).mean()))
            labels_agree.append(float((exact.labels == cut.labels).mean()))
            obj = objs[k % len(objs)]
            gt = exact.object_masks[obj.id]
            if gt.sum() < 30:
                continue
            pe, pc = seg.predict([exact.image, cut.image], f"the {object_label(obj)}")
            iou_exact.append(_iou(pe > 0.5, gt))
            iou_cut.append(_iou(pc > 0.5, gt))
            agree.append(_iou(pe > 0.5, pc > 0.5))
    out = {
        "frames": len(t_exact),
        "exact_ms_p50": round(float(np.median(t_exact)) * 1e3, 3),
        "cut_ms_p50": round(float(np.median(t_cut)) * 1e3, 3),
        "speedup": round(float(np.median(t_exact) / np.median(t_cut)), 2),
        "bake_ms_p50": round(float(np.median(t_bake)) * 1e3, 1),
        "image_mean_abs_diff_255": round(float(np.mean(diff)), 3),
        "labels_agree_min": round(float(np.min(labels_agree)), 4),
        "prompts": len(agree),
        "model_iou_exact": round(float(np.mean(iou_exact)), 4),
        "model_iou_cut": round(float(np.mean(iou_cut)), 4),
        "model_masks_agree_iou_median": round(float(np.median(agree)), 4),
        "model_masks_agree_iou_mean": round(float(np.mean(agree)), 4),
    }
    text = (
        f"{out['frames']} frames: exact {out['exact_ms_p50']} ms, cut {out['cut_ms_p50']} ms "
        f"({out['speedup']}x; bake {out['bake_ms_p50']} ms once per arrangement); image "
        f"|diff| {out['image_mean_abs_diff_255']}/255, labels agree >= {out['labels_agree_min']}\n"
        f"segmenter on {out['prompts']} prompts: IoU with the truth {out['model_iou_exact']} "
        f"(exact) vs {out['model_iou_cut']} (cut); the two masks agree at IoU "
        f"{out['model_masks_agree_iou_median']} median, {out['model_masks_agree_iou_mean']} mean"
    )
    print(text, file=sys.stderr if args.json else sys.stdout)
    if args.json:
        print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
