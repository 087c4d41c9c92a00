"""Kinematics of the planar 3R arm that stands in for the eye-in-hand robot (pure, numpy only).

Coordinates are those of the table plane, in metres, seen from above: x to the right, y "up"
the table (away from the robot base). The table spans x in [0, 0.9], y in [0, 0.6]; the base
sits just off the near edge, at (0.45, -0.08) by default. Angles are radians, counter-clockwise
positive. Joint angles are relative: q[0] is the first link's angle from the base heading,
q[1] and q[2] each the next link's angle from the previous link. The zero configuration points
the whole arm along the base heading (by default straight up the table, +y).

The end effector is the grasp point (midway between the finger pads) and its heading is the
gripper's approach direction, along the last link. The paper's robot used four joints of a
Kinova Gen3 for table-top work; a planar shoulder/elbow/wrist keeps the same character (more
joints than the image features constrain only when a constraint is dropped) while staying
simple enough to simulate in 2-D.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

Elbow = Literal["up", "down"]

JOINT_NAMES: tuple[str, str, str] = ("shoulder", "elbow", "wrist")


@dataclass(frozen=True)
class GripperGeometry:
    """Parallel two-finger gripper at the end of the last link, grasping top-down.

    Seen from above, each finger is its pad's footprint: ``finger_length`` along the approach
    axis by ``finger_width`` across it, centred on the grasp point along the axis. The palm is
    above the objects, so an object may stick out in front of and behind the pads (a pen held
    across the gap). ``max_opening`` is the gap between the pads' inner faces when fully open
    (85 mm, a Robotiq 2F-85).
    """

    finger_length: float = 0.04
    """Pad length along the approach axis (m)."""
    finger_width: float = 0.012
    """Finger thickness across the approach axis (m)."""
    max_opening: float = 0.085
    """Gap between the inner faces at full opening (m)."""
    palm_thickness: float = 0.012
    """Depth of the palm bar that joins the finger roots (m); it carries mass only."""

    def __post_init__(self) -> None:
        for name in ("finger_length", "finger_width", "max_opening", "palm_thickness"):
            if not getattr(self, name) > 0:
                raise ValueError(f"GripperGeometry.{name} must be > 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class ArmGeometry:
    """Link lengths, joint limits and base pose of the planar 3R arm.

    Defaults are chosen so the grasp point reaches the whole 0.9 m x 0.6 m table with some
    heading (the far corners, 0.82 m from the base, only with the gripper pointing outward) and
    the joint ranges are those of a real SCARA-like arm: no joint turns all the way round, the
    elbow folds to 160 degrees so the gripper still reaches the table's near edge.
    """

    link_lengths: tuple[float, float, float] = (0.42, 0.36, 0.08)
    """Shoulder-elbow, elbow-wrist and wrist-to-grasp-point lengths (m)."""
    joint_limits: tuple[tuple[float, float], ...] = (
        (-2.1, 2.1),
        (-2.8, 2.8),
        (-2.5, 2.5),
    )
    """(min, max) per joint (rad); each range must lie inside (-pi, pi)."""
    base_pose: tuple[float, float, float] = (0.45, -0.08, math.pi / 2)
    """Shoulder position (x, y) and base heading (rad) in the table frame."""
    gripper: GripperGeometry = field(default_factory=GripperGeometry)

    def __post_init__(self) -> None:
        if len(self.link_lengths) != 3 or not all(length > 0 for length in self.link_lengths):
            raise ValueError(
                f"link_lengths must be three positive lengths, got {self.link_lengths}"
            )
        if len(self.joint_limits) != 3:
            raise ValueError(
                f"joint_limits must hold three (min, max) pairs, got {self.joint_limits}"
            )
        for name, (lo, hi) in zip(JOINT_NAMES, self.joint_limits, strict=True):
            if not -math.pi < lo < hi < math.pi:
                raise ValueError(
                    f"{name} limits ({lo}, {hi}) must satisfy -pi < min < max < pi so that "
                    "every reachable pose has one joint solution per elbow choice"
                )
        if len(self.base_pose) != 3:
            raise ValueError(f"base_pose must be (x, y, heading), got {self.base_pose}")

    @property
    def lower(self) -> NDArray[np.float64]:
        return np.array([lo for lo, _ in self.joint_limits], dtype=np.float64)

    @property
    def upper(self) -> NDArray[np.float64]:
        return np.array([hi for _, hi in self.joint_limits], dtype=np.float64)

    def within_limits(self, q: ArrayLike, tol: float = 1e-9) -> bool:
        qa = _as_q(q)
        return bool(np.all(qa >= self.lower - tol) and np.all(qa <= self.upper + tol))

    def clip(self, q: ArrayLike) -> NDArray[np.float64]:
        """Joint vector clipped into the limits."""
        return np.clip(_as_q(q), self.lower, self.upper)


class IKError(ValueError):
    """No joint solution for the requested end-effector pose."""


class OutOfReachError(IKError):
    """The wrist point lies outside the annulus the first two links can reach."""


class JointLimitError(IKError):
    """The pose is reachable geometrically but the solution breaks a joint limit."""


def wrap_angle(a: float) -> float:
    """Angle wrapped to [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _as_q(q: ArrayLike) -> NDArray[np.float64]:
    qa = np.asarray(q, dtype=np.float64)
    if qa.shape != (3,):
        raise ValueError(f"joint vector must have shape (3,), got {qa.shape}")
    return qa


def link_angles(geom: ArmGeometry, q: ArrayLike) -> NDArray[np.float64]:
    """Absolute (table-frame) heading of each link."""
    return geom.base_pose[2] + np.cumsum(_as_q(q))


def joint_positions(geom: ArmGeometry, q: ArrayLike) -> NDArray[np.float64]:
    """(4, 2) array: shoulder, elbow, wrist and grasp point in the table frame."""
    phi = link_angles(geom, q)
    lengths = np.asarray(geom.link_lengths, dtype=np.float64)
    steps = np.stack([lengths * np.cos(phi), lengths * np.sin(phi)], axis=1)
    base = np.asarray(geom.base_pose[:2], dtype=np.float64)
    return np.vstack([base, base + np.cumsum(steps, axis=0)])


def forward_kinematics(geom: ArmGeometry, q: ArrayLike) -> NDArray[np.float64]:
    """End-effector pose (x, y, heading) of the grasp point; heading wrapped to [-pi, pi)."""
    p = joint_positions(geom, q)[-1]
    heading = wrap_angle(float(link_angles(geom, q)[-1]))
    return np.array([p[0], p[1], heading], dtype=np.float64)


def jacobian(geom: ArmGeometry, q: ArrayLike) -> NDArray[np.float64]:
    """Geometric 3x3 Jacobian d(x, y, heading)/dq of the grasp point.

    Column j is the velocity of the grasp point when joint j turns at 1 rad/s: the perpendicular
    of the vector from joint j to the grasp point, and 1 for the heading row.
    """
    pts = joint_positions(geom, q)
    tip = pts[-1]
    jac = np.ones((3, 3), dtype=np.float64)
    for j in range(3):
        r = tip - pts[j]
        jac[0, j] = -r[1]
        jac[1, j] = r[0]
    return jac


def _solutions(geom: ArmGeometry, pose: Sequence[float]) -> dict[Elbow, NDArray[np.float64]]:
    """Both closed-form solutions (limits not checked); raises when out of reach."""
    x, y, heading = (float(v) for v in pose)
    l1, l2, l3 = geom.link_lengths
    bx, by, b0 = geom.base_pose
    wx = x - l3 * math.cos(heading) - bx
    wy = y - l3 * math.sin(heading) - by
    # Wrist point in the base frame.
    c0, s0 = math.cos(b0), math.sin(b0)
    u, v = c0 * wx + s0 * wy, -s0 * wx + c0 * wy
    r2 = u * u + v * v
    c2 = (r2 - l1 * l1 - l2 * l2) / (2.0 * l1 * l2)
    if c2 > 1.0 + 1e-12 or c2 < -1.0 - 1e-12:
        r = math.sqrt(r2)
        raise OutOfReachError(
            f"pose ({x:.4f}, {y:.4f}, {heading:.4f}) puts the wrist {r:.4f} m from the shoulder; "
            f"links {l1} + {l2} reach only [{abs(l1 - l2):.4f}, {l1 + l2:.4f}] m. Move the target "
            "closer to (or farther from) the base, or change its heading."
        )
    c2 = min(1.0, max(-1.0, c2))
    out: dict[Elbow, NDArray[np.float64]] = {}
    for elbow, sign in (("up", -1.0), ("down", 1.0)):
        q2 = sign * math.acos(c2)
        q1 = math.atan2(v, u) - math.atan2(l2 * math.sin(q2), l1 + l2 * math.cos(q2))
        q3 = heading - b0 - q1 - q2
        out[elbow] = np.array([wrap_angle(q1), q2, wrap_angle(q3)], dtype=np.float64)
    return out


def _limit_violations(geom: ArmGeometry, q: NDArray[np.float64], tol: float) -> list[str]:
    bad = []
    for name, value, (lo, hi) in zip(JOINT_NAMES, q, geom.joint_limits, strict=True):
        if value < lo - tol or value > hi + tol:
            bad.append(f"{name} {value:.4f} outside [{lo}, {hi}]")
    return bad


def inverse_kinematics(
    geom: ArmGeometry,
    pose: Sequence[float],
    elbow: Elbow | None = "up",
    q_ref: ArrayLike | None = None,
    tol: float = 1e-9,
) -> NDArray[np.float64]:
    """Closed-form joint angles that put the grasp point at ``pose`` = (x, y, heading).

    ``elbow="up"`` gives q[1] <= 0 (the elbow on the counter-clockwise side of the
    shoulder-to-wrist line, the classic elbow-up when the arm reaches along +x), ``"down"``
    q[1] >= 0. With ``elbow=None`` the solution within limits closest to ``q_ref`` is taken
    (the current joints, so that a Cartesian path stays on one branch), or elbow-up when no
    reference is given. Raises :class:`OutOfReachError` or :class:`JointLimitError`.
    """
    if elbow not in ("up", "down", None):
        raise ValueError(f"elbow must be 'up', 'down' or None, got {elbow!r}")
    sols = _solutions(geom, pose)
    if elbow is not None:
        q = sols[elbow]
        bad = _limit_violations(geom, q, tol)
        if bad:
            raise JointLimitError(
                f"elbow-{elbow} solution for pose {tuple(round(float(p), 4) for p in pose)} "
                f"breaks joint limits: {'; '.join(bad)}. Try the other elbow or another heading."
            )
        return q
    feasible = {k: s for k, s in sols.items() if not _limit_violations(geom, s, tol)}
    if not feasible:
        detail = "; ".join(
            f"elbow-{k}: {', '.join(_limit_violations(geom, s, tol))}" for k, s in sols.items()
        )
        raise JointLimitError(
            f"no solution within joint limits for pose "
            f"{tuple(round(float(p), 4) for p in pose)} ({detail}). Try another heading."
        )
    if q_ref is None:
        return feasible["up"] if "up" in feasible else feasible["down"]
    ref = _as_q(q_ref)
    return min(feasible.values(), key=lambda s: float(np.sum((s - ref) ** 2)))


def is_reachable(geom: ArmGeometry, pose: Sequence[float], elbow: Elbow | None = None) -> bool:
    """Whether some joint solution within limits reaches ``pose``."""
    try:
        inverse_kinematics(geom, pose, elbow=elbow)
    except IKError:
        return False
    return True


def gripper_frame(geom: ArmGeometry, q: ArrayLike) -> NDArray[np.float64]:
    """3x3 homogeneous transform of the grasp-point frame (x along the approach axis)."""
    x, y, h = forward_kinematics(geom, q)
    c, s = math.cos(h), math.sin(h)
    return np.array([[c, -s, x], [s, c, y], [0.0, 0.0, 1.0]], dtype=np.float64)
