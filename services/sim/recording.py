"""Pictures of a grasp run: the video (camera view with mask and constraints beside a top view
of the table with the arm) and the error plot.

The top view renders the same scene with the world's renderer from a fixed camera high above
the table, then draws the arm from the physics snapshot: links as bars of their real width,
the finger pads and palm, and the eye-in-hand camera's footprint on the table. Heavy imports
(imageio, matplotlib) happen only when a file is written.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from services.composer.overlay import draw_overlay
from services.sim.episode import Frame, GraspRun
from services.world.camera import CameraPose, homography, project
from services.world.render import render_view
from services.world.scene import Scene, Table

__all__ = ["TopView", "VideoRecorder", "compose_frame", "plot_errors"]

PANEL_H = 336
LINK = (70, 70, 78)
JOINT = (235, 235, 235)
FINGER = (40, 40, 44)
CAMERA = (0, 200, 255)
TARGET = (255, 60, 200)


class TopView:
    """The whole table and the arm's base from above, ``height`` pixels tall."""

    def __init__(self, table: Table, base_y: float = -0.08, height: int = PANEL_H) -> None:
        x0, x1 = -0.03, table.width + 0.03
        y0, y1 = base_y - 0.08, table.depth + 0.03
        width = int(16 * math.ceil(height * (x1 - x0) / (y1 - y0) / 16))
        self.size = (int(height), width)
        self.mpp = max((y1 - y0) / height, (x1 - x0) / width)
        self.camera = CameraPose((x0 + x1) / 2, (y0 + y1) / 2, math.pi / 2, 1.5)
        self.hmat = homography(self.camera, self.size, metres_per_pixel=self.mpp)
        self._cache: tuple[Any, NDArray[np.uint8]] | None = None

    def px(self, pts: Any) -> NDArray[np.int32]:
        return np.round(project(self.hmat, np.asarray(pts, float).reshape(-1, 2))).astype(np.int32)

    def _table(self, scene: Scene) -> NDArray[np.uint8]:
        key = tuple((o.id, o.x, o.y, o.theta) for o in scene.objects)
        if self._cache is None or self._cache[0] != key:
            img = render_view(scene, self.camera, self.size, metres_per_pixel=self.mpp).image
            self._cache = (key, img)
        return self._cache[1].copy()

    def draw(
        self,
        scene: Scene,
        state: dict[str, Any],
        footprint: NDArray[np.float64] | None = None,
        referent_id: int | None = None,
    ) -> NDArray[np.uint8]:
        img = self._table(scene)
        known = {o.id for o in scene.objects}
        if referent_id is not None and referent_id in known:
            obj = scene.object(referent_id)
            cv2.drawMarker(img, tuple(self.px([obj.x, obj.y])[0]), TARGET, cv2.MARKER_TILTED_CROSS,
                           14, 2, cv2.LINE_AA)  # fmt: skip
        if footprint is not None:
            cv2.polylines(img, [self.px(footprint)], True, CAMERA, 1, cv2.LINE_AA)
        joints = self.px(state["joint_positions"])
        widths = state["link_widths"]
        for i in range(3):
            t = max(2, int(round(widths[i] / self.mpp)))
            a, b = tuple(joints[i]), tuple(joints[i + 1] if i < 2 else joints[3])
            cv2.line(img, a, b, LINK, t, cv2.LINE_AA)
        grip = state["gripper"]
        cv2.fillPoly(img, [self.px(grip["palm"])], LINK, cv2.LINE_AA)
        for finger in grip["fingers"]:
            colour = (230, 120, 40) if grip["lowered"] else FINGER
            cv2.fillPoly(img, [self.px(finger)], colour, cv2.LINE_AA)
        for p in joints[:3]:
            cv2.circle(img, tuple(p), 3, JOINT, -1, cv2.LINE_AA)
        cv2.circle(img, tuple(joints[3]), 2, TARGET, -1, cv2.LINE_AA)
        return img


def _camera_panel(frame: Frame, height: int) -> NDArray[np.uint8]:
    img = frame.view.image
    if frame.composition is not None:
        img = draw_overlay(
            img, frame.prob, frame.composition, show_text=True, prompt=frame.prompt or None
        )
    scale = height / img.shape[0]
    out = cv2.resize(
        img, (int(round(img.shape[1] * scale)), height), interpolation=cv2.INTER_LINEAR
    )
    return np.ascontiguousarray(out)


def compose_frame(frame: Frame, top: TopView) -> NDArray[np.uint8]:
    """One video frame: the camera panel (left) beside the top view (right), with a caption."""
    h = top.size[0]
    left = _camera_panel(frame, h)
    right = top.draw(frame.scene, frame.physics_state, frame.camera_footprint, frame.referent_id)
    img = np.concatenate([left, right], axis=1)
    cv2.putText(img, frame.title, (left.shape[1] + 6, h - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                (255, 255, 255), 1, cv2.LINE_AA)  # fmt: skip
    pad = (-img.shape[1]) % 16
    if pad:
        img = np.pad(img, ((0, 0), (0, pad), (0, 0)))
    return img


class VideoRecorder:
    """A :class:`~services.sim.loop.FrameSink` writing an mp4 (H.264 through imageio-ffmpeg)."""

    def __init__(self, path: str | Path, fps: float = 4.0, height: int = PANEL_H) -> None:
        import imageio.v2 as imageio

        self.path = Path(path)
        if self.path.suffix.lower() != ".mp4":
            raise ValueError(f"video path must end in .mp4, got {self.path}")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.height = int(height)
        self._top: TopView | None = None
        self._writer = imageio.get_writer(
            str(self.path), fps=fps, codec="libx264", macro_block_size=16, ffmpeg_log_level="error"
        )
        self.frames = 0

    def add(self, frame: Frame) -> None:
        if self._top is None:
            self._top = TopView(frame.scene.table, height=self.height)
        self._writer.append_data(compose_frame(frame, self._top))
        self.frames += 1

    def close(self) -> None:
        self._writer.close()

    def __enter__(self) -> VideoRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def plot_errors(run: GraspRun, path: str | Path) -> Path:
    """Error per step: pixel components (and |e| px) above, par in degrees below, with the
    controller's state changes marked; written with matplotlib's Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    steps = [r.step for r in run.records]
    labels = run.records[0].labels if run.records else ()
    has_par = "par" in labels
    fig, axes = plt.subplots(
        2 if has_par else 1, 1, figsize=(7, 5 if has_par else 3.2), sharex=True
    )
    axes = np.atleast_1d(axes)
    ax = axes[0]
    for i, label in enumerate(labels):
        if label == "par":
            continue
        ys = [r.raw[i] if r.raw is not None else np.nan for r in run.records]
        ax.plot(steps, ys, marker=".", label=f"{label} (px)")
    ax.plot(
        steps,
        [r.error_px if r.error_px is not None else np.nan for r in run.records],
        "k--",
        lw=1,
        label="|pixel error|",
    )
    ax.axhline(0, color="grey", lw=0.5)
    ax.set_ylabel("pixels")
    ax.legend(loc="upper right", fontsize=8)
    if has_par:
        axes[1].plot(
            steps,
            [r.par_deg if r.par_deg is not None else np.nan for r in run.records],
            color="tab:purple",
            marker=".",
            label="par (deg)",
        )
        axes[1].axhline(0, color="grey", lw=0.5)
        axes[1].set_ylabel("degrees")
        axes[1].legend(loc="upper right", fontsize=8)
    for change in run.states:
        if change["state"] in ("probing", "servoing", "converged", "target_lost", "failed"):
            for a in axes:
                a.axvline(change["step"], color="tab:red", lw=0.6, alpha=0.6)
            axes[0].annotate(
                change["state"], (change["step"], 1.0), xycoords=("data", "axes fraction"),
                fontsize=7, rotation=90, va="top", ha="right", color="tab:red",
            )  # fmt: skip
    axes[-1].set_xlabel("control step")
    status = "success" if run.success else f"failed: {run.failure}"
    if run.verdict.correct is not None:
        status += ", correct object" if run.verdict.correct else ", wrong object"
    prompt = run.prompt if len(run.prompt) <= 60 else run.prompt[:57] + "..."
    axes[0].set_title(f"{prompt!r} via {run.controller} / {run.segmenter}: {status}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
