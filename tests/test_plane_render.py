"""The baked table plane: views cut from it match exact renders up to one resampling, and the
cache never shows objects where they no longer are."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from services.sim.camera_rig import CameraMount, EyeInHandCamera
from services.sim.episode import LoopConfig
from services.sim.robot import SimRobot
from services.sim.scenes import load_grasp_scene
from services.world.camera import CameraPose
from services.world.render import RenderEffects, render_view
from services.world.render.plane import PlaneCache, bake_plane, view_from_plane
from services.world.scene import Scene


def _robot(seed: int) -> SimRobot:
    return SimRobot("robot-0", load_grasp_scene(f"seed:{seed}"), video=False)


def _poses(r: SimRobot, n: int, seed: int) -> list[CameraPose]:
    rng = np.random.default_rng(seed)
    ee0 = np.asarray(r.capture().ee_pose)
    return [r.camera.pose(ee0 + rng.normal(0.0, [0.03, 0.03, 0.6])) for _ in range(n)]


def _centroid(mask: np.ndarray) -> np.ndarray:
    ys, xs = np.nonzero(mask)
    return np.array([xs.mean(), ys.mean()])


@pytest.mark.parametrize("seed", [0, 3, 11])
def test_a_cut_view_matches_the_exact_render_up_to_resampling(seed: int) -> None:
    r = _robot(seed)
    cam = r.camera
    plane = bake_plane(r.scene, cam.metres_per_pixel())
    shifts = []
    for pose in _poses(r, 8, seed):
        exact = render_view(r.scene, pose, cam.size, fov_deg=cam.mount.fov_deg)
        cut = view_from_plane(plane, pose, cam.size, fov_deg=cam.mount.fov_deg)
        assert cut is not None
        assert cut.image.shape == exact.image.shape and cut.image.dtype == np.uint8
        assert cut.parts == exact.parts and cut.object_ids == exact.object_ids
        np.testing.assert_allclose(cut.homography, exact.homography)
        diff = exact.image.astype(np.float64) - cut.image
        # Texture detail is softened by the second bilinear sample, but nothing is shifted,
        # tinted or lit differently: small on average, no bias.
        assert np.abs(diff).mean() <= 10.0, np.abs(diff).mean()
        assert np.abs(diff.reshape(-1, 3).mean(0)).max() <= 1.5
        assert (exact.labels == cut.labels).mean() >= 0.985
        for oid, m in exact.object_masks.items():
            if m.sum() < 200:
                continue
            c = cut.object_masks[oid]
            iou = (m & c).sum() / (m | c).sum()
            assert iou >= 0.85, (oid, iou)
            shifts.append(np.abs(_centroid(m) - _centroid(c)).max())
    # Thin parts (a marker's body) rasterise a few percent larger or smaller as the exact
    # camera turns, which moves their centroid by up to about a pixel; the cut-out does not.
    assert shifts and max(shifts) <= 1.0 and float(np.mean(shifts)) <= 0.4, shifts


def test_views_that_are_not_a_warp_of_the_plane_are_refused() -> None:
    r = _robot(0)
    cam = r.camera
    plane = bake_plane(r.scene, cam.metres_per_pixel())
    pose = _poses(r, 1, 0)[0]
    fov = cam.mount.fov_deg
    assert view_from_plane(plane, pose, cam.size, fov_deg=fov) is not None
    tilted = dataclasses.replace(pose, pitch=0.1)
    assert view_from_plane(plane, tilted, cam.size, fov_deg=fov) is None
    higher = dataclasses.replace(pose, height=pose.height * 1.1)
    assert view_from_plane(plane, higher, cam.size, fov_deg=fov) is None
    far = dataclasses.replace(pose, x=pose.x + 5.0)
    assert view_from_plane(plane, far, cam.size, fov_deg=fov) is None
    cluttered = RenderEffects(clutter=2)
    assert view_from_plane(plane, pose, cam.size, fov_deg=fov, effects=cluttered) is None


def test_sensor_noise_is_drawn_the_same_on_both_paths() -> None:
    """The noise is added after the cut, from the same draws as an exact render takes."""
    r = _robot(3)
    cam = r.camera
    plane = bake_plane(r.scene, cam.metres_per_pixel())
    pose = _poses(r, 1, 1)[0]
    fx = RenderEffects(noise_sigma=0.03)
    kw = {"fov_deg": cam.mount.fov_deg}
    # No-op effects take the float path that noisy frames take (None warps quantised bytes).
    clean_cut = view_from_plane(plane, pose, cam.size, effects=RenderEffects(), **kw)
    noisy_cut = view_from_plane(
        plane, pose, cam.size, effects=fx, rng=np.random.default_rng(5), **kw
    )
    clean = render_view(r.scene, pose, cam.size, **kw)
    noisy = render_view(r.scene, pose, cam.size, effects=fx, rng=np.random.default_rng(5), **kw)
    assert clean_cut is not None and noisy_cut is not None
    n_cut = noisy_cut.image.astype(np.int32) - clean_cut.image
    n_exact = noisy.image.astype(np.int32) - clean.image
    unclipped = (clean.image > 20) & (clean.image < 235) & (clean_cut.image > 20)
    unclipped &= clean_cut.image < 235
    gap = np.abs(n_cut - n_exact)[unclipped]
    assert gap.max() <= 2 and gap.mean() <= 0.5  # the same noise, rounded three times
    quantised_first = view_from_plane(plane, pose, cam.size, **kw)
    assert quantised_first is not None
    # Quantising before or after the warp: one level apart, except where a highlight over
    # 1.0 is clipped before being averaged with its neighbours (well under 1 % of pixels).
    step = np.abs(quantised_first.image.astype(np.int32) - clean_cut.image)
    assert (step > 1).mean() <= 0.01


def _moved(scene: Scene, dx: float) -> Scene:
    o = scene.objects[0]
    objs = (dataclasses.replace(o, x=o.x + dx), *scene.objects[1:])
    return Scene(table=scene.table, lighting=scene.lighting, objects=objs)


def test_the_cache_never_shows_objects_where_they_were() -> None:
    r = _robot(0)
    cam = r.camera
    pose = _poses(r, 1, 2)[0]
    kw = {"fov_deg": cam.mount.fov_deg}
    cache = PlaneCache(cam.metres_per_pixel(), settle=3)
    cache.prime(r.scene)
    cache.prime(r.scene)  # the same scene again: no second bake
    assert cache.bakes == 1
    cache.render(r.scene, pose, cam.size, **kw)
    assert (cache.hits, cache.exact) == (1, 0)
    pushed = _moved(r.scene, 0.01)
    # While the object moves, every frame is exact, bit for bit.
    for k in range(2):
        view = cache.render(pushed, pose, cam.size, **kw)
        exact = render_view(pushed, pose, cam.size, **kw)
        np.testing.assert_array_equal(view.image, exact.image)
        np.testing.assert_array_equal(view.labels, exact.labels)
        assert (cache.exact, cache.bakes) == (k + 1, 1)
    # Held still for `settle` frames: baked anew, and cut from the new plane.
    view = cache.render(pushed, pose, cam.size, **kw)
    assert (cache.bakes, cache.hits) == (2, 2)
    assert cache.plane is not None and cache.plane.scene == pushed
    oid = pushed.objects[0].id
    exact = render_view(pushed, pose, cam.size, **kw)
    if exact.object_masks[oid].sum() > 200:
        c = _centroid(view.object_masks[oid])
        assert np.abs(c - _centroid(exact.object_masks[oid])).max() <= 1.0
    # Back to the old arrangement: that is a new scene again, never the stale plane.
    view = cache.render(r.scene, pose, cam.size, **kw)
    np.testing.assert_array_equal(view.image, render_view(r.scene, pose, cam.size, **kw).image)


def test_a_table_too_big_to_bake_is_rendered_exactly() -> None:
    r = _robot(0)
    cam = r.camera
    big = Scene(table=dataclasses.replace(r.scene.table, width=8.0), lighting=r.scene.lighting,
                objects=r.scene.objects)  # fmt: skip
    with pytest.raises(ValueError, match="over 4096 pixels a side"):
        bake_plane(big, cam.metres_per_pixel())
    cache = PlaneCache(cam.metres_per_pixel(), settle=1)
    cache.prime(big)
    pose = _poses(r, 1, 0)[0]
    for _ in range(3):
        view = cache.render(big, pose, cam.size, fov_deg=cam.mount.fov_deg)
    want = render_view(big, pose, cam.size, fov_deg=cam.mount.fov_deg)
    np.testing.assert_array_equal(view.image, want.image)
    assert (cache.bakes, cache.hits, cache.exact) == (0, 0, 3)


def test_an_exact_or_tilted_camera_draws_every_frame() -> None:
    r = _robot(0)
    ee = np.asarray(r.capture().ee_pose)
    exact_cam = EyeInHandCamera(exact=True)
    assert exact_cam.planes is None
    tilted = EyeInHandCamera(CameraMount(pitch=0.15))
    assert tilted.planes is None
    for cam in (exact_cam, tilted):
        view = cam.render(r.scene, ee)
        want = render_view(r.scene, cam.pose(ee), cam.size, fov_deg=cam.mount.fov_deg)
        np.testing.assert_array_equal(view.image, want.image)


def test_the_sim_robot_cuts_its_frames_and_bakes_once_per_scene() -> None:
    r = _robot(3)
    planes = r.camera.planes
    assert planes is not None and planes.bakes == 1  # primed at the episode's start
    r.capture()
    for _ in range(2):  # each new episode starts from the same scene: no new bake
        r.begin_task("task-1", "the banana", grasp=True, constraints=("p2p", "par"))
        r._capture = None  # as after a move
        r.capture()
    assert (planes.bakes, planes.hits, planes.exact) == (1, 3, 0)
    # The task's report says how its frames were made (this task: the one capture above).
    notes = r.result(None).notes
    assert "camera: 1 frames cut from the baked plane, 0 rendered exactly, 0 bakes" in notes
    exact = SimRobot("robot-1", r.gscene, LoopConfig(exact_render=True), video=False)
    assert exact.camera.planes is None
