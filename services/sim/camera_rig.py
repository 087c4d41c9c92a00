"""The eye-in-hand camera: where it is mounted on the gripper and what it sees (numpy + OpenCV).

The camera rides on the last link and looks down at the table. Its mount is solved, not
guessed: for a given height, field of view and tilt, the camera is placed in the gripper frame
so that the grasp point (midway between the finger pads) projects *exactly* onto the composer's
end-effector pixel, the paper's ``f1 = (W/2, 4H/5)`` (:class:`~services.composer.Heuristics`).
Image-up is the gripper's approach direction, so the fingers close along the image horizontal:
the ``par`` constraint (target's principal axis vertical in the image) then makes the fingers
close across the object's narrow side, and ``p2p`` puts the grasp point on the target's centre.

A camera translated parallel to the table sees the same rays shifted by the same vector, so
the mount offset computed once at heading 0 holds at every pose: ``camera = grasp point +
R(heading) @ offset``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from services.composer.constraints import Heuristics
from services.world.camera import (
    DEFAULT_FOV_DEG,
    MAX_TILT,
    CameraPose,
    homography,
    project,
    unproject,
)
from services.world.render import RenderEffects, View, render_view
from services.world.render.plane import PlaneCache
from services.world.scene import Scene

__all__ = ["CameraMount", "EyeInHandCamera"]


@dataclass(frozen=True)
class CameraMount:
    """How the camera sits on the gripper.

    ``height``: optical centre above the table (m); 0.30 m keeps objects at the scale the
    segmenter was trained on (its synthetic cameras fly at 0.18-0.4 m) and shows about 35 cm of
    table at 60 degrees. ``fov_deg``: horizontal field of view. ``pitch`` / ``roll``: tilt of the
    optical axis toward image-up / image-right (rad); 0 looks straight down. The in-plane offset
    from the grasp point is derived (:attr:`EyeInHandCamera.offset`), never set by hand.
    """

    height: float = 0.30
    fov_deg: float = DEFAULT_FOV_DEG
    pitch: float = 0.0
    roll: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.height) and self.height > 0):
            raise ValueError(f"CameraMount.height must be > 0 m, got {self.height}")
        if not 1.0 < self.fov_deg < 170.0:
            raise ValueError(f"CameraMount.fov_deg must be in (1, 170), got {self.fov_deg}")
        for name in ("pitch", "roll"):
            v = getattr(self, name)
            if not (math.isfinite(v) and abs(v) <= MAX_TILT):
                raise ValueError(f"CameraMount.{name} must be within +-{MAX_TILT:.3f} rad, got {v}")


class EyeInHandCamera:
    """The gripper's camera at ``size = (H, W)`` pixels (the segmenter's input resolution).

    ``noise_sigma`` adds Gaussian sensor noise (linear 0..1 image units) to every frame; frames
    are then random, so :meth:`render` needs an ``rng`` (seeded by the caller for determinism).
    """

    def __init__(
        self,
        mount: CameraMount | None = None,
        size: tuple[int, int] = (224, 224),
        heuristics: Heuristics | None = None,
        noise_sigma: float = 0.0,
        exact: bool = False,
    ) -> None:
        self.mount = mount if mount is not None else CameraMount()
        h, w = (int(v) for v in size)
        if h < 16 or w < 16:
            raise ValueError(f"camera size must be at least 16 x 16 pixels, got {size}")
        self.size = (h, w)
        self.heuristics = heuristics if heuristics is not None else Heuristics()
        if not (math.isfinite(noise_sigma) and noise_sigma >= 0):
            raise ValueError(f"noise_sigma must be >= 0, got {noise_sigma}")
        self.noise_sigma = float(noise_sigma)
        self.effects = RenderEffects(noise_sigma=self.noise_sigma) if noise_sigma > 0 else None
        # Where the grasp point must appear, and the table point that pixel sees from a camera
        # at the origin with heading 0: the camera sits at minus that point (gripper frame).
        self.grasp_pixel = self.heuristics.ee_point_px(self.size)
        m = self.mount
        origin = CameraPose(0.0, 0.0, 0.0, m.height, m.roll, m.pitch)
        seen = unproject(homography(origin, self.size, fov_deg=m.fov_deg), self.grasp_pixel[None])
        self.offset: NDArray[np.float64] = -seen[0]
        """Camera (x, y) relative to the grasp point in the gripper frame (x along the approach
        axis, y toward the left finger), metres."""
        self.planes: PlaneCache | None = None
        """Straight-down frames are cut from the table plane, baked once per arrangement of
        the objects (:mod:`services.world.render.plane`): about 1 ms a frame instead of 7-15.
        ``exact=True`` (``--exact-render``), or a tilted mount, draws every frame."""
        if not exact and m.pitch == 0.0 and m.roll == 0.0:
            self.planes = PlaneCache(self.metres_per_pixel())
        self._exact_renders = 0

    def render_counts(self) -> tuple[int, int, int]:
        """Frames (cut from the plane, rendered exactly) and bakes so far."""
        p = self.planes
        if p is None:
            return (0, self._exact_renders, 0)
        return (p.hits, p.exact, p.bakes)

    def prime(self, scene: Scene) -> None:
        """Bake ``scene``'s plane now (an episode's start), so its first frame is a cut-out."""
        if self.planes is not None:
            self.planes.prime(scene)

    def pose(self, ee_pose: Sequence[float] | NDArray[np.float64]) -> CameraPose:
        """The camera pose for a grasp-point pose ``(x, y, heading)``."""
        x, y, h = (float(v) for v in ee_pose[:3])
        c, s = math.cos(h), math.sin(h)
        ox, oy = self.offset
        m = self.mount
        return CameraPose(x + c * ox - s * oy, y + s * ox + c * oy, h, m.height, m.roll, m.pitch)

    def homography(self, ee_pose: Sequence[float] | NDArray[np.float64]) -> NDArray[np.float64]:
        """Table points (x, y, 1) -> homogeneous pixels, for the camera at ``ee_pose``."""
        return homography(self.pose(ee_pose), self.size, fov_deg=self.mount.fov_deg)

    def project(self, ee_pose: Sequence[float] | NDArray[np.float64], pts: ArrayLike) -> NDArray:
        """Table points (N, 2) to pixels (N, 2)."""
        return project(self.homography(ee_pose), np.asarray(pts, dtype=np.float64).reshape(-1, 2))

    def footprint(self, ee_pose: Sequence[float] | NDArray[np.float64]) -> NDArray[np.float64]:
        """(4, 2) table points seen at the image corners (top-left, clockwise)."""
        h, w = self.size
        corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]])
        return unproject(self.homography(ee_pose), corners)

    def metres_per_pixel(self) -> float:
        """Ground sampling at the principal point (straight-down camera)."""
        w = self.size[1]
        f = (w / 2.0) / math.tan(math.radians(self.mount.fov_deg) / 2.0)
        return self.mount.height / f

    def render(
        self,
        scene: Scene,
        ee_pose: Sequence[float] | NDArray[np.float64],
        rng: np.random.Generator | None = None,
    ) -> View:
        """What the camera sees with the gripper at ``ee_pose``: image + visible masks."""
        if self.effects is not None and rng is None:
            raise ValueError("a noisy camera needs rng=np.random.default_rng(seed) to render")
        draw = render_view if self.planes is None else self.planes.render
        if self.planes is None:
            self._exact_renders += 1
        pose = self.pose(ee_pose)
        return draw(
            scene, pose, self.size, fov_deg=self.mount.fov_deg, effects=self.effects, rng=rng
        )
