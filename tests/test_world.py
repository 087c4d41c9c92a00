"""The procedural tabletop world: catalogue, geometry, scenes, the camera and the renderer."""

from __future__ import annotations

import hashlib
import json
import math
import subprocess
import sys
import time

import numpy as np
import pytest

from services.world import (
    KINDS,
    CameraPose,
    Lighting,
    RenderEffects,
    Scene,
    SceneError,
    SceneObject,
    Table,
    get_geometry,
    get_kind,
    homography,
    project,
    render_sample,
    render_view,
    sample_scene,
    scene_from_json,
    scene_to_json,
    unproject,
)
from services.world.shapes import N_VARIANTS

PLAIN = Table(texture="plain", colour=(0.8, 0.8, 0.78), colour2=(0.7, 0.7, 0.68), seed=1)


def lone(kind: str, colour: str | None = None, x=0.45, y=0.3, theta=0.0, scale=1.0) -> Scene:
    k = get_kind(kind)
    obj = SceneObject(0, kind, colour or k.default_colour, x, y, theta, scale)
    return Scene(PLAIN, Lighting(), (obj,))


def centroid(mask: np.ndarray) -> np.ndarray:
    ys, xs = np.nonzero(mask)
    return np.array([xs.mean(), ys.mean()])


# ---------------------------------------------------------------------------- catalogue


def test_catalogue_has_the_papers_objects_and_umd_tools() -> None:
    for k in ("apple", "pepper", "lemon", "carrot", "banana", "tennis_ball", "umbrella", "marker"):
        assert k in KINDS
    assert "red" in KINDS["pepper"].colours  # the paper's red pepper
    assert {"red", "blue", "green", "black"} <= set(KINDS["marker"].colours)
    expected = {
        "knife": {"blade": "cut", "handle": "grasp"},
        "mug": {"body": "contain", "handle": "grasp"},
        "spoon": {"bowl": "scoop", "handle": "grasp"},
        "hammer": {"head": "pound", "handle": "grasp"},
        "scissors": {"blades": "cut", "handles": "grasp"},
        "spatula": {"blade": "support", "handle": "grasp"},
    }
    for kind, parts in expected.items():
        assert {p.name: p.affordance for p in KINDS[kind].parts} == parts
    for k in KINDS.values():
        assert k.shapes and k.categories and k.usages and k.colours
    assert "something to write with" in KINDS["marker"].usages


def test_unknown_kind_error_lists_valid_kinds_and_hints() -> None:
    with pytest.raises(KeyError, match="valid kinds: apple"):
        get_kind("durian")
    with pytest.raises(KeyError, match="kind 'pepper' with colour 'red'"):
        get_kind("red_pepper")


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_geometry_has_real_world_size_and_catalogue_parts(kind: str) -> None:
    k = KINDS[kind]
    for colour in k.colours:
        g = get_geometry(kind, colour, 0)
        assert {p.name for p in g.parts} == set(k.part_names)
        assert all(g.part(p.name).affordance == p.affordance for p in k.parts)
        pts = np.concatenate(g.silhouette)
        # The longest extent over orientations (a crescent's chord is its longest extent).
        ext = max(
            np.ptp(pts @ np.array([math.cos(a), math.sin(a)])) for a in np.linspace(0, np.pi, 90)
        )
        lo, hi = k.size_range
        assert 0.85 * lo <= ext <= 1.15 * hi, f"{kind} is {ext:.3f} m, range {k.size_range}"
        # Origin at the centroid (centre of mass for the simulator).
        assert np.linalg.norm(pts.mean(0)) < 0.25 * ext
        assert g.sprite.dtype == np.uint8 and g.sprite.ndim == 3
    # Variants really vary.
    sprites = [get_geometry(kind, None, v).sprite for v in range(N_VARIANTS)]
    assert len({(s.shape, s.tobytes()) for s in sprites}) > 1


def test_geometry_is_cached_and_colour_validated() -> None:
    assert get_geometry("banana", "yellow", 2) is get_geometry("banana", "yellow", 2)
    with pytest.raises(KeyError, match="valid: yellow, green"):
        get_geometry("banana", "purple")


# ---------------------------------------------------------------------------- camera


def test_object_at_the_camera_centre_projects_to_the_image_centre() -> None:
    scene = lone("tennis_ball", x=0.3, y=0.2)
    for size in ((224, 224), (120, 200)):
        cam = CameraPose(0.3, 0.2, heading=0.7, height=0.35)
        view = render_view(scene, cam, size)
        h, w = size
        centre = np.array([(w - 1) / 2, (h - 1) / 2])
        assert np.allclose(project(view.homography, np.array([[0.3, 0.2]])), centre)
        assert np.linalg.norm(centroid(view.object_masks[0]) - centre) < 0.3


def test_heading_sets_the_image_up_direction() -> None:
    scene = lone("tennis_ball", x=0.5, y=0.3)
    # Map view (heading pi/2): +x is to the right of the image.
    up_y = render_view(scene, CameraPose(0.4, 0.3, heading=math.pi / 2), (160, 160))
    c = centroid(up_y.object_masks[0])
    assert c[0] > 100 and abs(c[1] - 79.5) < 0.5
    # Heading 0: the image's up axis points along +x, so the ball is above the centre.
    up_x = render_view(scene, CameraPose(0.4, 0.3, heading=0.0), (160, 160))
    c = centroid(up_x.object_masks[0])
    assert c[1] < 60 and abs(c[0] - 79.5) < 0.5


def test_rotating_the_camera_heading_rotates_the_image_content() -> None:
    rng = np.random.default_rng(4)
    scene = sample_scene(rng, (5, 5))
    cam = CameraPose(0.45, 0.3, heading=0.3, height=0.6)
    turned = CameraPose(0.45, 0.3, heading=0.3 + math.pi / 2, height=0.6)
    a = render_view(scene, cam, (200, 200))
    b = render_view(scene, turned, (200, 200))
    # The camera turns counter-clockwise, so the scene turns clockwise in the image.
    rot = np.rot90(a.labels, k=-1)
    fg = (rot > 0) | (b.labels > 0)
    assert fg.sum() > 1000
    assert ((rot == b.labels) & fg).sum() / fg.sum() > 0.97
    diff = np.abs(np.rot90(a.image, k=-1).astype(int) - b.image.astype(int))
    assert np.median(diff) <= 2


def test_metres_per_pixel_scales_the_view() -> None:
    scene = lone("tennis_ball")
    cam = CameraPose(0.45, 0.3, height=0.4)
    far = render_view(scene, cam, (256, 256), metres_per_pixel=0.002)
    near = render_view(scene, cam, (256, 256), metres_per_pixel=0.001)
    assert far.metres_per_pixel == pytest.approx(0.002)
    ratio = near.object_masks[0].sum() / far.object_masks[0].sum()
    assert ratio == pytest.approx(4.0, rel=0.04)
    diameter = get_kind("tennis_ball").nominal_length
    area = near.object_masks[0].sum()
    assert 2 * math.sqrt(area / math.pi) == pytest.approx(diameter / 0.001, rel=0.03)
    # Without metres_per_pixel the scale follows the height and the field of view.
    lo = render_view(scene, CameraPose(0.45, 0.3, height=0.2), (256, 256))
    hi = render_view(scene, CameraPose(0.45, 0.3, height=0.4), (256, 256))
    assert lo.metres_per_pixel == pytest.approx(hi.metres_per_pixel / 2)


def test_project_unproject_round_trip_and_tilt() -> None:
    cam = CameraPose(0.4, 0.25, heading=1.1, height=0.3, roll=0.1, pitch=-0.15)
    hm = homography(cam, (224, 224))
    pts = np.array([[0.4, 0.25], [0.5, 0.3], [0.35, 0.1]])
    assert np.allclose(unproject(hm, project(hm, pts)), pts)
    # Pitching forward looks ahead: the point below the camera slides toward the image bottom.
    level = project(homography(CameraPose(0.4, 0.25, height=0.3), (224, 224)), pts[:1])
    ahead = project(homography(CameraPose(0.4, 0.25, height=0.3, pitch=0.2), (224, 224)), pts[:1])
    assert ahead[0, 1] > level[0, 1] + 10 and abs(ahead[0, 0] - level[0, 0]) < 1e-6
    with pytest.raises(ValueError, match="top-down camera"):
        CameraPose(0, 0, roll=1.2)
    with pytest.raises(ValueError, match="height must be > 0"):
        CameraPose(0, 0, height=0)


# ---------------------------------------------------------------------------- rendering


def test_rendering_is_deterministic_for_a_seed() -> None:
    a, sa, ca = render_sample(np.random.default_rng(11))
    b, sb, cb = render_sample(np.random.default_rng(11))
    assert sa == sb and ca == cb
    assert np.array_equal(a.image, b.image) and np.array_equal(a.labels, b.labels)
    c, _, _ = render_sample(np.random.default_rng(12))
    assert not np.array_equal(a.image, c.image)
    assert a.image.dtype == np.uint8 and a.image.shape == (224, 224, 3)


@pytest.mark.parametrize("seed", range(6))
def test_masks_are_consistent_with_parts(seed: int) -> None:
    view, scene, _ = render_sample(np.random.default_rng(seed), (160, 160))
    total = np.zeros(view.labels.shape, int)
    for obj in scene.objects:
        om = view.object_masks[obj.id]
        union = np.zeros_like(om)
        for part in get_kind(obj.kind).part_names:
            pm = view.part_masks[(obj.id, part)]
            assert not (pm & ~om).any(), "a part mask leaks out of its object mask"
            assert not (pm & union).any(), "two parts of one object overlap"
            union |= pm
            total += pm
        assert np.array_equal(union, om)
    assert total.max() <= 1
    assert np.array_equal(total > 0, view.labels > 0)


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_a_visible_object_has_non_empty_object_and_part_masks(kind: str) -> None:
    scene = lone(kind, theta=0.4)
    view = render_view(scene, CameraPose(0.45, 0.3, height=0.45), (224, 224))
    assert view.object_masks[0].sum() > 100
    for part in get_kind(kind).part_names:
        assert view.part_masks[(0, part)].sum() > 3, f"{kind}.{part} is invisible"
    # Shaded and textured, not a flat disc: many distinct colours on the object.
    pix = view.image[view.object_masks[0]]
    assert len(np.unique(pix // 8, axis=0)) > 15


def test_occlusion_removes_covered_pixels_from_the_lower_object() -> None:
    banana = SceneObject(0, "banana", "yellow", 0.45, 0.3, 0.0)
    marker = SceneObject(1, "marker", "blue", 0.45, 0.3, math.pi / 2)
    cam = CameraPose(0.45, 0.3, height=0.35)
    alone = render_view(Scene(PLAIN, Lighting(), (banana,)), cam).object_masks[0]
    both = render_view(Scene(PLAIN, Lighting(), (banana, marker)), cam)
    b, m = both.object_masks[0], both.object_masks[1]
    assert not (b & m).any()
    assert m.sum() > 100
    covered = alone & m
    assert covered.sum() > 50
    assert np.array_equal(b, alone & ~m)
    # The other z-order: the banana lies on top and the marker loses pixels instead.
    flipped = render_view(Scene(PLAIN, Lighting(), (marker, banana)), cam)
    assert np.array_equal(flipped.object_masks[0], alone)


def test_occluder_effects_cut_the_masks() -> None:
    scene = lone("spatula")
    cam = CameraPose(0.45, 0.3, height=0.35)
    clean = render_view(scene, cam).object_masks[0]
    fx = RenderEffects(occluders=2)
    for seed in range(10):
        v = render_view(scene, cam, effects=fx, rng=np.random.default_rng(seed))
        if v.object_masks[0].sum() < clean.sum():
            assert not (v.object_masks[0] & ~clean).any()
            break
    else:
        pytest.fail("no occluder ever covered the object")


def test_effects_need_an_rng_and_are_deterministic_with_one() -> None:
    scene = lone("apple")
    cam = CameraPose(0.45, 0.3)
    fx = RenderEffects(noise_sigma=0.02, clutter=3, blur_sigma=1.0, hue_shift=5.0)
    with pytest.raises(ValueError, match="pass rng="):
        render_view(scene, cam, effects=fx)
    a = render_view(scene, cam, effects=fx, rng=np.random.default_rng(1)).image
    b = render_view(scene, cam, effects=fx, rng=np.random.default_rng(1)).image
    c = render_view(scene, cam).image
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    sampled = RenderEffects.sample(np.random.default_rng(0), 1.0)
    assert sampled == RenderEffects.sample(np.random.default_rng(0), 1.0)
    assert RenderEffects.sample(np.random.default_rng(0), 0.0) == RenderEffects()


def test_objects_leaving_the_view_keep_consistent_shading() -> None:
    # An object half out of frame is drawn exactly as when it is fully in view.
    obj = SceneObject(0, "apple", "red", 0.45, 0.3)
    scene = Scene(PLAIN, Lighting(falloff=0.0), (obj,))
    mpp, dx = 0.002, 92
    full = render_view(scene, CameraPose(0.45, 0.3, height=0.3), (200, 200), metres_per_pixel=mpp)
    moved = CameraPose(0.45 + dx * mpp, 0.3, height=0.3)
    shifted = render_view(scene, moved, (200, 200), metres_per_pixel=mpp)
    fm = full.object_masks[0][:, dx:]
    sm = shifted.object_masks[0][:, : 200 - dx]
    assert np.array_equal(fm, sm)
    assert shifted.object_masks[0].sum() < 0.75 * full.object_masks[0].sum()  # partly out
    a = full.image[:, dx:][fm].astype(int)
    b = shifted.image[:, : 200 - dx][sm].astype(int)
    assert np.abs(a - b).max() <= 2


def test_render_speed_is_interactive() -> None:
    scenes = [sample_scene(np.random.default_rng(i), (6, 6)) for i in range(4)]
    cam = CameraPose(0.45, 0.3, height=0.6)
    for s in scenes:
        render_view(s, cam)  # warm the geometry caches
    t = time.perf_counter()
    for s in scenes:
        render_view(s, cam)
    per = (time.perf_counter() - t) / len(scenes)
    # The target is ~10 ms on one core; the bound is loose for a shared CI machine.
    assert per < 0.1, f"render_view took {per * 1000:.1f} ms for 6 objects at 224 px"


# ---------------------------------------------------------------------------- scenes


def test_scene_json_round_trip() -> None:
    scene = sample_scene(np.random.default_rng(3), (4, 6))
    text = scene_to_json(scene)
    back = scene_from_json(text)
    assert back == scene
    assert scene_to_json(back) == text
    assert scene_from_json(json.loads(text)) == scene


def _scene_dict() -> dict:
    return json.loads(scene_to_json(lone("banana")))


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda d: d["objects"][0].update(kind="durian"), r"unknown object kind 'durian'.*apple"),
        (lambda d: d["objects"][0].update(kind="red_pepper"), r"kind 'pepper' with colour 'red'"),
        (
            lambda d: d["objects"][0].update(colour="purple"),
            r"'purple' is not a colour of kind "
            r"'banana'; valid: yellow, green",
        ),
        (lambda d: d["objects"][0].pop("x"), r"objects\[0\]: missing required field\(s\) \['x'\]"),
        (lambda d: d.pop("objects"), r"missing required field 'objects'"),
        (lambda d: d["objects"][0].update(x=1.5), r"off the table; x must be in \[0, 0.9\]"),
        (lambda d: d["objects"][0].update(y=-0.1), r"off the table"),
        (lambda d: d["objects"][0].update(scale=0), r"scale must be in"),
        (lambda d: d["objects"][0].update(theta="north"), r"expected a finite number"),
        (lambda d: d["objects"][0].update(size=3), r"unknown field\(s\) \['size'\]"),
        (lambda d: d["objects"].append(dict(d["objects"][0])), r"id 0 is used twice"),
        (lambda d: d["table"].update(texture="lava"), r"unknown texture 'lava'; valid: wood"),
        (lambda d: d["table"].update(colour=[2, 0, 0]), r"table.colour: colour components"),
        (lambda d: d["lighting"].update(elevation=0.0), r"lighting.elevation must be"),
        (lambda d: d.update(version=9), r"version 9 is not supported"),
    ],
)
def test_scene_validation_errors_are_clear(mutate, message: str) -> None:
    d = _scene_dict()
    mutate(d)
    with pytest.raises(SceneError, match=message):
        scene_from_json(json.dumps(d))


def test_scene_json_syntax_error() -> None:
    with pytest.raises(SceneError, match="does not parse"):
        scene_from_json("{not json")


def test_sample_scene_counts_kinds_and_placement() -> None:
    for seed in range(5):
        rng = np.random.default_rng(seed)
        scene = sample_scene(rng, (3, 5), kinds=["apple", "marker", "knife"])
        assert 3 <= len(scene.objects) <= 5
        assert scene.kinds() <= {"apple", "marker", "knife"}
        # Nothing sticks off the table, and objects barely overlap (rendered top-down).
        view = render_view(
            scene, CameraPose(0.45, 0.3, height=1.0), (300, 450), metres_per_pixel=0.002
        )
        for o in scene.objects:
            tr = o.transform()
            pts = np.concatenate(get_geometry(o.kind, o.colour, o.variant).silhouette)
            w = pts @ tr[:2, :2].T + tr[:2, 2]
            assert w.min() >= 0 and w[:, 0].max() <= 0.9 and w[:, 1].max() <= 0.6
        alone = {
            o.id: render_view(
                Scene(scene.table, scene.lighting, (o,)),
                CameraPose(0.45, 0.3, height=1.0),
                (300, 450),
                metres_per_pixel=0.002,
            )
            .object_masks[o.id]
            .sum()
            for o in scene.objects
        }
        for o in scene.objects:
            assert view.object_masks[o.id].sum() >= 0.7 * alone[o.id]
    with pytest.raises(ValueError, match="n_objects"):
        sample_scene(np.random.default_rng(0), (0, 2))
    with pytest.raises(SceneError, match="unknown object kind"):
        sample_scene(np.random.default_rng(0), (1, 2), kinds=["durian"])


def test_world_imports_neither_torch_nor_pymunk() -> None:
    code = (
        "import sys, services.world, services.world.dataset, services.sim.cli; "
        "print(sorted(m for m in ('torch', 'pymunk') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_renders_match_across_processes() -> None:
    code = (
        "import hashlib, numpy as np; from services.world import render_sample; "
        "v, s, c = render_sample(np.random.default_rng(21), (64, 64)); "
        "print(hashlib.sha256(v.image.tobytes() + v.labels.tobytes()).hexdigest())"
    )
    runs = {
        subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, check=True
        ).stdout.strip()
        for _ in range(2)
    }
    v, _, _ = render_sample(np.random.default_rng(21), (64, 64))
    here = hashlib.sha256(v.image.tobytes() + v.labels.tobytes()).hexdigest()
    assert runs == {here}


def test_with_pose_moves_one_object_and_validates() -> None:
    scene = sample_scene(np.random.default_rng(2), (3, 3))
    moved = scene.with_pose(scene.objects[1].id, 0.2, 0.2, 1.0)
    assert moved.objects[1].x == 0.2 and moved.objects[1].theta == 1.0
    assert moved.objects[0] == scene.objects[0] and moved.objects[2] == scene.objects[2]
    with pytest.raises(SceneError, match="off the table"):
        scene.with_pose(scene.objects[0].id, 2.0, 0.2, 0.0)
    with pytest.raises(KeyError, match="no object 99"):
        scene.with_pose(99, 0.2, 0.2, 0.0)
