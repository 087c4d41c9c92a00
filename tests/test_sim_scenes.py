"""Grasp scenes (seed and JSON, validation, targets, start poses) and the grasp task's rules."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from services.composer.tracking import select_constraints
from services.sim.arm import ArmGeometry, forward_kinematics
from services.sim.camera_rig import EyeInHandCamera
from services.sim.scenes import (
    OBJECT_GAP,
    GraspScene,
    TargetError,
    _hull_distance,
    grasp_scene_from_json,
    grasp_width,
    hull,
    load_grasp_scene,
    sample_grasp_scene,
    sample_view_pose,
    visible_ids,
)
from services.sim.task import FAILURES, GraspTask, Phase, TaskConfig
from services.world import ROBOT_KINDS, SceneError


@pytest.fixture(scope="module")
def seed_scenes() -> list[GraspScene]:
    return [sample_grasp_scene(s) for s in range(4)]


def test_seed_scenes_hold_reachable_separate_gripper_sized_robot_objects(seed_scenes) -> None:
    geom = ArmGeometry()
    for gs in seed_scenes:
        objs = gs.scene.objects
        assert 3 <= len(objs) <= 6 and gs.source.startswith("seed:")
        kinds = [o.kind for o in objs]
        assert set(kinds) <= set(ROBOT_KINDS) and len(set(kinds)) == len(kinds)
        assert gs.graspable_ids() == [o.id for o in objs]
        for o in objs:
            assert grasp_width(o) <= geom.gripper.max_opening - 0.01
        hulls = [hull(o) for o in objs]
        for i in range(len(hulls)):
            for j in range(i + 1, len(hulls)):
                assert _hull_distance(hulls[i], hulls[j]) >= OBJECT_GAP - 1e-9


def test_seed_scenes_are_deterministic() -> None:
    a, b = sample_grasp_scene(11), sample_grasp_scene(11)
    assert a == b and a != sample_grasp_scene(12)


def test_the_start_pose_is_the_scenes_and_shows_three_objects_or_more(seed_scenes) -> None:
    geom, cam = ArmGeometry(), EyeInHandCamera()
    for gs in seed_scenes:
        assert gs.q0 is not None and geom.within_limits(np.asarray(gs.q0))
        pose = forward_kinematics(geom, np.asarray(gs.q0))
        seen = visible_ids(gs.scene, pose, cam)
        assert len(seen) >= 3
        view = cam.render(gs.scene, pose)
        for i in seen:
            px = cam.project(pose, hull(gs.scene.object(i)))
            assert px.min() >= 0 and px[:, 0].max() <= 223 and px[:, 1].max() <= 223
            assert view.visible_pixels()[i] > 200


def test_a_scene_without_q0_gets_a_view_drawn_from_its_seed(seed_scenes) -> None:
    geom, cam = ArmGeometry(), EyeInHandCamera()
    scene = seed_scenes[0].scene
    a = sample_view_pose(scene, geom, cam, np.random.default_rng(3))
    assert np.array_equal(a, sample_view_pose(scene, geom, cam, np.random.default_rng(3)))
    assert len(visible_ids(scene, forward_kinematics(geom, a), cam)) >= 1


def test_missing_target_kind_is_a_clear_error_listing_the_scene(seed_scenes) -> None:
    gs = seed_scenes[1]
    absent = sorted(set(ROBOT_KINDS) - set(gs.kinds()))[0]
    with pytest.raises(TargetError, match=f"has no '{absent}'") as exc:
        gs.target_id(absent)
    for kind in gs.kinds():
        assert kind in str(exc.value)
    with pytest.raises(TargetError, match="did you mean 'tennis_ball'"):
        gs.target_id("tennis ball")
    present = gs.scene.objects[0]
    assert gs.target_id(present.kind) == present.id


def _scene_json(**overrides) -> dict:
    d = {
        "objects": [
            {"kind": "banana", "colour": "yellow", "pose": [0.45, 0.38, 0.3]},
            {"id": 7, "kind": "marker", "colour": "red", "x": 0.25, "y": 0.2},
        ],
        "q0": [0.2, -1.1, 0.4],
        "seed": 3,
    }
    d.update(overrides)
    return d


def test_scene_json_round_trip_and_file_loading(tmp_path: Path) -> None:
    gs = grasp_scene_from_json(json.dumps(_scene_json()), "mine.json")
    assert [o.id for o in gs.scene.objects] == [0, 7] and gs.q0 == (0.2, -1.1, 0.4)
    assert gs.scene.object(0).theta == 0.3 and gs.seed == 3
    path = tmp_path / "scene.json"
    path.write_text(json.dumps(gs.to_dict()))
    again = load_grasp_scene(str(path))
    assert again.scene == gs.scene and again.q0 == gs.q0 and again.source == str(path)
    assert load_grasp_scene("seed:2") == sample_grasp_scene(2)


@pytest.mark.parametrize(
    "mutate,message",
    [
        (lambda d: d.update(q0=[0.1, 0.2]), "q0 must be a list of 3"),
        (lambda d: d.update(q0=[3.0, 0.0, 0.0]), "outside the joint limits"),
        (lambda d: d.update(q0=[0.0, "a", 0.0]), r"q0\[1\]: expected a finite number"),
        (lambda d: d.update(seed=-1), "seed must be an integer"),
        (lambda d: d.update(objects=[]), "no objects"),
        (lambda d: d.update(camera=1), r"unknown field\(s\) \['camera'\]"),
        (lambda d: d["objects"][0].update(x=0.1), "gives both pose and"),
        (lambda d: d["objects"][0].update(pose=[0.1]), r"pose must be \[x, y\]"),
        (lambda d: d["objects"][0].update(kind="teapot"), "unknown object kind 'teapot'"),
        (lambda d: d["objects"][1].update(colour="gold"), "not a colour of kind 'marker'"),
        (lambda d: d["objects"][1].update(x=2.0), "off the table"),
        (lambda d: d["objects"][1].update(x=0.46, y=0.37), "overlap"),
        (lambda d: d["objects"][1].update(id=0), "used twice"),
    ],
)
def test_scene_json_validation_errors_are_clear(mutate, message: str) -> None:
    d = _scene_json()
    mutate(d)
    with pytest.raises(SceneError, match=message):
        grasp_scene_from_json(json.dumps(d), "bad.json")


def test_bad_scene_specs() -> None:
    with pytest.raises(SceneError, match="the seed must be an integer"):
        load_grasp_scene("seed:abc")
    with pytest.raises(SceneError, match="neither seed:S nor an existing JSON file"):
        load_grasp_scene("/nonexistent/scene.json")
    with pytest.raises(SceneError, match="does not parse"):
        grasp_scene_from_json("{nope", "x.json")


# ------------------------------------------------------------------------ the task's rules


def test_a_grasp_succeeds_only_when_every_check_holds() -> None:
    t = GraspTask()
    assert t.servo_ended("converged", "|e| small") is Phase.LOWER
    assert t.lowered(()) is Phase.CLOSE
    assert t.closed("3", "holding") is Phase.LIFT and t.held == "3"
    assert t.lifted() is Phase.CARRY
    assert t.carried("3", 0.001, 0.01) is Phase.SUCCEEDED
    assert t.outcome.success and t.outcome.failure is None
    assert [p for p, _ in t.history] == ["servo", "lower", "close", "lift", "carry", "succeeded"]


def _fail(steps) -> str:
    t = GraspTask(TaskConfig())
    for name, args in steps:
        getattr(t, name)(*args)
    assert t.phase is Phase.FAILED and not t.outcome.success
    assert t.outcome.failure in FAILURES and t.outcome.reason
    return t.outcome.failure


def test_every_other_ending_fails_with_its_reason() -> None:
    conv = ("servo_ended", ("converged", "ok"))
    low, grab, lift = ("lowered", ((),)), ("closed", ("3", "ok")), ("lifted", ())
    assert _fail([("servo_ended", ("target_lost", "gone"))]) == "target_lost"
    assert _fail([("servo_ended", ("failed", "stall"))]) == "controller_failed"
    assert _fail([("servo_ended", ("failed", "stall", True))]) == "out_of_reach"
    assert _fail([conv, ("lowered", (("1",),))]) == "blocked"
    assert _fail([conv, low, ("closed", (None, "closed on nothing"))]) == "closed_on_nothing"
    assert "wrong_object" not in FAILURES  # the robot cannot know: the verdict decides
    assert _fail([conv, low, grab, lift, ("no_carry_path", ("IK",))]) == "out_of_reach"
    assert _fail([conv, low, grab, lift, ("carried", (None, 0.0, 0.0))]) == "dropped"
    assert _fail([conv, low, grab, lift, ("carried", ("3", 0.02, 0.0))]) == "slipped"
    assert _fail([conv, low, grab, lift, ("carried", ("3", 0.0, 0.2))]) == "slipped"
    with pytest.raises(RuntimeError, match="not 'close'"):
        GraspTask().closed("3", "")


def test_line_constraints_are_dropped_only_for_round_targets() -> None:
    assert select_constraints(("p2p", "par"), 3.0, 1.2) == (("p2p", "par"), "")
    assert select_constraints(("p2p", "par"), None, 1.2) == (("p2p", "par"), "")
    kept, note = select_constraints(("p2p", "par"), 1.03, 1.2)
    assert kept == ("p2p",) and "round" in note and "par" in note
    assert select_constraints(("par",), 1.03, 1.2)[0] == ("par",)  # nothing left: keep
    with pytest.raises(ValueError, match="unknown constraint"):
        TaskConfig(constraints=("p2p", "pp"))
    assert math.isclose(TaskConfig().carry_distance, 0.10)
