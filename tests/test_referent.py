"""The referent of free-form prompts by the world's grammar, and the honest verdict built on it.
The prompts are worded as people type them, not as the templates are."""

from __future__ import annotations

import pytest

from services.sim.verdict import judge
from services.world.referent import Resolution, resolve_referent
from services.world.scene import Scene, SceneObject, Table

SCENE = Scene(
    table=Table(),
    objects=(
        SceneObject(0, "banana", "yellow", 0.30, 0.30, 0.0),
        SceneObject(1, "apple", "red", 0.45, 0.30, 0.0),
        SceneObject(2, "apple", "green", 0.60, 0.30, 0.0),
        SceneObject(3, "marker", "blue", 0.40, 0.45, 0.0),
        SceneObject(4, "lemon", "yellow", 0.70, 0.45, 0.0),
    ),
)
# image (u, v) of each object's centre in a start view: left to right 0, 3, 1, 2, 4
POSITIONS = {
    0: (20.0, 100.0),
    3: (60.0, 40.0),
    1: (100.0, 120.0),
    2: (150.0, 90.0),
    4: (200.0, 50.0),
}


def ref(prompt: str) -> Resolution:
    return resolve_referent(SCENE, prompt, positions=POSITIONS)


@pytest.mark.parametrize(
    ("prompt", "expected"),
    [
        ("grasp the yellow banana", 0),
        ("Please pick up the BANANA!!", 0),
        ("bananas", 0),
        ("the curved fruit", 0),  # category + shape
        ("something to write with", 3),  # use
        ("the pen", 3),  # synonym
        ("the blue thing", 3),  # colour alone
        ("the red apple", 1),
        ("the green apple", 2),
        ("the apple on the left", 1),  # relative position in the start view
        ("the rightmost apple", 2),
        ("the cap of the marker", 3),  # part + name
        ("something sour", 4),
    ],
)
def test_prompts_people_type_resolve_to_their_object(prompt: str, expected: int) -> None:
    r = ref(prompt)
    assert r.status == "resolved" and r.object_id == expected, r


@pytest.mark.parametrize(
    "prompt", ["the scissors", "a knife to cut with", "the purple apple", "the black thing"]
)
def test_prompts_about_what_the_scene_lacks_are_absent(prompt: str) -> None:
    r = ref(prompt)
    assert r.status == "absent" and r.object_id is None and r.reason, r


@pytest.mark.parametrize(
    "prompt", ["0", "", "   ", "the laptop", "香蕉", "the apple", "the fruit", "banan", "\x00\x01"]
)
def test_prompts_that_single_nothing_out_are_unknown_or_absent_never_a_guess(prompt: str) -> None:
    r = ref(prompt)
    assert r.object_id is None and r.status in ("unknown", "absent") and r.reason, r


def test_a_relation_names_its_referent_first_and_a_conjunction_stays_undecided() -> None:
    r = ref("the banana next to the blue marker")
    assert r.status == "resolved" and r.object_id == 0, r  # the colour is the marker's
    assert ref("the green apple near the lemon").object_id == 2
    both = ref("the banana and the marker")
    assert both.status == "unknown" and set(both.candidates) == {0, 3}


def test_the_verdict_compares_what_was_grasped_with_the_referent() -> None:
    resolved = ref("the red apple")
    ok = judge(True, None, "carried", grasp=True, grasped="apple-1", referent="apple-1",
               resolution=resolved)  # fmt: skip
    assert ok.correct is True and ok.failure is None
    wrong = judge(True, None, "carried", grasp=True, grasped="apple-2", referent="apple-1",
                  resolution=resolved)  # fmt: skip
    assert wrong.success and wrong.correct is False and wrong.failure == "wrong_object"
    assert "apple-1" in wrong.reason
    lost = judge(False, "target_lost", "lost", grasp=True, grasped=None, referent="apple-1",
                 resolution=resolved)  # fmt: skip
    assert lost.correct is False and lost.failure == "target_lost"


def test_the_verdict_for_absent_and_unknown_referents() -> None:
    absent = ref("the scissors")
    assert judge(False, "target_lost", "lost", grasp=True, grasped=None, referent=None,
                 resolution=absent).correct is True  # fmt: skip
    bad = judge(True, None, "carried", grasp=True, grasped="lemon-4", referent=None,
                resolution=absent)  # fmt: skip
    assert bad.correct is False and bad.failure == "grasped_absent"
    unknown = ref("the fruit")
    v = judge(True, None, "carried", grasp=True, grasped="lemon-4", referent=None,
              resolution=unknown)  # fmt: skip
    assert v.correct is None and "unknown" in v.reason and v.to_json()["grasped"] == "lemon-4"
    no_grasp = judge(True, None, "converged", grasp=False, grasped=None, referent="apple-1",
                     resolution=ref("the red apple"))  # fmt: skip
    assert no_grasp.correct is None
