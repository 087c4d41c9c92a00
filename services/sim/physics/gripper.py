"""The two-finger gripper of the arm's pymunk space: fingers, lowering, grasping, releasing.

A mixin of :class:`~services.sim.physics.plant.ArmPhysics`, apart from the arm's joint servos
because the grasp has rules of its own: fingers that reach the table only when lowered, a grasp
only when both pads touch the same object, and a friction-limited hold (pivot + gear joint) that
a carried object can slip out of.
"""

from __future__ import annotations

import math

import numpy as np
import pymunk
from numpy.typing import ArrayLike, NDArray

from services.sim.arm import ArmGeometry, wrap_angle
from services.sim.physics.common import (
    FILTER_GRIPPER_LOWERED,
    FILTER_GRIPPER_RAISED,
    GraspResult,
    GripperError,
    PhysicsParams,
    _box,
    _Object,
    _pose_in,
)


class _GripperMixin:
    """Gripper of :class:`~services.sim.physics.plant.ArmPhysics` (which sets these up)."""

    geometry: ArmGeometry
    params: PhysicsParams
    space: pymunk.Space
    links: list[pymunk.Body]
    fingers: list[pymunk.Body]
    _finger_shapes: list[pymunk.Poly]
    _finger_drives: list[pymunk.PivotJoint]
    _sides: tuple[float, float]
    _pad_x: float
    _objects: dict[str, _Object]
    _held: str | None
    _hold: list[pymunk.Constraint]
    _lowered: bool
    _opening_goal: float
    _opening_cmd: float

    def _add_fingers(self) -> None:
        """Build the finger bodies, grooves and drives on the last link (called once, by
        ``ArmPhysics.__init__``)."""
        gr, p = self.geometry.gripper, self.params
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

    # ------------------------------------------------------------------ gripper

    def _gripper_shapes(self) -> list[pymunk.Shape]:
        return list(self._finger_shapes)

    def _set_gripper_filter(self, filt: pymunk.ShapeFilter) -> None:
        for shape in self._gripper_shapes():
            shape.filter = filt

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

    # ------------------------------------------------------------------ holding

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
