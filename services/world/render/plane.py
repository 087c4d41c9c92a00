"""A scene baked once onto the table plane, and the straight-down views cut out of it.

Everything the rasteriser draws lies on the table plane and is lit by a light fixed in the
table frame, so two straight-down cameras at the same ground scale see the same plane image,
only turned and shifted: the lighting, shadows, sprites' mip levels and edge widths depend on
the scale, not on where the camera is or which way it faces (:func:`render_linear`). A camera
that renders every frame (the sim's eye-in-hand camera, at 30 Hz per robot) can therefore
render the whole table once per arrangement of the objects (:func:`bake_plane`) and warp that
for each pose (:func:`view_from_plane`): one affine warp of the image and one of the labels,
instead of drawing every object again.

The cut-out differs from :func:`~services.world.render.render_view` only by the resampling of
the warp (bilinear for the image, nearest for the labels), which ``tests/test_plane_render.py``
bounds. Tilted cameras and cameras at another scale are not straight-down warps of the plane:
:func:`view_from_plane` returns ``None`` for them, and for a view that reaches past the baked
area, and the caller renders exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np

from services.world.camera import DEFAULT_FOV_DEG, CameraPose, focal_px, homography
from services.world.render import (
    LinearView,
    RenderEffects,
    View,
    finish_view,
    render_linear,
    render_view,
)
from services.world.render.effects import _to_uint8
from services.world.scene import Scene

__all__ = ["BakedPlane", "PlaneCache", "bake_plane", "plane_compatible", "view_from_plane"]

_MAX_SIDE = 4096
"""The rasteriser's largest image side (``render_view``'s size check)."""


@dataclass(frozen=True, eq=False)
class BakedPlane:
    """The lit table plane at one ground scale (``metres_per_pixel``), before image effects.

    ``homography`` maps table points to the plane image's pixels; ``scene`` is the arrangement
    it shows (a view of any other arrangement must not be cut from it).
    """

    lit: LinearView
    scene: Scene
    metres_per_pixel: float

    @property
    def homography(self) -> np.ndarray:
        return self.lit.homography

    @cached_property
    def image_u8(self) -> np.ndarray:
        """The plane quantised once: a camera without image effects warps these bytes, a
        third of the float image's, and skips the per-frame quantisation."""
        return _to_uint8(self.lit.image)


def bake_plane(scene: Scene, metres_per_pixel: float, margin: float = 0.3) -> BakedPlane:
    """Render ``scene``'s table and ``margin`` metres of floor around it, straight down.

    The plane camera faces heading ``pi / 2`` (the table as a map); its height does not matter
    for a straight-down view, only the scale does (``render_linear`` lights by direction and
    draws shadows and edges in metres per pixel).
    """
    if not (math.isfinite(metres_per_pixel) and metres_per_pixel > 0):
        raise ValueError(f"metres_per_pixel must be > 0, got {metres_per_pixel}")
    if not (math.isfinite(margin) and margin >= 0):
        raise ValueError(f"margin must be >= 0 m, got {margin}")
    t = scene.table
    w = int(math.ceil((t.width + 2 * margin) / metres_per_pixel)) + 1
    h = int(math.ceil((t.depth + 2 * margin) / metres_per_pixel)) + 1
    if max(w, h) > _MAX_SIDE:
        raise ValueError(
            f"a {t.width} x {t.depth} m table with {margin} m of margin at {metres_per_pixel} m "
            f"per pixel needs a {w} x {h} plane image, over {_MAX_SIDE} pixels a side"
        )
    cam = CameraPose(t.width / 2, t.depth / 2, math.pi / 2, 1.0)
    lit = render_linear(scene, cam, (h, w), metres_per_pixel=metres_per_pixel)
    return BakedPlane(lit=lit, scene=scene, metres_per_pixel=float(metres_per_pixel))


def plane_compatible(
    camera: CameraPose, size: tuple[int, int], fov_deg: float, metres_per_pixel: float
) -> bool:
    """Whether ``camera`` sees a rigid warp of a plane baked at ``metres_per_pixel``:
    straight down, at that ground scale (to 1e-9 relative)."""
    if camera.pitch != 0.0 or camera.roll != 0.0:
        return False
    return abs(_ground_scale(camera, size, fov_deg) - metres_per_pixel) <= 1e-9 * metres_per_pixel


def _ground_scale(camera: CameraPose, size: tuple[int, int], fov_deg: float) -> float:
    """Metres per pixel at the principal point, as ``render_linear`` derives it."""
    return camera.height / focal_px(camera, size, None, fov_deg)


def view_from_plane(
    plane: BakedPlane,
    camera: CameraPose,
    size: tuple[int, int],
    *,
    fov_deg: float = DEFAULT_FOV_DEG,
    effects: RenderEffects | None = None,
    rng: np.random.Generator | None = None,
) -> View | None:
    """What ``camera`` sees of the baked plane, or ``None`` when it cannot be cut from it.

    ``None`` when the camera is tilted or at another scale, when ``effects`` draw clutter or
    occluders (they are placed in camera pixels), and when any pixel of the view lies outside
    the baked area.
    """
    h, w = size
    if not plane_compatible(camera, (h, w), fov_deg, plane.metres_per_pixel):
        return None
    if effects is not None and (effects.clutter or effects.occluders or effects.shadow_scale != 1):
        return None
    hm = homography(camera, (h, w), None, fov_deg)
    # Camera pixels -> plane pixels: an isometry for a straight-down camera at the same scale.
    a = plane.homography @ np.linalg.inv(hm)
    a /= a[2, 2]
    corners = np.array([[0, 0, 1], [w - 1, 0, 1], [w - 1, h - 1, 1], [0, h - 1, 1]], float).T
    pc = a @ corners
    ph, pw = plane.lit.labels.shape
    if pc[0].min() < 0 or pc[1].min() < 0 or pc[0].max() > pw - 1 or pc[1].max() > ph - 1:
        return None
    m = np.ascontiguousarray(a[:2])
    flags = cv2.WARP_INVERSE_MAP
    src = plane.image_u8 if effects is None else plane.lit.image
    img = cv2.warpAffine(
        src, m, (w, h), flags=cv2.INTER_LINEAR | flags, borderMode=cv2.BORDER_REPLICATE
    )
    labels = cv2.warpAffine(
        plane.lit.labels,
        m,
        (w, h),
        flags=cv2.INTER_NEAREST | flags,
        borderMode=cv2.BORDER_REPLICATE,
    )
    lit = LinearView(img, labels, plane.lit.parts, hm, _ground_scale(camera, (h, w), fov_deg))
    return finish_view(lit, plane.scene, camera, effects, rng)


class PlaneCache:
    """One camera's baked plane: cut views from it while the objects stay where they were.

    A scene that differs from the baked one is rendered exactly; once the same scene has been
    asked for ``settle`` times in a row (the objects came to rest), it is baked anew. So a push
    or a carry costs exact renders while things move, and one bake (about 30 ms for a 0.9 x
    0.6 m table, ``bench/render.py``) when they stop, never a bake per frame. ``hits``,
    ``exact`` and ``bakes`` count what happened.
    """

    def __init__(self, metres_per_pixel: float, settle: int = 3, margin: float = 0.3) -> None:
        if settle < 1:
            raise ValueError(f"settle must be >= 1, got {settle}")
        self.metres_per_pixel = float(metres_per_pixel)
        self.settle = int(settle)
        self.margin = float(margin)
        self.plane: BakedPlane | None = None
        self._last: Scene | None = None
        self._still = 0
        self._unbakeable: object = None
        self.hits = 0
        self.exact = 0
        self.bakes = 0

    def prime(self, scene: Scene) -> None:
        """Bake ``scene`` now unless it is the baked one (an episode's start, before its first
        frame is due)."""
        if self._holds(scene) or scene.table == self._unbakeable:
            return
        try:
            self.plane = bake_plane(scene, self.metres_per_pixel, self.margin)
        except ValueError:
            # A table too big for one plane image at this scale: render it exactly.
            self.plane, self._unbakeable = None, scene.table
            return
        self.bakes += 1
        self._last, self._still = scene, self.settle

    def _holds(self, scene: Scene) -> bool:
        p = self.plane
        return p is not None and (p.scene is scene or p.scene == scene)

    def render(
        self,
        scene: Scene,
        camera: CameraPose,
        size: tuple[int, int],
        *,
        fov_deg: float = DEFAULT_FOV_DEG,
        effects: RenderEffects | None = None,
        rng: np.random.Generator | None = None,
    ) -> View:
        """The view of ``scene`` from ``camera``: cut from the plane when it can be, else exact."""
        if not self._holds(scene):
            same = self._last is not None and (self._last is scene or self._last == scene)
            self._still = self._still + 1 if same else 1
            self._last = scene
            if self._still >= self.settle and plane_compatible(
                camera, size, fov_deg, self.metres_per_pixel
            ):
                self.prime(scene)
        if self._holds(scene):
            view = view_from_plane(
                self.plane, camera, size, fov_deg=fov_deg, effects=effects, rng=rng
            )  # type: ignore[arg-type]
            if view is not None:
                self.hits += 1
                return view
        self.exact += 1
        return render_view(scene, camera, size, fov_deg=fov_deg, effects=effects, rng=rng)
