"""pymunk world of the planar arm over the table: links, joint motors, gripper and objects.

Coordinates are the table plane's, in metres, seen from above: x to the right, y "up" the table
(away from the robot base); angles in radians, counter-clockwise positive (see
:mod:`services.sim.arm`). The view is top-down, so there is no gravity in the space: the
table's friction on the objects is modelled per body (Coulomb deceleration plus a little viscous
damping) in their velocity functions.

The arm's links are above the table and never touch the objects. The gripper grasps top-down:
its two finger pads reach the table only when the gripper is lowered, so a raised gripper
passes over objects and a lowered one pushes them; the palm stays above the objects either way.
Closing both fingers on one object attaches it to the gripper with a friction-limited hold
(pivot + gear joint capped at the force the pads' friction can give), so a carried object moves
with the gripper unless something pulls harder. Raising the gripper lifts what it holds over
the other objects.

Everything is driven by a fixed physics substep and no wall clock, so the same calls give the
same trajectory.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pymunk
from numpy.typing import ArrayLike, NDArray

from services.sim.arm import (
    ArmGeometry,
    Elbow,
    IKError,
    inverse_kinematics,
    wrap_angle,
)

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


class ArmPhysics:
    """The planar arm, its gripper and the table objects in one pymunk space.

    Joint servo: each substep every joint's SimpleMotor gets the rate
    ``clip(kp * (target - q), +-max_joint_speed)`` and can push with at most ``max_torque``.
    The motor is itself a velocity servo, so it supplies the damping a D term would add; a
    RotaryLimitJoint per joint stops anything (pushes, held loads) from driving a joint past
    its limits, and targets are clipped into the limits.

    Fingers: each is a body on a GrooveJoint across the last link, kept parallel by a
    GearJoint and pulled toward its commanded position by a PivotJoint whose force is capped at
    ``grip_force``, so a blocked finger squeezes with that force instead of tunnelling.
    """

    def __init__(
        self,
        geometry: ArmGeometry | None = None,
        params: PhysicsParams | None = None,
        q0: ArrayLike | None = None,
    ) -> None:
        """Build the arm at rest at ``q0`` (default: grasp point mid-table, 0.38 m in front of
        the base, pointing up the table, elbow up), gripper open and raised, no objects."""
        self.geometry = geometry if geometry is not None else ArmGeometry()
        self.params = params if params is not None else PhysicsParams()
        g, p = self.geometry, self.params
        if q0 is None:
            bx, by, _ = g.base_pose
            q0 = inverse_kinematics(g, (bx, by + 0.38, math.pi / 2), elbow="up")
        q_init = np.asarray(q0, dtype=np.float64)
        if q_init.shape != (3,) or not g.within_limits(q_init):
            raise ValueError(f"q0 must be three joint angles within {g.joint_limits}, got {q0}")

        self.space = pymunk.Space()
        self.space.gravity = (0.0, 0.0)
        self.space.iterations = p.iterations
        self.space.collision_slop = 2e-4  # m; the default 0.1 assumes pixels.
        self.space.sleep_time_threshold = float("inf")

        bx, by, b0 = g.base_pose
        self.base = pymunk.Body(body_type=pymunk.Body.STATIC)
        self.base.position = (bx, by)
        self.base.angle = b0
        self.space.add(self.base)

        gr = g.gripper
        l3 = g.link_lengths[2]
        self._pad_x = l3  # pad centre along the approach axis, in the last link's frame
        palm_back = self._pad_x - gr.finger_length / 2 - gr.palm_thickness
        if palm_back <= 0:
            raise ValueError(
                f"last link ({l3} m) too short for fingers {gr.finger_length} m long plus a "
                f"{gr.palm_thickness} m palm: lengthen it or shorten the fingers"
            )
        self.links: list[pymunk.Body] = []
        seg_lengths = (g.link_lengths[0], g.link_lengths[1], palm_back)
        for length, mass, width in zip(seg_lengths, p.link_masses, p.link_widths, strict=True):
            body = pymunk.Body()
            shape = pymunk.Segment(body, (0.0, 0.0), (length, 0.0), width / 2)
            shape.mass = mass
            shape.filter = FILTER_LINK
            self.space.add(body, shape)
            self.links.append(body)

        half_span = gr.max_opening / 2 + gr.finger_width
        self._palm = pymunk.Poly(
            self.links[2],
            _box(palm_back + gr.palm_thickness / 2, 0.0, gr.palm_thickness / 2, half_span),
        )
        self._palm.mass = p.palm_mass
        self._palm.filter = FILTER_LINK  # above the objects even when lowered (top-down grasp)
        self.space.add(self._palm)

        self.motors: list[pymunk.SimpleMotor] = []
        parents = [self.base, self.links[0], self.links[1]]
        anchors = [0.0, g.link_lengths[0], g.link_lengths[1]]
        for i, (parent, child) in enumerate(zip(parents, self.links, strict=True)):
            pivot = pymunk.PivotJoint(parent, child, (anchors[i], 0.0), (0.0, 0.0))
            lo, hi = g.joint_limits[i]
            limit = pymunk.RotaryLimitJoint(parent, child, lo, hi)
            motor = pymunk.SimpleMotor(parent, child, 0.0)
            motor.max_force = p.max_torque[i]
            for c in (pivot, limit, motor):
                c.collide_bodies = False
            self.space.add(pivot, limit, motor)
            self.motors.append(motor)

        # Fingers: index 0 on the left (+y of the gripper frame), 1 on the right.
        self.fingers: list[pymunk.Body] = []
        self._finger_shapes: list[pymunk.Poly] = []
        self._finger_drives: list[pymunk.PivotJoint] = []
        self._sides = (1.0, -1.0)
        for side in self._sides:
            body = pymunk.Body()
            shape = pymunk.Poly(body, _box(0.0, 0.0, gr.finger_length / 2, gr.finger_width / 2))
            shape.mass = p.finger_mass
            shape.friction = p.finger_friction
            self.space.add(body, shape)
            near = side * gr.finger_width / 2
            far = side * (gr.max_opening / 2 + gr.finger_width / 2)
            groove = pymunk.GrooveJoint(
                self.links[2], body, (self._pad_x, near), (self._pad_x, far), (0.0, 0.0)
            )
            parallel = pymunk.GearJoint(self.links[2], body, 0.0, 1.0)
            drive = pymunk.PivotJoint(self.links[2], body, (self._pad_x, far), (0.0, 0.0))
            drive.max_force = p.grip_force
            # Chase the commanded pad position with a 20 ms time constant (the default bias
            # takes ~160 ms, so the pads would trail the command by a centimetre and more).
            drive.error_bias = math.exp(-1.0 / 0.02)
            drive.max_bias = 4.0 * p.finger_speed
            for c in (groove, parallel, drive):
                c.collide_bodies = False
            self.space.add(groove, parallel, drive)
            self.fingers.append(body)
            self._finger_shapes.append(shape)
            self._finger_drives.append(drive)

        self._objects: dict[str, _Object] = {}
        self._shape_owner: dict[pymunk.Shape, str] = {}
        self._held: str | None = None
        self._hold: list[pymunk.Constraint] = []
        self._lowered = False
        self._set_gripper_filter(FILTER_GRIPPER_RAISED)
        self._ticks = 0
        self._debt = 0.0
        self._opening_goal = gr.max_opening
        self._opening_cmd = gr.max_opening
        self._targets = np.array(q_init)
        self._place_arm(q_init, gr.max_opening)

    # ------------------------------------------------------------------ arm state

    @property
    def time(self) -> float:
        """Simulated time (s): a whole number of substeps."""
        return self._ticks * self.params.substep

    def joint_angles(self) -> NDArray[np.float64]:
        """Measured relative joint angles (rad)."""
        angles = [self.base.angle] + [b.angle for b in self.links]
        return np.array([angles[i + 1] - angles[i] for i in range(3)], dtype=np.float64)

    def joint_rates(self) -> NDArray[np.float64]:
        rates = [0.0] + [b.angular_velocity for b in self.links]
        return np.array([rates[i + 1] - rates[i] for i in range(3)], dtype=np.float64)

    def joint_targets(self) -> NDArray[np.float64]:
        return self._targets.copy()

    def set_joint_targets(self, q: ArrayLike) -> NDArray[np.float64]:
        """Command joint angles; returns the targets actually used (clipped into the limits)."""
        qa = np.asarray(q, dtype=np.float64)
        if qa.shape != (3,) or not np.all(np.isfinite(qa)):
            raise ValueError(f"joint targets must be three finite angles, got {q}")
        self._targets = self.geometry.clip(qa)
        return self._targets.copy()

    def ee_pose(self) -> NDArray[np.float64]:
        """Measured grasp-point pose (x, y, heading) from the last link's body."""
        body = self.links[2]
        p = body.local_to_world((self.geometry.link_lengths[2], 0.0))
        return np.array([p.x, p.y, wrap_angle(body.angle)], dtype=np.float64)

    def joint_positions(self) -> NDArray[np.float64]:
        """(4, 2): shoulder, elbow, wrist, grasp point as simulated."""
        pts = [tuple(self.base.position)] + [tuple(b.position) for b in self.links]
        pts.append(tuple(self.ee_pose()[:2]))
        return np.asarray(pts, dtype=np.float64)

    def finger_opening(self) -> float:
        """Gap between the finger pads' inner faces (m)."""
        link = self.links[2]
        y_left = link.world_to_local(self.fingers[0].position).y
        y_right = link.world_to_local(self.fingers[1].position).y
        return float(y_left - y_right - self.geometry.gripper.finger_width)

    @property
    def held_object(self) -> str | None:
        return self._held

    @property
    def gripper_lowered(self) -> bool:
        return self._lowered

    def teleport(self, q: ArrayLike, opening: float | None = None) -> None:
        """Place the arm at ``q`` at rest (and make it the target): for initial poses.

        Refused while holding an object, or when the lowered gripper would land on one.
        """
        if self._held is not None:
            raise GripperError(f"cannot teleport while holding {self._held!r}: open the gripper")
        qa = np.asarray(q, dtype=np.float64)
        if qa.shape != (3,) or not self.geometry.within_limits(qa):
            raise ValueError(f"q must be three angles within {self.geometry.joint_limits}: {q}")
        gr = self.geometry.gripper
        measured = min(max(self.finger_opening(), 0.0), gr.max_opening)
        width = measured if opening is None else float(opening)
        if not 0.0 <= width <= gr.max_opening:
            raise ValueError(f"opening must be in [0, {gr.max_opening}] m, got {width}")
        before = (self.joint_angles(), self.finger_opening())
        self._place_arm(qa, width)
        blockers = self.gripper_blockers() if self._lowered else ()
        if blockers:
            self._place_arm(*before)
            raise GripperError(
                f"the lowered gripper would land on {', '.join(map(repr, blockers))} at {qa}: "
                "raise the gripper first"
            )
        self._targets = qa.copy()
        self._opening_cmd = self._opening_goal = width

    def _place_arm(self, q: NDArray[np.float64], opening: float) -> None:
        g = self.geometry
        pts_angles = [self.base.angle + float(a) for a in np.cumsum(q)]
        pos = self.base.position
        for body, angle, length in zip(self.links, pts_angles, g.link_lengths, strict=True):
            body.angle = angle  # angle first: chipmunk turns bodies about their centre of mass
            body.position = pos
            body.velocity = (0.0, 0.0)
            body.angular_velocity = 0.0
            pos = body.local_to_world((length, 0.0))
        offset = opening / 2 + g.gripper.finger_width / 2
        for body, drive, side in zip(self.fingers, self._finger_drives, self._sides, strict=True):
            body.angle = self.links[2].angle
            body.position = self.links[2].local_to_world((self._pad_x, side * offset))
            body.velocity = (0.0, 0.0)
            body.angular_velocity = 0.0
            drive.anchor_a = (self._pad_x, side * offset)
        for body in (*self.links, *self.fingers):
            self.space.reindex_shapes_for_body(body)

    # ------------------------------------------------------------------ stepping

    def step(self, dt: float) -> None:
        """Advance by ``dt`` seconds in fixed substeps (a remainder carries to the next call)."""
        if not dt >= 0.0:
            raise ValueError(f"dt must be >= 0, got {dt}")
        self._debt += dt
        n = int(math.floor(self._debt / self.params.substep + 1e-9))
        self._debt -= n * self.params.substep
        for _ in range(n):
            self._substep()

    def settle(self, max_time: float = 3.0, tol: float = 1e-3, rate_tol: float = 1e-2) -> bool:
        """Step until every joint is within ``tol`` rad of its target and moving slower than
        ``rate_tol`` rad/s; False when ``max_time`` runs out first."""
        for _ in range(int(math.ceil(max_time / self.params.substep))):
            if self._joints_settled(tol, rate_tol):
                return True
            self._substep()
        return self._joints_settled(tol, rate_tol)

    def _joints_settled(self, tol: float, rate_tol: float) -> bool:
        err = np.abs(self.joint_angles() - self._targets)
        return bool(np.all(err < tol) and np.all(np.abs(self.joint_rates()) < rate_tol))

    def _substep(self) -> None:
        p = self.params
        q = self.joint_angles()
        for i, motor in enumerate(self.motors):
            rate = min(
                max(p.kp * (self._targets[i] - q[i]), -p.max_joint_speed[i]), p.max_joint_speed[i]
            )
            motor.rate = -rate  # a SimpleMotor drives b.w - a.w to -rate
        step = p.finger_speed * p.substep
        delta = self._opening_goal - self._opening_cmd
        self._opening_cmd += min(max(delta, -step), step)
        offset = self._opening_cmd / 2 + self.geometry.gripper.finger_width / 2
        for drive, side in zip(self._finger_drives, self._sides, strict=True):
            drive.anchor_a = (self._pad_x, side * offset)
        self.space.step(p.substep)
        self._ticks += 1

    # ------------------------------------------------------------------ objects

    def add_object(
        self,
        object_id: str,
        polygon_m: ArrayLike | Sequence[ArrayLike],
        pose: Sequence[float],
        mass: float,
        friction: float | None = None,
    ) -> None:
        """Add a dynamic object resting on the table.

        ``polygon_m`` is an (N, 2) outline in the object's frame (its convex hull is used) or a
        sequence of such convex parts; ``pose`` = (x, y, theta) places that frame on the table.
        Mass is spread over the parts by area. Refused when it would overlap another object or
        the lowered gripper.
        """
        if not isinstance(object_id, str) or not object_id:
            raise ValueError(f"object_id must be a non-empty string, got {object_id!r}")
        if object_id in self._objects:
            raise ValueError(f"object {object_id!r} already exists")
        if not mass > 0:
            raise ValueError(f"mass must be > 0 kg, got {mass}")
        if len(pose) != 3 or not all(math.isfinite(float(v)) for v in pose):
            raise ValueError(f"pose must be finite (x, y, theta), got {pose}")
        parts = _as_parts(polygon_m)
        areas = [_area(part) for part in parts]
        body = pymunk.Body()
        shapes = []
        for part, area in zip(parts, areas, strict=True):
            shape = pymunk.Poly(body, [tuple(v) for v in part])
            shape.mass = mass * area / sum(areas)
            shape.friction = self.params.object_friction if friction is None else friction
            shape.filter = FILTER_OBJECT
            shapes.append(shape)
        # Place after the shapes fix the centre of mass (chipmunk turns bodies about it).
        body.angle = float(pose[2])
        body.position = (float(pose[0]), float(pose[1]))
        self.space.add(body, *shapes)
        obj = _Object(object_id, body, shapes, parts, gyration=math.sqrt(body.moment / body.mass))
        blockers = set()
        for shape in shapes:
            blockers |= self._overlaps(shape, exclude={object_id})
        if blockers:
            self.space.remove(body, *shapes)
            raise ValueError(
                f"object {object_id!r} at {tuple(pose)} overlaps {sorted(blockers)}: place it clear"
            )
        body.velocity_func = self._table_friction(obj)
        self._objects[object_id] = obj
        for shape in shapes:
            self._shape_owner[shape] = object_id

    def remove_object(self, object_id: str) -> None:
        obj = self._object(object_id)
        if self._held == object_id:
            raise GripperError(f"{object_id!r} is held: open the gripper before removing it")
        self.space.remove(obj.body, *obj.shapes)
        for shape in obj.shapes:
            del self._shape_owner[shape]
        del self._objects[object_id]

    @property
    def object_ids(self) -> tuple[str, ...]:
        return tuple(self._objects)

    def object_pose(self, object_id: str) -> NDArray[np.float64]:
        """(x, y, theta) of the object's frame on the table."""
        body = self._object(object_id).body
        return np.array([body.position.x, body.position.y, body.angle], dtype=np.float64)

    def _object(self, object_id: str) -> _Object:
        try:
            return self._objects[object_id]
        except KeyError:
            raise KeyError(
                f"no object {object_id!r}; objects are {sorted(self._objects)}"
            ) from None

    def _table_friction(self, obj: _Object) -> Any:
        mu_g = self.params.table_friction * GRAVITY
        damping = self.params.table_damping

        def velocity_func(body: pymunk.Body, gravity: Any, _damping: float, dt: float) -> None:
            pymunk.Body.update_velocity(body, gravity, 1.0, dt)
            if obj.lifted:
                return
            scale = math.exp(-damping * dt)
            v = body.velocity
            speed = v.length
            dv = mu_g * dt
            body.velocity = (0.0, 0.0) if speed <= dv else v * ((1.0 - dv / speed) * scale)
            # Spin: friction torque ~ mu m g k about the centre of mass, with k the radius of
            # gyration (a disc's mean contact radius is 0.94 k), so the spin decelerates at
            # mu g / k. Slide and spin are damped independently, a fair approximation.
            w = body.angular_velocity
            dw = mu_g * dt / obj.gyration
            body.angular_velocity = 0.0 if abs(w) <= dw else (w - math.copysign(dw, w)) * scale

        return velocity_func

    def _overlaps(self, shape: pymunk.Shape, exclude: set[str]) -> set[str]:
        """Table objects (not lifted, not in ``exclude``) that ``shape`` penetrates."""
        hits = set()
        for info in self.space.shape_query(shape):
            owner = self._shape_owner.get(info.shape)
            if owner is None or owner in exclude or self._objects[owner].lifted:
                continue
            if any(pt.distance < -OVERLAP_DEPTH for pt in info.contact_point_set.points):
                hits.add(owner)
        return hits

    # ------------------------------------------------------------------ gripper

    def _gripper_shapes(self) -> list[pymunk.Shape]:
        return list(self._finger_shapes)

    def _set_gripper_filter(self, filt: pymunk.ShapeFilter) -> None:
        for shape in self._gripper_shapes():
            shape.filter = filt

    def _set_lifted(self, obj: _Object, lifted: bool) -> None:
        obj.lifted = lifted
        for shape in obj.shapes:
            shape.filter = FILTER_LIFTED if lifted else FILTER_OBJECT

    def gripper_blockers(self) -> tuple[str, ...]:
        """Objects the gripper (and what it holds) would land on if lowered here."""
        current = self._finger_shapes[0].filter
        self._set_gripper_filter(FILTER_GRIPPER_LOWERED)
        exclude = {self._held} if self._held else set()
        hits: set[str] = set()
        try:
            for shape in self._gripper_shapes():
                hits |= self._overlaps(shape, exclude)
            if self._held is not None:
                held = self._objects[self._held]
                was_lifted = held.lifted
                self._set_lifted(held, False)
                try:
                    for shape in held.shapes:
                        hits |= self._overlaps(shape, exclude)
                finally:
                    self._set_lifted(held, was_lifted)
        finally:
            self._set_gripper_filter(current)
        return tuple(sorted(hits))

    def lower_gripper(self) -> None:
        """Bring fingers (and any held object) down to the table so they touch objects."""
        if self._lowered:
            return
        blockers = self.gripper_blockers()
        if blockers:
            raise GripperError(
                f"lowering here would put the gripper on {', '.join(map(repr, blockers))}: move "
                "so the fingers straddle the object or clear it, then lower"
            )
        self._set_gripper_filter(FILTER_GRIPPER_LOWERED)
        if self._held is not None:
            self._set_lifted(self._objects[self._held], False)
        self._lowered = True

    def raise_gripper(self) -> None:
        """Lift the gripper (and any held object) above the table objects."""
        self._set_gripper_filter(FILTER_GRIPPER_RAISED)
        if self._held is not None:
            self._set_lifted(self._objects[self._held], True)
        self._lowered = False

    def _drive_fingers(self, goal: float, max_time: float) -> None:
        """Move the fingers toward ``goal`` opening until they reach it or stall against
        something (commanded position run ahead of the pads while they stand still)."""
        p = self.params
        self._opening_goal = goal
        self._opening_cmd = self.finger_opening()  # start from where the pads are
        still_needed = max(1, int(round(0.03 / p.substep)))
        still = 0
        last = self.finger_opening()
        for _ in range(int(math.ceil(max_time / p.substep))):
            self._substep()
            now = self.finger_opening()
            moving = abs(now - last) / p.substep > 2e-3
            last = now
            ahead = abs(self._opening_cmd - now) > 2e-3
            at_goal = abs(now - goal) < 1e-3
            still = still + 1 if not moving and (ahead or at_goal) else 0
            if still >= still_needed:
                return

    def _finger_contacts(self, finger: int) -> tuple[str, ...]:
        found: set[str] = set()

        def visit(arbiter: pymunk.Arbiter) -> None:
            if not arbiter.contact_point_set.points:
                return
            for shape in arbiter.shapes:
                owner = self._shape_owner.get(shape)
                if owner is not None:
                    found.add(owner)

        self.fingers[finger].each_arbiter(visit)
        return tuple(sorted(found))

    def close_gripper(self, max_time: float = 1.5) -> GraspResult:
        """Close until the fingers are blocked or shut; grasp what both fingers touch."""
        if self._held is not None:
            return GraspResult(self._held, f"already holding {self._held!r}", self.finger_opening())
        self._drive_fingers(0.0, max_time)
        left, right = self._finger_contacts(0), self._finger_contacts(1)
        opening = self.finger_opening()
        common = sorted(set(left) & set(right))
        if common:
            target = common[0]
            self._attach(target)
            reason = f"holding {target!r} between both fingers"
            return GraspResult(target, reason, opening, left, right)
        if not left and not right:
            reason = "closed on nothing"
            if not self._lowered:
                reason += " (the gripper is raised: lower it before closing to grasp)"
        elif left and right:
            reason = f"fingers touched different objects: left {left}, right {right}"
        else:
            side, touched = ("left", left) if left else ("right", right)
            names = ", ".join(map(repr, touched))
            reason = f"touched {names} with the {side} finger only"
        return GraspResult(None, reason, opening, left, right)

    def _attach(self, object_id: str) -> None:
        """Hold the object rigidly, up to the friction the pads can give."""
        p = self.params
        obj = self._objects[object_id]
        link = self.links[2]
        friction = p.finger_friction * obj.shapes[0].friction
        capacity = 2.0 * friction * p.grip_force
        pivot = pymunk.PivotJoint(
            link, obj.body, obj.body.local_to_world(obj.body.center_of_gravity)
        )
        gear = pymunk.GearJoint(link, obj.body, obj.body.angle - link.angle, 1.0)
        pivot.max_force = capacity
        gear.max_force = capacity * self.geometry.gripper.finger_length / 2
        for c in (pivot, gear):
            c.collide_bodies = False
        self.space.add(pivot, gear)
        self._hold = [pivot, gear]
        self._held = object_id

    def open_gripper(self, max_time: float = 1.5) -> str | None:
        """Release whatever is held and open fully; returns the released object id or None."""
        released = self._held
        if released is not None:
            obj = self._objects[released]
            if obj.lifted:
                self._set_lifted(obj, False)
                blockers: set[str] = set()
                for shape in obj.shapes:
                    blockers |= self._overlaps(shape, exclude={released})
                if blockers:
                    self._set_lifted(obj, True)
                    raise GripperError(
                        f"releasing {released!r} here would drop it on {sorted(blockers)}: "
                        "carry it clear first"
                    )
            self.space.remove(*self._hold)
            self._hold = []
            self._held = None
        self._drive_fingers(self.geometry.gripper.max_opening, max_time)
        return released

    # ------------------------------------------------------------------ carrying

    def relative_pose(self, object_id: str) -> NDArray[np.float64]:
        """Object frame (x, y, theta) expressed in the grasp-point frame."""
        ee = self.ee_pose()
        return _pose_in((ee[0], ee[1], ee[2]), tuple(self.object_pose(object_id)))

    def object_follows(
        self,
        object_id: str,
        reference: ArrayLike,
        tol_m: float = 0.005,
        tol_rad: float = 0.05,
    ) -> bool:
        """Whether the object sits where it sat in the gripper frame when ``reference`` (a
        :meth:`relative_pose`) was taken: no slip beyond the tolerances."""
        ref = np.asarray(reference, dtype=np.float64)
        now = self.relative_pose(object_id)
        slip_m = float(np.hypot(now[0] - ref[0], now[1] - ref[1]))
        slip_rad = abs(wrap_angle(float(now[2] - ref[2])))
        return slip_m <= tol_m and slip_rad <= tol_rad

    def move_ee(
        self,
        target: Sequence[float],
        speed: float = 0.1,
        turn_rate: float = 0.8,
        settle_time: float = 2.0,
        tol_m: float = 0.002,
        tol_rad: float = 0.01,
    ) -> MoveResult:
        """Move the grasp point along a straight line to ``target`` = (x, y, heading).

        The path is cut into waypoints (5 mm / 0.05 rad apart), each solved by IK on the current
        elbow branch (switching would swing the arm through its stretched pose) and fed as
        joint targets at ``speed`` m/s (``turn_rate`` rad/s for the heading). The whole path
        is checked before anything moves, so an unreachable path raises
        :class:`~services.sim.arm.IKError` and leaves the arm still. The held object's drift
        in the gripper frame is tracked every substep.
        """
        if not speed > 0 or not turn_rate > 0:
            raise ValueError(f"speed and turn_rate must be > 0, got {speed}, {turn_rate}")
        tx, ty, th = (float(v) for v in target)
        start = self.ee_pose()
        dh = wrap_angle(th - start[2])
        dist = math.hypot(tx - start[0], ty - start[1])
        n = max(1, int(math.ceil(max(dist / 0.005, abs(dh) / 0.05))))
        duration = max(dist / speed, abs(dh) / turn_rate)
        q_prev = self.joint_angles()
        plan = []
        for k in range(1, n + 1):
            s = k / n
            wp = (start[0] + s * (tx - start[0]), start[1] + s * (ty - start[1]), start[2] + s * dh)
            # Stay on the current elbow branch: switching means passing through the stretched
            # arm, which a straight line cannot do smoothly.
            branch: Elbow | None = None
            if abs(q_prev[1]) > 0.05:
                branch = "up" if q_prev[1] < 0 else "down"
            try:
                q = inverse_kinematics(self.geometry, wp, elbow=branch, q_ref=q_prev)
            except IKError as err:
                raise type(err)(
                    f"the straight path from {tuple(round(float(v), 4) for v in start)} to "
                    f"{tuple(round(float(v), 4) for v in target)} fails at "
                    f"{tuple(round(v, 4) for v in wp)}: {err}"
                ) from err
            if np.max(np.abs(q - q_prev)) > 0.5:
                raise IKError(
                    f"the straight path to {tuple(target)} jumps between IK branches near "
                    f"{tuple(round(v, 4) for v in wp)}: move in two legs or change the heading"
                )
            plan.append(q)
            q_prev = q
        ref = self.relative_pose(self._held) if self._held is not None else None
        slip = [0.0, 0.0]

        def track() -> None:
            if ref is None or self._held is None:
                return
            now = self.relative_pose(self._held)
            slip[0] = max(slip[0], float(np.hypot(now[0] - ref[0], now[1] - ref[1])))
            slip[1] = max(slip[1], abs(wrap_angle(float(now[2] - ref[2]))))

        ticks_per_wp = duration / n / self.params.substep
        done = 0
        for k, q in enumerate(plan, start=1):
            self.set_joint_targets(q)
            upto = int(round(k * ticks_per_wp))
            while done < upto:
                self._substep()
                track()
                done += 1
        for _ in range(int(math.ceil(settle_time / self.params.substep))):
            if self._joints_settled(1e-3, 1e-2):
                break
            self._substep()
            track()
        end = self.ee_pose()
        pos_err = math.hypot(end[0] - tx, end[1] - ty)
        head_err = abs(wrap_angle(float(end[2] - th)))
        return MoveResult(
            reached=pos_err <= tol_m and head_err <= tol_rad,
            ee_pose=(float(end[0]), float(end[1]), float(end[2])),
            position_error=pos_err,
            heading_error=head_err,
            held=self._held,
            max_slip_m=slip[0],
            max_slip_rad=slip[1],
        )

    def carry(self, dx: float, dy: float, speed: float = 0.05) -> MoveResult:
        """Translate the grasp point by (dx, dy) m at constant heading (with whatever it holds)."""
        ee = self.ee_pose()
        return self.move_ee((ee[0] + dx, ee[1] + dy, ee[2]), speed=speed)

    # ------------------------------------------------------------------ snapshot

    def state(self) -> dict[str, Any]:
        """JSON-ready snapshot for a top-view renderer (table frame, metres, radians)."""

        def world(body: pymunk.Body, verts: Sequence[Any]) -> list[list[float]]:
            return [[float(w.x), float(w.y)] for w in (body.local_to_world(v) for v in verts)]

        objects = {}
        for oid, obj in self._objects.items():
            objects[oid] = {
                "pose": [float(v) for v in self.object_pose(oid)],
                "parts": [world(obj.body, [tuple(v) for v in part]) for part in obj.parts],
                "held": oid == self._held,
                "lifted": obj.lifted,
            }
        return {
            "time": self.time,
            "joint_angles": [float(v) for v in self.joint_angles()],
            "joint_targets": [float(v) for v in self._targets],
            "joint_positions": self.joint_positions().tolist(),
            "link_widths": [float(w) for w in self.params.link_widths],
            "ee_pose": [float(v) for v in self.ee_pose()],
            "gripper": {
                "opening": self.finger_opening(),
                "lowered": self._lowered,
                "held": self._held,
                "fingers": [
                    world(body, shape.get_vertices())
                    for body, shape in zip(self.fingers, self._finger_shapes, strict=True)
                ],
                "palm": world(self.links[2], self._palm.get_vertices()),
            },
            "objects": objects,
        }
