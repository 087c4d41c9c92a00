"""The top-down pinhole camera over the table plane: poses and the plane-to-image homography.

Table frame (shared with :mod:`services.sim.arm`): metres, x to the right, y up the table (away
from the robot base), z up; the table top is z = 0. Pixel coordinates put pixel centres on
integers, so the principal point of an H x W image is ((W - 1) / 2, (H - 1) / 2).

A camera looking straight down is a similarity of the plane (rotation + uniform scale); ``roll``
and ``pitch`` tilt the optical axis away from vertical, which makes it a true perspective
homography (domain randomisation, or a camera not mounted perfectly square).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Horizontal field of view used when no ``metres_per_pixel`` is given (a D405-like lens).
DEFAULT_FOV_DEG = 60.0
MAX_TILT = math.radians(35.0)


@dataclass(frozen=True)
class CameraPose:
    """Where the camera is and where it looks.

    ``x, y``: the camera's position over the table (m). ``heading``: the table-frame direction
    (rad, counter-clockwise from +x) that the image's *up* axis points to, so ``pi/2`` shows the
    table as a map (x right, y up) and an eye-in-hand camera passes the gripper's heading.
    ``height``: above the table top (m). ``pitch`` tilts the optical axis toward the image's up
    direction (looking ahead), ``roll`` toward the image's right (rad, small).
    """

    x: float
    y: float
    heading: float = math.pi / 2
    height: float = 0.4
    roll: float = 0.0
    pitch: float = 0.0

    def __post_init__(self) -> None:
        for name in ("x", "y", "heading", "height", "roll", "pitch"):
            v = getattr(self, name)
            if not math.isfinite(v):
                raise ValueError(f"CameraPose.{name} must be finite, got {v}")
        if self.height <= 0:
            raise ValueError(f"CameraPose.height must be > 0 m above the table, got {self.height}")
        for name in ("roll", "pitch"):
            if abs(getattr(self, name)) > MAX_TILT:
                raise ValueError(
                    f"CameraPose.{name}={getattr(self, name):.3f} rad tilts the camera more than "
                    f"{MAX_TILT:.3f} rad off vertical; this is a top-down camera"
                )

    def to_dict(self) -> dict[str, float]:
        return {
            k: float(getattr(self, k)) for k in ("x", "y", "heading", "height", "roll", "pitch")
        }

    @classmethod
    def from_dict(cls, d: dict[str, float]) -> CameraPose:
        return cls(**{k: float(v) for k, v in d.items()})


def rotation(camera: CameraPose) -> np.ndarray:
    """Columns: the camera's x (image right), y (image down), z (optical axis), table frame."""
    h = camera.heading
    r0 = np.array(
        [[math.sin(h), -math.cos(h), 0.0], [-math.cos(h), -math.sin(h), 0.0], [0.0, 0.0, -1.0]]
    ).T
    cp, sp = math.cos(camera.pitch), math.sin(camera.pitch)
    cr, sr = math.cos(camera.roll), math.sin(camera.roll)
    rx = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    ry = np.array([[cr, 0, sr], [0, 1, 0], [-sr, 0, cr]])
    return r0 @ rx @ ry


def focal_px(
    camera: CameraPose,
    size: tuple[int, int],
    metres_per_pixel: float | None = None,
    fov_deg: float = DEFAULT_FOV_DEG,
) -> float:
    """Focal length in pixels: from ``metres_per_pixel`` at the principal point if given
    (``f = height / mpp``), else from the horizontal field of view."""
    if metres_per_pixel is not None:
        if not (metres_per_pixel > 0 and math.isfinite(metres_per_pixel)):
            raise ValueError(f"metres_per_pixel must be > 0, got {metres_per_pixel}")
        return camera.height / metres_per_pixel
    if not 1.0 < fov_deg < 170.0:
        raise ValueError(f"fov_deg must be in (1, 170), got {fov_deg}")
    return (size[1] / 2.0) / math.tan(math.radians(fov_deg) / 2.0)


def homography(
    camera: CameraPose,
    size: tuple[int, int],
    metres_per_pixel: float | None = None,
    fov_deg: float = DEFAULT_FOV_DEG,
) -> np.ndarray:
    """3x3 map from table points (x, y, 1) to homogeneous pixels (u, v, w) of an (H, W) image."""
    h, w = size
    f = focal_px(camera, size, metres_per_pixel, fov_deg)
    k = np.array([[f, 0, (w - 1) / 2.0], [0, f, (h - 1) / 2.0], [0, 0, 1.0]])
    rt = rotation(camera).T
    c = np.array([camera.x, camera.y, camera.height])
    return k @ np.column_stack([rt[:, 0], rt[:, 1], -rt @ c])


def project(hmat: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Table points (N, 2) to pixels (N, 2) through a homography."""
    p = np.asarray(pts, float) @ hmat[:, :2].T + hmat[:, 2]
    return p[:, :2] / p[:, 2:3]


def unproject(hmat: np.ndarray, px: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) back to the table points (N, 2) they see."""
    return project(np.linalg.inv(hmat), px)
