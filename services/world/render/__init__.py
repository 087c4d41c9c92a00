"""Render what a top-down camera sees of a scene, with exact visible object and part masks.

Objects are rasterised straight into camera pixels: each part's polygons go through
``homography @ object_transform``, the cached albedo sprite is warped by the same map, and
shading (a height field from the distance to each part's edge, lit by the scene's light turned
into the camera frame), drop shadows and anti-aliased edges are computed per frame on the
object's pixel window only. Objects are drawn in scene order, and the label image records the
last part drawn at each pixel, so masks are visibility-aware: an occluded part of an object is not
in its mask, and occluders drawn by the randomiser cut masks too.

Everything random comes from the ``rng`` argument; the same scene, camera and seed give the same
image bit for bit.

The package is split along its seams: :mod:`~services.world.render.raster` draws the table and
the objects, :mod:`~services.world.render.effects` holds the randomised image effects, and this
module assembles a view (lighting context, object order, labels) and samples training frames.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np

from services.world.camera import (
    DEFAULT_FOV_DEG,
    CameraPose,
    focal_px,
    homography,
    project,
    rotation,
    unproject,
)
from services.world.render.effects import RenderEffects, _clutter, _occluders, _post, _to_uint8
from services.world.render.raster import _Ctx, _draw_object, _illumination, _table_image
from services.world.scene import Scene, sample_scene
from services.world.shapes import get_geometry

__all__ = [
    "CameraPose",
    "RenderEffects",
    "View",
    "render_view",
    "render_sample",
    "sample_camera",
    "project",
    "unproject",
    "homography",
]


@dataclass(frozen=True, eq=False)
class View:
    """One rendered frame and what is where in it.

    ``labels[v, u]`` is 0 for background (table, clutter, occluders) or k >= 1 for the part
    ``parts[k - 1] = (object_id, part_name)`` seen there. ``object_masks`` and ``part_masks`` are
    the visible masks (bool HxW) of every scene object and part, empty when not visible.
    """

    image: np.ndarray
    labels: np.ndarray
    parts: tuple[tuple[int, str], ...]
    object_ids: tuple[int, ...]
    camera: CameraPose
    metres_per_pixel: float
    homography: np.ndarray

    @cached_property
    def _counts(self) -> np.ndarray:
        return np.bincount(self.labels.ravel(), minlength=len(self.parts) + 1)

    @cached_property
    def object_masks(self) -> dict[int, np.ndarray]:
        lut = np.zeros(len(self.parts) + 1, np.int32)
        index = {oid: i + 1 for i, oid in enumerate(self.object_ids)}
        for k, (oid, _) in enumerate(self.parts):
            lut[k + 1] = index[oid]
        omap = lut[self.labels]
        return {oid: omap == i for oid, i in index.items()}

    @cached_property
    def part_masks(self) -> dict[tuple[int, str], np.ndarray]:
        return {p: self.labels == k + 1 for k, p in enumerate(self.parts)}

    def part_pixels(self) -> dict[tuple[int, str], int]:
        """Visible pixel count of every part."""
        return {p: int(self._counts[k + 1]) for k, p in enumerate(self.parts)}

    def visible_pixels(self) -> dict[int, int]:
        """Visible pixel count of every scene object (0 when out of view or covered)."""
        out = dict.fromkeys(self.object_ids, 0)
        for (oid, _), n in self.part_pixels().items():
            out[oid] += n
        return out

    def visible_ids(self, min_pixels: int = 1) -> list[int]:
        return [oid for oid, n in self.visible_pixels().items() if n >= min_pixels]


def _check_size(size: tuple[int, int]) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in size)
    except (TypeError, ValueError):
        raise ValueError(f"size must be (H, W), got {size!r}") from None
    if not (8 <= h <= 4096 and 8 <= w <= 4096):
        raise ValueError(f"size must be (H, W) with 8..4096 pixels each, got {size}")
    return h, w


def render_view(
    scene: Scene,
    camera: CameraPose,
    size: tuple[int, int] = (224, 224),
    *,
    metres_per_pixel: float | None = None,
    fov_deg: float = DEFAULT_FOV_DEG,
    effects: RenderEffects | None = None,
    rng: np.random.Generator | None = None,
) -> View:
    """Render ``scene`` as seen by ``camera`` into an (H, W) RGB image with visible masks.

    The scale comes from ``metres_per_pixel`` (at the principal point) if given, else from
    ``camera.height`` and the horizontal ``fov_deg``. ``effects`` (randomisation) needs ``rng``
    when it has noise, clutter or occluders; without effects the render is a pure function of
    the scene and the camera.
    """
    h, w = _check_size(size)
    if effects is not None and effects.needs_rng and rng is None:
        raise ValueError(
            "these RenderEffects are random (noise, clutter or occluders): pass "
            "rng=np.random.default_rng(seed)"
        )
    lit = render_linear(
        scene,
        camera,
        (h, w),
        metres_per_pixel=metres_per_pixel,
        fov_deg=fov_deg,
        effects=effects,
        rng=rng,
    )
    return finish_view(lit, scene, camera, effects, rng)


@dataclass(frozen=True, eq=False)
class LinearView:
    """A view before its image effects: linear float32 RGB, labels, and where it was taken."""

    image: np.ndarray
    labels: np.ndarray
    parts: tuple[tuple[int, str], ...]
    homography: np.ndarray
    metres_per_pixel: float


def render_linear(
    scene: Scene,
    camera: CameraPose,
    size: tuple[int, int],
    *,
    metres_per_pixel: float | None = None,
    fov_deg: float = DEFAULT_FOV_DEG,
    effects: RenderEffects | None = None,
    rng: np.random.Generator | None = None,
) -> LinearView:
    """The lit scene in camera pixels (clutter and occluders included), before the image
    effects that :func:`finish_view` applies: the part a baked plane can share between cameras
    (:mod:`services.world.render.plane`)."""
    h, w = _check_size(size)
    hm = homography(camera, (h, w), metres_per_pixel, fov_deg)
    f = focal_px(camera, (h, w), metres_per_pixel, fov_deg)
    mpp = camera.height / f
    lt = scene.lighting
    rt = rotation(camera).T
    lc = rt @ lt.direction()
    light = np.array([lc[0], lc[1], -lc[2]])
    light[2] = max(light[2], 0.05)
    light /= np.linalg.norm(light)
    half = light + np.array([0.0, 0.0, 1.0])
    half /= np.linalg.norm(half)
    flat = lt.ambient + (1 - lt.ambient) * lt.intensity
    shadow_scale = effects.shadow_scale if effects is not None else 1.0
    tan_el = math.tan(lt.elevation)
    c = _Ctx(
        hm=hm,
        size=(h, w),
        mpp=mpp,
        light=light,
        half=half,
        flat=flat,
        ambient=lt.ambient,
        intensity=lt.intensity,
        light_rgb=np.ones(3, np.float32),
        shadow=float(np.clip(lt.shadow * shadow_scale, 0, 1)),
        shadow_dir=-np.array([math.cos(lt.azimuth), math.sin(lt.azimuth)]) / max(tan_el, 0.05),
        tan_el=tan_el,
    )
    img = _table_image(scene, c)
    labels = np.zeros((h, w), np.int16)
    if effects is not None and effects.clutter:
        _clutter(img, effects.clutter, rng, mpp, flat)  # type: ignore[arg-type]
    parts: list[tuple[int, str]] = []
    for obj in scene.objects:
        geom = get_geometry(obj.kind, obj.colour, obj.variant)
        base = len(parts)
        parts.extend((obj.id, p.name) for p in geom.parts)
        _draw_object(img, labels, geom, obj, base, c)
    if effects is not None and effects.occluders:
        _occluders(img, labels, effects.occluders, rng)  # type: ignore[arg-type]
    img *= _illumination(scene, c)
    return LinearView(img, labels, tuple(parts), hm, mpp)


def _view(image: np.ndarray, lit: LinearView, scene: Scene, camera: CameraPose) -> View:
    return View(
        image=image,
        labels=lit.labels,
        parts=lit.parts,
        object_ids=tuple(o.id for o in scene.objects),
        camera=camera,
        metres_per_pixel=lit.metres_per_pixel,
        homography=lit.homography,
    )


def finish_view(
    lit: LinearView,
    scene: Scene,
    camera: CameraPose,
    effects: RenderEffects | None = None,
    rng: np.random.Generator | None = None,
) -> View:
    """Apply the image effects (white balance ... sensor noise, JPEG) and quantise to uint8.
    ``lit.image`` is consumed (the effects work in place). A uint8 image without effects is
    already final (a cut from a quantised plane) and is passed through."""
    img = lit.image
    if effects is None and img.dtype == np.uint8:
        return _view(img, lit, scene, camera)
    if effects is not None:
        img = _post(img, effects, rng)
    image = _to_uint8(img)
    if effects is not None and effects.jpeg_quality:
        ok, buf = cv2.imencode(
            ".jpg", image[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, effects.jpeg_quality]
        )
        if ok:
            image = np.ascontiguousarray(cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1])
    return _view(image, lit, scene, camera)


def sample_camera(
    rng: np.random.Generator,
    scene: Scene,
    *,
    target: int | None = None,
    height: tuple[float, float] = (0.18, 0.4),
    max_tilt_deg: float = 8.0,
) -> CameraPose:
    """A camera over (near) one object, at a random heading, height and small tilt."""
    if not scene.objects:
        return CameraPose(scene.table.width / 2, scene.table.depth / 2)
    obj = (
        scene.object(target)
        if target is not None
        else scene.objects[int(rng.integers(len(scene.objects)))]
    )
    hgt = float(rng.uniform(*height))
    spread = 0.25 * hgt
    # Keep most of the view on the table: the floor shows at times, not in every frame.
    half = hgt * math.tan(math.radians(DEFAULT_FOV_DEG) / 2)
    mx, my = min(half, scene.table.width / 2), min(half, scene.table.depth / 2)
    x = float(np.clip(obj.x + rng.normal(0, spread), mx, scene.table.width - mx))
    y = float(np.clip(obj.y + rng.normal(0, spread), my, scene.table.depth - my))
    tilt = math.radians(max_tilt_deg)
    return CameraPose(
        x=x,
        y=y,
        heading=float(rng.uniform(-math.pi, math.pi)),
        height=hgt,
        roll=float(np.clip(rng.normal(0, tilt / 2), -tilt, tilt)),
        pitch=float(np.clip(rng.normal(0, tilt / 2), -tilt, tilt)),
    )


def render_sample(
    rng: np.random.Generator,
    size: tuple[int, int] = (224, 224),
    *,
    n_objects: tuple[int, int] = (3, 7),
    kinds: list[str] | None = None,
    effects_strength: float = 1.0,
) -> tuple[View, Scene, CameraPose]:
    """A random training frame: a random scene, a camera looking at part of it, randomised."""
    scene = sample_scene(rng, n_objects, kinds)
    camera = sample_camera(rng, scene)
    effects = RenderEffects.sample(rng, effects_strength)
    view = render_view(scene, camera, size, effects=effects, rng=rng)
    return view, scene, camera
