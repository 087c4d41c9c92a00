"""The table objects in the arm's pymunk space: adding, removing, posing, table friction, overlaps.

A mixin of :class:`~services.sim.physics.plant.ArmPhysics`, apart from the arm because objects
are bodies of their own (convex parts, mass by area, a Coulomb-plus-viscous table drag in their
velocity function): the arm's links never touch them, and the gripper reaches them only through
its finger contacts and its hold.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import pymunk
from numpy.typing import ArrayLike, NDArray

from services.sim.physics.common import (
    FILTER_LIFTED,
    FILTER_OBJECT,
    GRAVITY,
    OVERLAP_DEPTH,
    GripperError,
    PhysicsParams,
    _area,
    _as_parts,
    _Object,
)


class _ObjectsMixin:
    """Table objects of :class:`~services.sim.physics.plant.ArmPhysics` (which sets these up)."""

    space: pymunk.Space
    params: PhysicsParams
    _objects: dict[str, _Object]
    _shape_owner: dict[pymunk.Shape, str]
    _held: str | None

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

    def _set_lifted(self, obj: _Object, lifted: bool) -> None:
        obj.lifted = lifted
        for shape in obj.shapes:
            shape.filter = FILTER_LIFTED if lifted else FILTER_OBJECT
