"""Exact image geometry of a known target: what the composer *would* measure, without pixels.

The analytic controller (the reference for how fast Broyden UIBVS could converge) needs the
Jacobian of the constraint errors with respect to the joints. The simulator knows everything:
the arm's kinematics, the camera mount and the target's true pose and outline. Projecting the
outline through the camera, clipping it to the image and taking its area moments gives the
principal point and axis in closed form (Green's theorem); the composer's PCA of the mask is the
discrete version of the same moments, so the two agree to a fraction of a pixel. Finite
differences of those errors over the joints give ``J(q)``.

Pure numpy; no rendering.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import numpy as np
from numpy.typing import NDArray

from services.composer.constraints import Composition, Heuristics, compose_features
from services.composer.features import Features, TargetNotFound, canonical_direction
from services.sim.arm import ArmGeometry, forward_kinematics
from services.sim.camera_rig import EyeInHandCamera
from services.world.scene import SceneObject
from services.world.shapes import get_geometry

__all__ = [
    "TargetModel",
    "analytic_jacobian",
    "clip_to_rect",
    "polygon_moments",
]

Poly = NDArray[np.float64]


def clip_to_rect(poly: Poly, x0: float, y0: float, x1: float, y1: float) -> Poly:
    """Sutherland-Hodgman clip of a polygon (N, 2) to the box [x0, x1] x [y0, y1].

    Works for non-convex polygons as far as area moments go: where a concave polygon leaves
    and re-enters the box the result has zero-width bridges along the edge, which add nothing
    to any area integral. Orientation is kept.
    """
    out = np.asarray(poly, dtype=np.float64)
    for axis, bound, keep_above in ((0, x0, True), (0, x1, False), (1, y0, True), (1, y1, False)):
        if len(out) == 0:
            break
        cur = out
        nxt = np.roll(cur, -1, axis=0)
        a, b = cur[:, axis] - bound, nxt[:, axis] - bound
        if not keep_above:
            a, b = -a, -b
        pts: list[NDArray[np.float64]] = []
        for p, q, da, db in zip(cur, nxt, a, b, strict=True):
            if da >= 0:
                pts.append(p)
            if (da >= 0) != (db >= 0):
                t = da / (da - db)
                pts.append(p + t * (q - p))
        out = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
    return out


def polygon_moments(contours: Sequence[Poly]) -> tuple[float, NDArray, NDArray]:
    """Area, centroid (2,) and covariance (2, 2) of the region bounded by ``contours``.

    Contours are combined with their signed areas, so holes (drawn with the opposite
    orientation, as OpenCV's contour hierarchy gives them) subtract. The overall sign is
    normalised, so a mirrored (image-space) outline works too. Area 0 gives a zero centroid.
    """
    a = np.zeros(6)  # A, Sx, Sy, Sxx, Syy, Sxy (signed)
    for poly in contours:
        p = np.asarray(poly, dtype=np.float64)
        if len(p) < 3:
            continue
        x, y = p[:, 0], p[:, 1]
        xn, yn = np.roll(x, -1), np.roll(y, -1)
        c = x * yn - xn * y
        a += (
            c.sum() / 2.0,
            ((x + xn) * c).sum() / 6.0,
            ((y + yn) * c).sum() / 6.0,
            ((x * x + x * xn + xn * xn) * c).sum() / 12.0,
            ((y * y + y * yn + yn * yn) * c).sum() / 12.0,
            ((x * yn + 2 * x * y + 2 * xn * yn + xn * y) * c).sum() / 24.0,
        )
    if a[0] < 0:
        a = -a
    area = float(a[0])
    if area <= 0:
        return 0.0, np.zeros(2), np.zeros((2, 2))
    mean = np.array([a[1], a[2]]) / area
    cxx = a[3] / area - mean[0] ** 2
    cyy = a[4] / area - mean[1] ** 2
    cxy = a[5] / area - mean[0] * mean[1]
    return area, mean, np.array([[cxx, cxy], [cxy, cyy]])


class TargetModel:
    """The target's outline on the table and the composer's view of it from any arm pose.

    ``target`` is the scene object as it is now (the loop updates it from physics); the outline
    is its silhouette (holes included) at its pose and scale.
    """

    def __init__(
        self,
        target: SceneObject,
        camera: EyeInHandCamera,
        constraints: Sequence[str],
        heuristics: Heuristics | None = None,
        min_support: int = 50,
    ) -> None:
        self.camera = camera
        self.constraints = tuple(constraints)
        heur = heuristics if heuristics is not None else camera.heuristics
        # The model always reports a line, even for a near-round outline: a Jacobian needs a
        # value, and the task drops line constraints for round targets anyway.
        self.heuristics = dataclasses.replace(heur, min_line_elongation=0.0)
        self.min_support = min_support
        self.target = target

    def outline(self) -> list[Poly]:
        """Silhouette contours in the table frame (m)."""
        obj = self.target
        tr = obj.transform()
        geom = get_geometry(obj.kind, obj.colour, obj.variant)
        return [c @ tr[:2, :2].T + tr[:2, 2] for c in geom.silhouette]

    def features(
        self,
        ee_pose: NDArray[np.float64],
        previous: NDArray[np.float64] | None = None,
        clip: bool = True,
    ) -> Features | TargetNotFound:
        """Principal point and axis of the visible outline (clipped to the image), in pixels.

        ``clip=False`` uses the whole outline as if the image were unbounded."""
        hmat = self.camera.homography(ee_pose)
        h, w = self.camera.size
        projected = []
        for c in self.outline():
            ph = c @ hmat[:, :2].T + hmat[:, 2]
            if np.any(ph[:, 2] <= 0):
                return TargetNotFound("target behind the camera")
            projected.append(ph[:, :2] / ph[:, 2:3])
        if clip:
            projected = [clip_to_rect(p, -0.5, -0.5, w - 0.5, h - 0.5) for p in projected]
        area, mean, cov = polygon_moments(projected)
        if area < (self.min_support if clip else 1e-9):
            return TargetNotFound(f"only {area:.0f} px of the target in view", int(area))
        values, vectors = np.linalg.eigh(cov)
        major = canonical_direction(vectors[:, 1], previous)
        return Features(
            point=mean,
            direction=major,
            minor_direction=np.array([-major[1], major[0]]),
            eigenvalues=np.clip(values[::-1], 0.0, None),
            support=int(round(area)),
            threshold=0.5,
        )

    def composition(
        self,
        ee_pose: NDArray[np.float64],
        previous: NDArray[np.float64] | None = None,
        clip: bool = True,
    ) -> Composition:
        feats = self.features(ee_pose, previous, clip)
        return compose_features(feats, self.constraints, self.camera.size, self.heuristics)

    def error(
        self,
        ee_pose: NDArray[np.float64],
        previous: NDArray[np.float64] | None = None,
        clip: bool = True,
    ) -> NDArray[np.float64] | None:
        """The weighted error vector the controller would get, or None if out of view."""
        return self.composition(ee_pose, previous, clip).error


def analytic_jacobian(
    geometry: ArmGeometry, model: TargetModel, step: float = 1e-4
) -> Callable[[NDArray[np.float64]], NDArray[np.float64]]:
    """``q -> J(q)`` (errors x joints) by central differences through exact geometry.

    The axis sign is pinned to the one at ``q`` so that the differences never straddle a flip.
    Where the visible part is too small to measure (the controller only asks while the camera
    sees the target, so this is a border case) the unclipped outline is used.
    """
    if not step > 0:
        raise ValueError(f"step must be > 0, got {step}")

    def jacobian(q: NDArray[np.float64]) -> NDArray[np.float64]:
        qa = np.asarray(q, dtype=np.float64)
        for clip in (True, False):
            base = model.features(forward_kinematics(geometry, qa), clip=clip)
            if isinstance(base, TargetNotFound):
                continue
            cols = []
            for j in range(qa.size):
                dq = np.zeros_like(qa)
                dq[j] = step
                hi = model.error(forward_kinematics(geometry, qa + dq), base.direction, clip)
                lo = model.error(forward_kinematics(geometry, qa - dq), base.direction, clip)
                if hi is None or lo is None:
                    break
                cols.append((hi - lo) / (2 * step))
            else:
                return np.column_stack(cols)
        raise ValueError(
            f"analytic Jacobian undefined at q = {qa}: the target is behind the camera"
        )

    return jacobian
