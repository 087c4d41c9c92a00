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

The package is split along those seams: :mod:`~services.sim.physics.plant` (:class:`ArmPhysics`:
links, joint servos, stepping, moves), :mod:`~services.sim.physics.gripper` (fingers, grasp,
release), :mod:`~services.sim.physics.objects` (table bodies, friction, overlaps) and
:mod:`~services.sim.physics.common` (parameters, outcomes, collision filters). It is the only
place that imports pymunk.
"""

from services.sim.physics.common import (
    CAT_GRIPPER,
    CAT_LIFTED,
    CAT_LINK,
    CAT_OBJECT,
    FILTER_GRIPPER_LOWERED,
    FILTER_GRIPPER_RAISED,
    FILTER_LIFTED,
    FILTER_LINK,
    FILTER_OBJECT,
    GRAVITY,
    OVERLAP_DEPTH,
    GraspResult,
    GripperError,
    MoveResult,
    PhysicsParams,
)
from services.sim.physics.plant import ArmPhysics

__all__ = [
    "ArmPhysics",
    "CAT_GRIPPER",
    "CAT_LIFTED",
    "CAT_LINK",
    "CAT_OBJECT",
    "FILTER_GRIPPER_LOWERED",
    "FILTER_GRIPPER_RAISED",
    "FILTER_LIFTED",
    "FILTER_LINK",
    "FILTER_OBJECT",
    "GRAVITY",
    "GraspResult",
    "GripperError",
    "MoveResult",
    "OVERLAP_DEPTH",
    "PhysicsParams",
]
