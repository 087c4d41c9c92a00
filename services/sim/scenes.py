"""Grasp scenes: the paper's robot objects on the table plus the arm's start pose.

A grasp scene is a world :class:`~services.world.Scene` (what the camera renders) plus the
initial joint angles. It comes from ``seed:S`` (random, reproducible) or from a JSON file::

    {"objects": [{"kind": "banana", "colour": "yellow", "pose": [0.45, 0.38, 0.3]},
                 {"id": 7, "kind": "marker", "colour": "red", "x": 0.3, "y": 0.2}],
     "q0": [0.2, -1.1, 0.4],        # optional: sampled with the target in view if absent
     "seed": 0,                     # optional: seeds the start pose and the sensor noise
     "table": {...}, "lighting": {...}}   # optional, as in the world's scene JSON

Objects take ``pose: [x, y, theta]`` or ``x``, ``y``, ``theta``; ``id`` defaults to the list
index and ``scale`` / ``variant`` as in the world's scene JSON. Everything is validated with a
:class:`~services.world.SceneError` that names the field and the fix, including objects
that overlap (physics cannot start from interpenetration) and joint angles beyond the limits.

A seed scene holds 3-6 distinct kinds of the paper's robot objects (apple, pepper, lemon,
carrot, banana, tennis ball, umbrella, marker), each sized within its catalogue range but no
wider than the open gripper allows (85 mm minus 5 mm to spare each side: the catalogue's
biggest apples and peppers would not fit a Robotiq 2F-85 either), placed without overlap, at
least 5 cm apart (the fingers need room beside the target) and where the arm can reach them
with the fingers across their narrow side. The start pose is drawn per target: the target
wholly in the camera's view at a random place and a random relative heading (within 50
degrees of a grasp heading), so servoing starts with the target seen, as in the paper's runs.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from services.sim.arm import ArmGeometry, IKError, inverse_kinematics, wrap_angle
from services.sim.camera_rig import EyeInHandCamera
from services.sim.image_model import polygon_moments
from services.world.camera import unproject
from services.world.catalogue import KINDS, ROBOT_KINDS
from services.world.scene import (
    Scene,
    SceneError,
    SceneObject,
    sample_lighting,
    sample_table,
    scene_from_dict,
    scene_to_dict,
)
from services.world.shapes import N_VARIANTS, get_geometry

__all__ = [
    "MASSES",
    "GraspScene",
    "TargetError",
    "grasp_headings",
    "grasp_scene_from_json",
    "grasp_width",
    "hull",
    "load_grasp_scene",
    "object_axis",
    "sample_grasp_scene",
    "sample_view_pose",
    "in_view",
    "visible_ids",
]

#: Typical masses (kg); anything not listed weighs 0.15 kg.
MASSES: dict[str, float] = {
    "apple": 0.18,
    "pepper": 0.16,
    "lemon": 0.1,
    "carrot": 0.07,
    "banana": 0.12,
    "tennis_ball": 0.058,
    "umbrella": 0.35,
    "marker": 0.015,
}
GRASP_CLEARANCE = 0.005
"""Room (m) to spare each side between an object's width and the open gripper."""
OBJECT_GAP = 0.05
"""Minimum gap (m) between seed-scene objects' outlines: a finger is 12 mm thick and the open
fingers stand up to 34 mm beside a narrow target."""
JOINT_MARGIN = 0.1
"""Grasp poses keep this far (rad) from every joint limit."""
VIEW_JOINT_MARGIN = 0.3
"""Start views keep this far (rad) from every joint limit: the servo's path must not pin a
joint on its way to the grasp."""


class TargetError(SceneError):
    """The requested target is not in the scene (or not uniquely)."""


# -------------------------------------------------------------------------------- geometry


@lru_cache(maxsize=512)
def _local_axis(kind: str, colour: str, variant: int) -> tuple[float, float, float]:
    """(axis angle, length, width) of the silhouette's principal axis, object frame, scale 1."""
    geom = get_geometry(kind, colour, variant)
    _, _, cov = polygon_moments(geom.silhouette)
    values, vectors = np.linalg.eigh(cov)
    major = vectors[:, 1]
    angle = math.atan2(major[1], major[0])
    fp = geom.footprint()
    along = fp @ major
    across = fp @ np.array([-major[1], major[0]])
    return angle, float(np.ptp(along)), float(np.ptp(across))


def object_axis(obj: SceneObject) -> float:
    """Table-frame angle of the object's principal (long) axis, in [-pi, pi)."""
    return wrap_angle(obj.theta + _local_axis(obj.kind, obj.colour, obj.variant % N_VARIANTS)[0])


def grasp_width(obj: SceneObject) -> float:
    """Width (m) of the object's outline across its principal axis: what the fingers span."""
    return _local_axis(obj.kind, obj.colour, obj.variant % N_VARIANTS)[2] * obj.scale


def hull(obj: SceneObject) -> NDArray[np.float64]:
    """The object's collision outline (convex hull of its silhouette) in the table frame (m)."""
    fp = get_geometry(obj.kind, obj.colour, obj.variant).footprint()
    tr = obj.transform()
    return fp @ tr[:2, :2].T + tr[:2, 2]


def grasp_headings(obj: SceneObject) -> tuple[float, float]:
    """The two gripper headings that close the fingers across the object's narrow side."""
    a = object_axis(obj)
    return a, wrap_angle(a + math.pi)


def fits_gripper(obj: SceneObject, geometry: ArmGeometry) -> bool:
    return grasp_width(obj) <= geometry.gripper.max_opening - 2 * GRASP_CLEARANCE


def _hull_distance(a: NDArray[np.float64], b: NDArray[np.float64]) -> float:
    """Distance between two convex polygons (0 when they touch or overlap)."""
    for poly in (a, b):  # separating axis test on both polygons' edge normals
        edges = np.roll(poly, -1, axis=0) - poly
        normals = np.stack([-edges[:, 1], edges[:, 0]], 1)
        pa, pb = a @ normals.T, b @ normals.T
        if np.any((pa.max(0) < pb.min(0)) | (pb.max(0) < pa.min(0))):
            break
    else:
        return 0.0

    def point_to_edges(pts: NDArray, poly: NDArray) -> float:
        s, e = poly, np.roll(poly, -1, axis=0)
        d = e - s
        t = np.clip(
            np.einsum("nkd,kd->nk", pts[:, None, :] - s[None], d) / np.sum(d * d, 1), 0.0, 1.0
        )
        closest = s[None] + t[..., None] * d[None]
        return float(np.min(np.linalg.norm(pts[:, None, :] - closest, axis=2)))

    return min(point_to_edges(a, b), point_to_edges(b, a))


def _joint_margin_ok(geometry: ArmGeometry, q: NDArray[np.float64], margin: float) -> bool:
    return bool(np.all(q >= geometry.lower + margin) and np.all(q <= geometry.upper - margin))


def _ik(geometry: ArmGeometry, pose: Sequence[float], elbow: str) -> NDArray[np.float64] | None:
    try:
        q = inverse_kinematics(geometry, pose, elbow=elbow)  # type: ignore[arg-type]
    except IKError:
        return None
    return q if _joint_margin_ok(geometry, q, JOINT_MARGIN) else None


def _outward(geometry: ArmGeometry, x: float, y: float) -> float:
    bx, by, _ = geometry.base_pose
    return math.atan2(y - by, x - bx)


def _grasp_options(obj: SceneObject, geometry: ArmGeometry) -> list[tuple[float, str]]:
    """Feasible (heading, elbow) grasps at the object's centre, the outward-pointing first."""
    out = _outward(geometry, obj.x, obj.y)
    heads = sorted(grasp_headings(obj), key=lambda h: abs(wrap_angle(h - out)))
    return [
        (h, e)
        for h in heads
        for e in ("up", "down")
        if _ik(geometry, (obj.x, obj.y, h), e) is not None
    ]


# -------------------------------------------------------------------------------- the scene


@dataclass(frozen=True)
class GraspScene:
    """A world scene, the arm's start pose (None: drawn for the target) and where it came from."""

    scene: Scene
    q0: tuple[float, float, float] | None
    source: str
    seed: int = 0

    def kinds(self) -> list[str]:
        return sorted(self.scene.kinds())

    def describe(self) -> str:
        return ", ".join(f"{o.kind} ({o.colour}, id {o.id})" for o in self.scene.objects)

    def target_id(self, kind: str) -> int:
        """The id of the one object of ``kind``; a :class:`TargetError` lists what there is."""
        if kind not in KINDS:
            alias = kind.strip().lower().replace(" ", "_").replace("-", "_")
            hint = f" (did you mean {alias!r}?)" if alias in KINDS else ""
            raise TargetError(
                f"unknown target kind {kind!r}{hint}; this scene has: {self.describe()}"
            )
        ids = [o.id for o in self.scene.objects if o.kind == kind]
        if not ids:
            raise TargetError(
                f"the scene {self.source} has no {kind!r}; it has: {self.describe()}. Pick one of "
                f"--target {' | '.join(self.kinds())}"
            )
        if len(ids) > 1:
            raise TargetError(
                f"the scene {self.source} has {len(ids)} objects of kind {kind!r} (ids {ids}): "
                "the target must be unique; give the others another kind"
            )
        return ids[0]

    def graspable_ids(self, geometry: ArmGeometry | None = None) -> list[int]:
        """Robot objects that fit the open gripper and can be reached across their narrow side."""
        g = geometry if geometry is not None else ArmGeometry()
        return [
            o.id
            for o in self.scene.objects
            if o.kind in ROBOT_KINDS and fits_gripper(o, g) and _grasp_options(o, g)
        ]

    def to_dict(self) -> dict[str, Any]:
        d = scene_to_dict(self.scene)
        if self.q0 is not None:
            d["q0"] = list(self.q0)
        d["seed"] = self.seed
        return d


def _rng_for(seed: int, *salt: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), *salt])


def _size_for_gripper(
    kind: str, colour: str, variant: int, geometry: ArmGeometry, rng: np.random.Generator
) -> float:
    """A scale within the catalogue's size range, capped so the width fits the open gripper."""
    k = KINDS[kind]
    lo, hi = k.size_range
    _, _, width = _local_axis(kind, colour, variant)
    max_width = geometry.gripper.max_opening - 2 * GRASP_CLEARANCE
    # length of the outline at scale 1 is ~nominal_length; the scale fixes both together
    cap = k.nominal_length * max_width / width
    hi_fit = min(hi, cap)
    lo_fit = min(lo, hi_fit)
    return float(rng.uniform(lo_fit, hi_fit) / k.nominal_length)


VIEW_MARGIN_PX = 4.0
"""An object counts as in view when its whole outline is this far inside the image."""
VIEW_BOX_U = (0.2, 0.8)
VIEW_BOX_V = (0.2, 0.6)
"""Where (fractions of the image width and height) the centres of a seed scene's objects in
view are drawn: above the grasp point at 4H/5, so the servo has the whole approach to make."""
MIN_IN_VIEW = 3
"""A seed scene's start view shows at least this many objects: the target and two others, as
in the paper's table-top experiments, so the prompt has something to tell apart."""


def in_view(
    obj: SceneObject, ee_pose: Sequence[float], camera: EyeInHandCamera, margin: float = 4.0
) -> bool:
    """Whether the object's whole outline projects ``margin`` px inside the image at ``ee_pose``."""
    h_px, w_px = camera.size
    px = camera.project(ee_pose, hull(obj))
    return bool(
        px[:, 0].min() >= margin
        and px[:, 1].min() >= margin
        and px[:, 0].max() <= w_px - 1 - margin
        and px[:, 1].max() <= h_px - 1 - margin
    )


def visible_ids(
    scene: Scene, ee_pose: Sequence[float], camera: EyeInHandCamera, margin: float = VIEW_MARGIN_PX
) -> list[int]:
    """Ids of the objects wholly in view from ``ee_pose``."""
    return [o.id for o in scene.objects if in_view(o, ee_pose, camera, margin)]


def _random_view_pose(
    geometry: ArmGeometry, rng: np.random.Generator, table_w: float, table_d: float
) -> tuple[tuple[float, float, float], NDArray[np.float64], str] | None:
    """A reachable gripper pose over the table (grasp point at least 12 cm in from the edges,
    heading within 45 degrees of pointing away from the base), its joint angles and elbow
    branch; None when the draw is not reachable."""
    x = float(rng.uniform(0.12, table_w - 0.12))
    y = float(rng.uniform(0.08, table_d - 0.25))
    h = wrap_angle(_outward(geometry, x, y) + float(rng.uniform(-0.8, 0.8)))
    elbow = "up" if rng.random() < 0.5 else "down"
    q = _ik(geometry, (x, y, h), elbow)
    if q is None or not _joint_margin_ok(geometry, q, VIEW_JOINT_MARGIN):
        return None
    return (x, y, h), q, elbow


def _graspable_from(obj: SceneObject, geometry: ArmGeometry, heading: float, elbow: str) -> bool:
    """Whether a grasp of ``obj`` within 60 degrees of ``heading`` is reachable on the same
    elbow branch: the servo can get there from the view without flipping the elbow."""
    return any(
        e == elbow and abs(wrap_angle(hg - heading)) <= math.radians(60.0)
        for hg, e in _grasp_options(obj, geometry)
    )


def sample_grasp_scene(
    seed: int,
    geometry: ArmGeometry | None = None,
    camera: EyeInHandCamera | None = None,
    n_objects: tuple[int, int] = (3, 6),
) -> GraspScene:
    """The random grasp scene ``seed:S`` (same seed, same scene, same start pose).

    The start pose is part of the scene and drawn from the seed alone: a reachable camera view
    is drawn first, then 3-5 objects are laid out wholly inside it (centres in the upper middle
    of the image, long axes within 50 degrees of its vertical, as a table set for the robot)
    and the rest elsewhere on the table (``n_objects`` bounds the total), each graspable across
    its narrow side. So every run on the scene starts from the same view, whatever it is asked
    to grasp.
    """
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise SceneError(f"the scene seed must be an integer >= 0, got {seed!r}")
    g = geometry if geometry is not None else ArmGeometry()
    cam = camera if camera is not None else EyeInHandCamera()
    rng = _rng_for(seed, 0)
    table = sample_table(rng)
    lighting = sample_lighting(rng)
    lo, hi = n_objects
    n = int(rng.integers(lo, hi + 1))
    n_view = min(n, int(rng.integers(MIN_IN_VIEW, 6)))
    for _ in range(60):
        drawn = _random_view_pose(g, rng, table.width, table.depth)
        if drawn is None:
            continue
        pose, q0, elbow = drawn
        objects: list[SceneObject] = []
        hulls: list[NDArray[np.float64]] = []
        for kind in (str(k) for k in rng.permutation(list(ROBOT_KINDS))):
            if len(objects) == n:
                break
            want_view = len(objects) < n_view
            colour = str(rng.choice(list(KINDS[kind].colours)))
            variant = int(rng.integers(0, N_VARIANTS))
            scale = _size_for_gripper(kind, colour, variant, g, rng)
            axis = _local_axis(kind, colour, variant)[0]
            for _ in range(40):
                if want_view:
                    # laid out for the robot, as on the paper's table top: in the upper middle
                    # of the view, the long axis within 50 degrees of the view's vertical
                    u = rng.uniform(*VIEW_BOX_U) * cam.size[1]
                    v = rng.uniform(*VIEW_BOX_V) * cam.size[0]
                    x, y = unproject(cam.homography(pose), [[u, v]])[0]
                    theta = pose[2] - axis + math.radians(rng.uniform(-50.0, 50.0))
                    theta += math.pi * int(rng.integers(2))
                else:
                    x = rng.uniform(0.06, table.width - 0.06)
                    y = rng.uniform(0.06, table.depth - 0.06)
                    theta = rng.uniform(-math.pi, math.pi)
                cand = SceneObject(
                    len(objects), kind, colour, float(x), float(y),
                    float(wrap_angle(theta)), scale, variant,
                )  # fmt: skip
                h = hull(cand)
                if h[:, 0].min() < 0.02 or h[:, 1].min() < 0.02:
                    continue
                if h[:, 0].max() > table.width - 0.02 or h[:, 1].max() > table.depth - 0.02:
                    continue
                if in_view(cand, pose, cam, VIEW_MARGIN_PX) != want_view:
                    continue
                if any(_hull_distance(h, other) < OBJECT_GAP for other in hulls):
                    continue
                if not _grasp_options(cand, g):
                    continue
                if want_view and not _graspable_from(cand, g, pose[2], elbow):
                    continue
                objects.append(cand)
                hulls.append(h)
                break
        if len(objects) >= lo and len(visible_ids(Scene(table, lighting, tuple(objects)), pose,
                                                  cam)) >= MIN_IN_VIEW:  # fmt: skip
            scene = Scene(table=table, lighting=lighting, objects=tuple(objects))
            q = tuple(float(v) for v in q0)
            return GraspScene(scene=scene, q0=q, source=f"seed:{seed}", seed=seed)  # type: ignore[arg-type]
    raise SceneError(f"seed {seed}: found no view with {MIN_IN_VIEW} objects in it")


def sample_view_pose(
    scene: Scene,
    geometry: ArmGeometry,
    camera: EyeInHandCamera,
    rng: np.random.Generator,
    tries: int = 400,
) -> NDArray[np.float64]:
    """Joint angles of a start view drawn from ``rng`` alone (never from a prompt) showing as
    many of the scene's objects as possible, up to :data:`MIN_IN_VIEW` (for scenes given
    without ``q0``)."""
    best: tuple[int, NDArray[np.float64]] | None = None
    want = min(MIN_IN_VIEW, len(scene.objects))
    for _ in range(tries):
        drawn = _random_view_pose(geometry, rng, scene.table.width, scene.table.depth)
        if drawn is None:
            continue
        pose, q, _ = drawn
        seen = len(visible_ids(scene, pose, camera))
        if best is None or seen > best[0]:
            best = (seen, q)
            if seen >= want:
                break
    if best is None:
        raise SceneError("found no reachable start pose over the table")
    return best[1]


# -------------------------------------------------------------------------------- JSON


def _finite(where: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise SceneError(f"{where}: expected a finite number, got {v!r}")
    return float(v)


def grasp_scene_from_json(
    data: str | bytes | Mapping[str, Any],
    source: str = "<json>",
    geometry: ArmGeometry | None = None,
) -> GraspScene:
    """Parse and validate a grasp scene (see the module docstring for the format)."""
    g = geometry if geometry is not None else ArmGeometry()
    if isinstance(data, str | bytes):
        try:
            d = json.loads(data)
        except json.JSONDecodeError as exc:
            raise SceneError(f"{source}: scene JSON does not parse: {exc}") from None
    else:
        d = data
    if not isinstance(d, Mapping):
        raise SceneError(f"{source}: expected a JSON object, got {type(d).__name__}")
    d = dict(d)
    q0_raw = d.pop("q0", None)
    seed_raw = d.pop("seed", 0)
    if isinstance(seed_raw, bool) or not isinstance(seed_raw, int) or seed_raw < 0:
        raise SceneError(f"{source}: seed must be an integer >= 0, got {seed_raw!r}")
    objs = d.get("objects")
    if isinstance(objs, list):
        fixed = []
        for i, od in enumerate(objs):
            if not isinstance(od, Mapping):
                raise SceneError(f"{source}: objects[{i}]: expected an object, got {od!r}")
            od = dict(od)
            od.setdefault("id", i)
            if "pose" in od:
                pose = od.pop("pose")
                clash = sorted({"x", "y", "theta"} & set(od))
                if clash:
                    raise SceneError(
                        f"{source}: objects[{i}] gives both pose and {clash}: use one or the other"
                    )
                if not isinstance(pose, list) or len(pose) not in (2, 3):
                    raise SceneError(
                        f"{source}: objects[{i}].pose must be [x, y] or [x, y, theta] (m, rad), "
                        f"got {pose!r}"
                    )
                od["x"], od["y"] = pose[0], pose[1]
                if len(pose) == 3:
                    od["theta"] = pose[2]
            fixed.append(od)
        d["objects"] = fixed
    try:
        scene = scene_from_dict(d)
    except SceneError as exc:
        raise SceneError(f"{source}: {exc}") from None
    if not scene.objects:
        raise SceneError(f"{source}: the scene has no objects; add at least the target")
    q0: tuple[float, float, float] | None = None
    if q0_raw is not None:
        if not isinstance(q0_raw, list) or len(q0_raw) != 3:
            raise SceneError(f"{source}: q0 must be a list of 3 joint angles (rad), got {q0_raw!r}")
        q = tuple(_finite(f"{source}: q0[{i}]", v) for i, v in enumerate(q0_raw))
        if not g.within_limits(q):
            raise SceneError(
                f"{source}: q0 {list(q)} is outside the joint limits {list(g.joint_limits)}"
            )
        q0 = (q[0], q[1], q[2])
    hulls = [(o, hull(o)) for o in scene.objects]
    for i, (a, ha) in enumerate(hulls):
        for b, hb in hulls[i + 1 :]:
            if _hull_distance(ha, hb) <= 0.0:
                raise SceneError(
                    f"{source}: objects {a.id} ({a.kind}) and {b.id} ({b.kind}) overlap; "
                    "physics needs them apart: move one"
                )
    return GraspScene(scene=scene, q0=q0, source=source, seed=seed_raw)


def load_grasp_scene(spec: str, geometry: ArmGeometry | None = None) -> GraspScene:
    """``seed:S`` or the path of a grasp-scene JSON file."""
    if spec.startswith("seed:"):
        text = spec[5:]
        if not text.isdigit():
            raise SceneError(f"scene {spec!r}: the seed must be an integer >= 0, e.g. seed:3")
        return sample_grasp_scene(int(text), geometry)
    path = Path(spec)
    if not path.is_file():
        raise SceneError(
            f"scene {spec!r} is neither seed:S nor an existing JSON file (looked for {path})"
        )
    return grasp_scene_from_json(path.read_text(encoding="utf-8"), str(path), geometry)
