"""The arm in its pymunk space: links, joint servos, stepping, straight-line moves, snapshot.

:class:`ArmPhysics` assembles the whole simulated robot; the gripper and the table objects are
its mixins (:mod:`~services.sim.physics.gripper`, :mod:`~services.sim.physics.objects`). This
module keeps what drives the arm: the joint motors and limits, the fixed substep that advances
everything, and the end-effector moves planned by inverse kinematics.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import pymunk
from numpy.typing import ArrayLike, NDArray

from services.sim.arm import ArmGeometry, Elbow, IKError, inverse_kinematics, wrap_angle
from services.sim.physics.common import (
    FILTER_GRIPPER_RAISED,
    FILTER_LINK,
    GripperError,
    MoveResult,
    PhysicsParams,
    _box,
    _Object,
)
from services.sim.physics.gripper import _GripperMixin
from services.sim.physics.objects import _ObjectsMixin


class ArmPhysics(_GripperMixin, _ObjectsMixin):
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

        self._add_fingers()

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

    # ------------------------------------------------------------------ carrying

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
