"""What the parts of the pymunk arm share: parameters, outcomes, collision filters, polygons.

Apart from :mod:`~services.sim.physics.plant` (the arm and its joint servos),
:mod:`~services.sim.physics.gripper` and :mod:`~services.sim.physics.objects` because all three
use these records and constants, and callers (the sim's robot catches :class:`GripperError`)
need them without the space's behaviour.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import pymunk
from numpy.typing import ArrayLike, NDArray

from services.sim.arm import wrap_angle

# Collision categories. Objects on the table collide with each other and with the lowered
# gripper; an object held by a raised gripper is lifted off the table and touches only the
# fingers; links collide with nothing (they carry shapes only for mass and moment).
CAT_OBJECT = 0b0001
CAT_GRIPPER = 0b0010
CAT_LIFTED = 0b0100
CAT_LINK = 0b1000
FILTER_OBJECT = pymunk.ShapeFilter(categories=CAT_OBJECT, mask=CAT_OBJECT | CAT_GRIPPER)
FILTER_LIFTED = pymunk.ShapeFilter(categories=CAT_LIFTED, mask=CAT_GRIPPER)
FILTER_GRIPPER_LOWERED = pymunk.ShapeFilter(categories=CAT_GRIPPER, mask=CAT_OBJECT | CAT_LIFTED)
FILTER_GRIPPER_RAISED = pymunk.ShapeFilter(categories=CAT_GRIPPER, mask=CAT_LIFTED)
FILTER_LINK = pymunk.ShapeFilter(categories=CAT_LINK, mask=0)

GRAVITY = 9.81  # m/s^2, only for the table's Coulomb friction (the space itself has none).
OVERLAP_DEPTH = 1e-4  # m; contacts deeper than this count as an overlap.


@dataclass(frozen=True)
class PhysicsParams:
    """Masses, motor limits and solver settings of the simulated arm (SI units)."""

    substep: float = 1.0 / 500.0
    """Fixed physics step (s); every call advances a whole number of these."""
    iterations: int = 30
    link_masses: tuple[float, float, float] = (1.2, 0.9, 0.25)
    link_widths: tuple[float, float, float] = (0.05, 0.04, 0.03)
    palm_mass: float = 0.08
    finger_mass: float = 0.04
    max_torque: tuple[float, float, float] = (30.0, 15.0, 4.0)
    """Joint motor torque limits (N m)."""
    max_joint_speed: tuple[float, float, float] = (1.2, 1.5, 2.0)
    """Joint speed limits (rad/s); a Kinova Gen3 moves its big joints at about 1.4 rad/s."""
    kp: float = 10.0
    """Position gain (1/s) of the joint servo: commanded rate = kp * angle error."""
    grip_force: float = 15.0
    """Force (N) with which each finger presses when blocked."""
    finger_speed: float = 0.1
    """Finger closing/opening speed (m/s)."""
    finger_friction: float = 1.0
    object_friction: float = 0.6
    table_friction: float = 0.4
    """Coulomb coefficient between objects and the table."""
    table_damping: float = 1.0
    """Extra viscous damping (1/s) of objects on the table, so slides die out smoothly."""

    def __post_init__(self) -> None:
        if not 0 < self.substep <= 0.02:
            raise ValueError(f"substep must be in (0, 0.02] s, got {self.substep}")
        positive = ("palm_mass", "finger_mass", "kp", "grip_force", "finger_speed")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"PhysicsParams.{name} must be > 0, got {getattr(self, name)}")
        for name in ("link_masses", "link_widths", "max_torque", "max_joint_speed"):
            values = getattr(self, name)
            if len(values) != 3 or not all(v > 0 for v in values):
                raise ValueError(f"PhysicsParams.{name} must be three positive values: {values}")


@dataclass(frozen=True)
class GraspResult:
    """Outcome of :meth:`ArmPhysics.close_gripper`."""

    object_id: str | None
    """The object now held, or None."""
    reason: str
    opening: float
    """Gap between the finger pads after closing (m)."""
    left_contacts: tuple[str, ...] = ()
    right_contacts: tuple[str, ...] = ()

    @property
    def grasped(self) -> bool:
        return self.object_id is not None


@dataclass(frozen=True)
class MoveResult:
    """Outcome of a straight-line end-effector move (:meth:`ArmPhysics.move_ee`)."""

    reached: bool
    ee_pose: tuple[float, float, float]
    position_error: float
    """Distance (m) from the final grasp point to the target."""
    heading_error: float
    """|heading - target heading| (rad) at the end."""
    held: str | None
    max_slip_m: float = 0.0
    """Largest drift (m) of the held object's position in the gripper frame during the move."""
    max_slip_rad: float = 0.0


class GripperError(RuntimeError):
    """A gripper action that the table does not allow (fingers landing on an object, ...)."""


@dataclass
class _Object:
    object_id: str
    body: pymunk.Body
    shapes: list[pymunk.Poly]
    parts: list[NDArray[np.float64]]
    lifted: bool = False
    gyration: float = field(default=0.0)


def _as_parts(polygon_m: ArrayLike | Sequence[ArrayLike]) -> list[NDArray[np.float64]]:
    """One (N, 2) array, or a sequence of them, as a list of convex hulls (CCW)."""
    try:
        single = np.asarray(polygon_m, dtype=np.float64)
    except ValueError:
        single = None
    if single is not None and single.ndim == 2 and single.shape[1] == 2:
        raw = [single]
    elif single is not None and single.ndim == 3 and single.shape[2] == 2:
        raw = list(single)
    else:
        raw = [np.asarray(p, dtype=np.float64) for p in polygon_m]  # type: ignore[union-attr]
    parts = []
    for i, part in enumerate(raw):
        if part.ndim != 2 or part.shape[1] != 2 or len(part) < 3:
            raise ValueError(f"polygon part {i} must be an (N >= 3, 2) array, got {part.shape}")
        if not np.all(np.isfinite(part)):
            raise ValueError(f"polygon part {i} has non-finite vertices")
        hull = _convex_hull(part)
        if len(hull) < 3 or _area(hull) < 1e-8:
            raise ValueError(f"polygon part {i} is degenerate (area {_area(hull):.2e} m^2)")
        parts.append(hull)
    if not parts:
        raise ValueError("polygon_m must hold at least one part")
    return parts


def _convex_hull(points: NDArray[np.float64]) -> NDArray[np.float64]:
    """Monotone-chain hull, counter-clockwise, without collinear points."""
    pts = sorted({(float(x), float(y)) for x, y in points})
    if len(pts) < 3:
        return np.asarray(pts, dtype=np.float64).reshape(-1, 2)

    def cross(o: tuple[float, float], a: tuple[float, float], b: tuple[float, float]) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list[tuple[float, float]] = []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    upper: list[tuple[float, float]] = []
    for p in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return np.asarray(lower[:-1] + upper[:-1], dtype=np.float64)


def _area(poly: NDArray[np.float64]) -> float:
    if len(poly) < 3:
        return 0.0
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def _box(cx: float, cy: float, hx: float, hy: float) -> list[tuple[float, float]]:
    return [(cx - hx, cy - hy), (cx + hx, cy - hy), (cx + hx, cy + hy), (cx - hx, cy + hy)]


def _pose_in(frame: tuple[float, float, float], pose: tuple[float, float, float]) -> NDArray:
    """``pose`` expressed in ``frame`` (both table-frame (x, y, theta))."""
    fx, fy, ft = frame
    c, s = math.cos(ft), math.sin(ft)
    dx, dy = pose[0] - fx, pose[1] - fy
    return np.array([c * dx + s * dy, -s * dx + c * dy, wrap_angle(pose[2] - ft)])
