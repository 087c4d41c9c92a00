"""The composer's pure core: the constraint registry (one place that knows the kinds), the
per-robot core that the service and the sim's harness share, and the wire form both ways."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from services.bus.messages import MaskFrame, TaskSpec, decode, encode
from services.composer import registry
from services.composer.constraints import compose
from services.composer.registry import (
    CONSTRAINTS,
    DEFAULT_CONSTRAINTS,
    KINDS,
    LINE_CONSTRAINTS,
    ConstraintKind,
)
from services.composer.tracking import ComposerCore
from services.composer.wire import from_message, to_message

H = W = 128


def _bar(cx: int = 60, cy: int = 50, half_w: int = 6, half_h: int = 30) -> np.ndarray:
    yy, xx = np.mgrid[:H, :W]
    return ((abs(xx - cx) <= half_w) & (abs(yy - cy) <= half_h)).astype(np.float32)


def _mask(prob: np.ndarray, task: str = "t1") -> MaskFrame:
    return MaskFrame(robot="r1", frame_id=3, source_frame_id=3, source_stamp_ns=5,
                     prob=(prob * 255).astype(np.uint8), prompt="x", segmenter="s",
                     latency_ms=0.0, task_id=task)  # fmt: skip


def test_the_registry_holds_the_papers_four_kinds_and_the_one_default() -> None:
    assert CONSTRAINTS == ("p2p", "p2l", "l2l", "par")
    assert {"p2l", "l2l", "par"} == LINE_CONSTRAINTS
    assert [len(KINDS[n].labels) for n in CONSTRAINTS] == [2, 1, 2, 1]
    from services.gateway.settings import DEFAULT_CONSTRAINTS as gateway_default
    from services.sim.task import TaskConfig

    assert gateway_default is DEFAULT_CONSTRAINTS
    assert TaskConfig().constraints == DEFAULT_CONSTRAINTS == ("p2p", "par")


def test_a_new_kind_is_one_registry_entry(monkeypatch: pytest.MonkeyPatch) -> None:
    """Nothing switches on names: a kind added to the registry composes, labels and weighs
    itself with no other change."""

    def height(g: registry.Geometry) -> tuple[list[float], list]:
        return [float(g.target.point[1] - g.ee_point[1])], []

    extra = ConstraintKind("p2h", ("p2h",), (True,), False, ("ee",), False, height)
    monkeypatch.setitem(registry.KINDS, "p2h", extra)  # type: ignore[arg-type]
    comp = compose(_bar(), ["p2h", "par"])
    assert comp.labels == ("p2h", "par") and comp.found
    assert comp.pixel_components.tolist() == [True, False]
    assert comp.raw[0] == pytest.approx(comp.features.point[1] - 0.8 * H)


def test_the_core_drops_line_constraints_for_a_round_target_and_says_so() -> None:
    core = ComposerCore()
    core.on_task(TaskSpec(robot="r1", frame_id=0, task_id="t1", prompt="x",
                          constraints=("p2p", "par")))  # fmt: skip
    yy, xx = np.mgrid[:H, :W]
    disc = (((xx - 64) ** 2 + (yy - 40) ** 2) <= 15**2).astype(np.float32)
    comp = core.compose(_mask(disc))
    assert comp.constraints == ("p2p",) and core.constraints_of("r1") == ("p2p",)
    notes = core.drain_notes()
    assert len(notes) == 1 and "round" in notes[0].text and notes[0].task_id == "t1"
    assert core.drain_notes() == []


def test_the_core_names_unknown_constraints_and_unseen_tasks_in_notes() -> None:
    core = ComposerCore()
    core.on_task(TaskSpec(robot="r1", frame_id=0, task_id="t1", prompt="x",
                          constraints=("p2p", "xyz")))  # fmt: skip
    assert core.compose(_mask(_bar())).constraints == DEFAULT_CONSTRAINTS
    assert core.compose(_mask(_bar(), task="t9")).constraints == DEFAULT_CONSTRAINTS
    texts = [n.text for n in core.drain_notes()]
    assert any("unknown constraints" in t for t in texts) and any("t9" in t for t in texts)


@pytest.mark.parametrize("names", [("p2p", "par"), ("p2l",), ("l2l", "par"), ("p2p", "l2l")])
def test_the_wire_form_round_trips_what_the_overlay_draws(names: tuple[str, ...]) -> None:
    mask = _mask(_bar())
    comp = compose(mask.prob.astype(np.float32) / 255.0, names)
    msg = decode(encode(to_message(mask, comp, 7, stamp_ns=11)))
    back = from_message(msg)
    assert back.image_shape == (H, W) and back.labels == comp.labels
    assert np.allclose(back.raw, comp.raw) and back.pixel_components.tolist() == list(
        comp.pixel_components
    )
    assert set(back.keypoints.points) == set(comp.keypoints.points)
    for name, p in comp.keypoints.points.items():
        assert np.allclose(back.keypoints.points[name], p[:2])
    twice = from_message(msg, scale=2)
    assert twice.image_shape == (2 * H, 2 * W)
    assert np.allclose(twice.keypoints.points["target"], 2 * comp.keypoints.points["target"])
    lost = from_message(to_message(mask, compose(np.zeros((H, W), np.float32), names), 8))
    assert not lost.found and lost.raw is None and lost.reason.startswith("target lost")


def test_a_map_emptied_by_the_presence_gate_says_the_model_judged_the_referent_absent() -> None:
    core = ComposerCore()
    core.on_task(TaskSpec(robot="r1", frame_id=0, task_id="t1", prompt="a stapler"))
    empty = np.zeros((H, W), np.float32)

    def judged(prob: np.ndarray, presence: float) -> MaskFrame:
        return replace(_mask(prob), prompt="a stapler", presence=presence, presence_threshold=0.138)

    comp = core.compose(judged(empty, 0.021))
    assert not comp.found
    assert comp.reason == "the segmenter judged 'a stapler' not in view (presence 0.021 < 0.138)"
    wire = to_message(judged(empty, 0.021), comp, frame_id=9)
    assert wire.reason.startswith("target lost: the segmenter judged 'a stapler' not in view")
    # judged present yet empty (a map thresholded away): the geometric reason stands
    assert "no pixels above" in core.compose(judged(empty, 0.6)).reason
    # without a presence head nothing is judged: the same empty map, the geometric reason
    assert "no pixels above" in core.compose(_mask(empty)).reason
    # a visible target is composed whatever presence says (the gate, not the composer, decides)
    assert core.compose(judged(_bar(), 0.01)).found
