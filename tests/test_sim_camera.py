"""The eye-in-hand camera mount and the exact image model of a target."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.composer import Heuristics, extract_features
from services.sim.camera_rig import CameraMount, EyeInHandCamera
from services.sim.image_model import TargetModel, clip_to_rect, polygon_moments
from services.world import Scene, SceneObject

POSES = [(0.45, 0.3, math.pi / 2), (0.2, 0.45, 0.3), (0.7, 0.1, -2.6), (0.5, 0.5, math.pi)]


@pytest.mark.parametrize(
    "mount",
    [CameraMount(), CameraMount(height=0.22, fov_deg=50), CameraMount(pitch=0.25, roll=-0.1)],
)
@pytest.mark.parametrize("size", [(224, 224), (64, 96)])
def test_grasp_point_projects_to_the_papers_end_effector_pixel(mount, size) -> None:
    cam = EyeInHandCamera(mount, size)
    h, w = size
    for ee in POSES:
        px = cam.project(ee, [ee[:2]])[0]
        np.testing.assert_allclose(px, (w / 2, 4 * h / 5), atol=1e-9)


def test_fingers_close_along_the_image_horizontal_and_the_approach_points_up() -> None:
    cam = EyeInHandCamera(CameraMount(), (224, 224))
    for x, y, hd in POSES:
        g = np.array([x, y])
        closing = np.array([-math.sin(hd), math.cos(hd)])  # toward the left finger
        approach = np.array([math.cos(hd), math.sin(hd)])
        p0, pl, pa = cam.project((x, y, hd), [g, g + 0.02 * closing, g + 0.02 * approach])
        assert pl[1] == pytest.approx(p0[1], abs=1e-9) and pl[0] < p0[0]  # left finger: left
        assert pa[0] == pytest.approx(p0[0], abs=1e-9) and pa[1] < p0[1]  # ahead: up


def test_custom_heuristic_pixel_is_honoured_and_the_mount_is_rigid() -> None:
    heur = Heuristics(ee_point=(0.5, 0.6))
    cam = EyeInHandCamera(CameraMount(), (100, 120), heur)
    np.testing.assert_allclose(cam.project(POSES[1], [POSES[1][:2]])[0], (60, 60), atol=1e-9)
    # the camera is a fixed offset in the gripper frame
    for x, y, hd in POSES:
        c = cam.pose((x, y, hd))
        rel = np.array([c.x - x, c.y - y])
        local = np.array([[math.cos(hd), math.sin(hd)], [-math.sin(hd), math.cos(hd)]]) @ rel
        np.testing.assert_allclose(local, cam.offset, atol=1e-12)
        assert c.heading == hd and c.height == cam.mount.height


def test_noise_needs_an_rng_and_bad_mounts_are_refused() -> None:
    scene = Scene(objects=(SceneObject(0, "lemon", "yellow", 0.45, 0.4),))
    noisy = EyeInHandCamera(noise_sigma=0.02)
    with pytest.raises(ValueError, match="rng"):
        noisy.render(scene, POSES[0])
    a = noisy.render(scene, POSES[0], np.random.default_rng(1)).image
    b = noisy.render(scene, POSES[0], np.random.default_rng(1)).image
    clean = EyeInHandCamera().render(scene, POSES[0]).image
    assert np.array_equal(a, b) and not np.array_equal(a, clean)
    with pytest.raises(ValueError, match="height"):
        CameraMount(height=0)
    with pytest.raises(ValueError, match="pitch"):
        CameraMount(pitch=1.0)


def test_polygon_moments_and_clipping_are_exact() -> None:
    square = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 2.0], [0.0, 2.0]])
    area, mean, cov = polygon_moments([square])
    assert area == pytest.approx(8.0)
    np.testing.assert_allclose(mean, (2.0, 1.0))
    np.testing.assert_allclose(cov, [[16 / 12, 0], [0, 4 / 12]], atol=1e-12)
    hole = np.array([[1.0, 0.5], [1.0, 1.5], [2.0, 1.5], [2.0, 0.5]])  # opposite orientation
    assert polygon_moments([square, hole])[0] == pytest.approx(7.0)
    assert polygon_moments([square[::-1]])[0] == pytest.approx(8.0)  # mirrored outline
    clipped = clip_to_rect(square, 1.0, -1.0, 3.0, 1.5)
    a2, m2, _ = polygon_moments([clipped])
    assert a2 == pytest.approx(3.0) and np.allclose(m2, (2.0, 0.75))


@pytest.mark.parametrize("kind,colour", [("banana", "yellow"), ("marker", "red")])
def test_exact_image_model_matches_the_rendered_mask(kind: str, colour: str) -> None:
    obj = SceneObject(0, kind, colour, 0.42, 0.36, 0.7)
    scene = Scene(objects=(obj,))
    cam = EyeInHandCamera()
    model = TargetModel(obj, cam, ("p2p", "par"))
    cut = 0
    for ee in [(0.40, 0.25, 1.2), (0.35, 0.30, 2.2), (0.42, 0.40, 1.57)]:  # last: cut by the edge
        view = cam.render(scene, ee)
        mask = view.object_masks[0]
        cut += bool(mask[-1].any() or mask[:, 0].any() or mask[:, -1].any())
        measured = extract_features(mask.astype(float))
        predicted = model.features(np.asarray(ee))
        np.testing.assert_allclose(predicted.point, measured.point, atol=0.6)
        cosang = abs(float(predicted.direction @ measured.direction))
        assert cosang > math.cos(math.radians(1.0))
    assert cut >= 1
