"""The composer's per-robot state as a pure core: which constraints a task servos on, the round
target rule, and which mask blob is the target from frame to frame.

The composer service and the sim's in-process harness both run this class, so a grasp in
``promptservo sim run`` and one over the bus choose their constraints and follow their target
the same way. No bus, no clocks, no logging: what is worth logging is returned as
:class:`Note` values (:meth:`ComposerCore.drain_notes`) for the shell to write.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Final

import numpy as np

from services.bus.messages import MaskFrame, TaskSpec, absence_reason
from services.composer.constraints import Composition, Heuristics, compose
from services.composer.registry import DEFAULT_CONSTRAINTS, KINDS, LINE_CONSTRAINTS

__all__ = ["ROUND_ELONGATION", "ComposerCore", "Note", "select_constraints"]

ROUND_ELONGATION: Final = 1.2
"""Mask axis ratio below which a target counts as round: its principal line is noise, so line
constraints are dropped (any heading grasps a disc)."""

_REMEMBER_TASKS: Final = 1024


def select_constraints(
    requested: Sequence[str], elongation: float | None, round_elongation: float = ROUND_ELONGATION
) -> tuple[tuple[str, ...], str]:
    """The constraints to servo on, and a note when some were dropped.

    ``elongation`` is the first frame's mask axis ratio (None if no target was seen: keep the
    request). A round target has no principal line, so the line kinds are dropped when a point
    constraint remains, else the request is kept (and will fail as lost).
    """
    req = tuple(requested)
    if elongation is None or elongation >= round_elongation:
        return req, ""
    kept = tuple(n for n in req if n not in LINE_CONSTRAINTS)
    if not kept:
        return req, ""
    dropped = [n for n in req if n in LINE_CONSTRAINTS]
    return kept, (
        f"target looks round (axis ratio {elongation:.2f} < {round_elongation:g}): "
        f"dropped {', '.join(dropped)} (any heading grasps it)"
    )


@dataclass(frozen=True)
class Note:
    """Something the core decided that a person may want in the log."""

    robot: str
    task_id: str | None
    text: str


@dataclass
class _Track:
    task_id: str | None
    requested: tuple[str, ...]
    constraints: tuple[str, ...] | None = None
    """Decided at the task's first frame with a target (round targets drop line constraints)."""
    direction: np.ndarray | None = None
    point: np.ndarray | None = None


class ComposerCore:
    """Per-robot composition state: each task's constraints, the last principal direction and,
    with ``track_target``, the last principal point (the mask blob nearest it is kept, so a
    segmenter that also lights up another object does not make the servo jump to it)."""

    def __init__(
        self,
        heuristics: Heuristics | None = None,
        threshold: float = 0.5,
        min_support: int = 50,
        round_elongation: float = ROUND_ELONGATION,
        track_target: bool = True,
    ) -> None:
        self.heuristics = heuristics if heuristics is not None else Heuristics()
        self.track_target = track_target
        self.round_elongation = round_elongation
        self.threshold = threshold
        self.min_support = min_support
        self._tasks: dict[str, tuple[str, ...]] = {}
        self._tracks: dict[str, _Track] = {}
        self._unseen: set[str] = set()
        self._notes: list[Note] = []

    def drain_notes(self) -> list[Note]:
        """The notes since the last call (and forget them)."""
        notes, self._notes = self._notes, []
        return notes

    def constraints_of(self, robot: str) -> tuple[str, ...] | None:
        """The constraints the robot's current task servos on, once its first target is seen."""
        track = self._tracks.get(robot)
        return None if track is None else track.constraints

    def on_task(self, spec: TaskSpec) -> None:
        if spec.action != "start":
            return
        names = tuple(spec.constraints) or DEFAULT_CONSTRAINTS
        bad = [n for n in names if n not in KINDS]
        if bad:
            self._notes.append(
                Note(spec.robot, spec.task_id, f"unknown constraints {bad}; using the defaults")
            )
            names = DEFAULT_CONSTRAINTS
        self._tasks[spec.task_id] = names
        if len(self._tasks) > _REMEMBER_TASKS:
            self._tasks.pop(next(iter(self._tasks)))

    def compose(self, mask: MaskFrame) -> Composition:
        """The composition of one mask, with the robot's task state carried forward.

        The first frame where the target is seen decides the constraint set
        (:func:`select_constraints`). A target not found in a map that the segmenter emptied
        because it judged the referent not in view says so (:func:`absence_reason`).
        """
        names = self._tasks.get(mask.task_id or "")
        if names is None:
            names = DEFAULT_CONSTRAINTS
            if mask.task_id and mask.task_id not in self._unseen:
                self._unseen.add(mask.task_id)
                text = f"task {mask.task_id} not seen; composing {','.join(names)}"
                self._notes.append(Note(mask.robot, mask.task_id, text))
        track = self._tracks.get(mask.robot)
        if track is None or track.task_id != mask.task_id or track.requested != names:
            track = _Track(mask.task_id, names)
            self._tracks[mask.robot] = track
        prob = mask.prob.astype(np.float32) / 255.0
        comp = self._compose(prob, track.constraints or names, track)
        if track.constraints is None and comp.features is not None:
            chosen, note = select_constraints(
                names, comp.features.elongation, self.round_elongation
            )
            track.constraints = chosen
            if note:
                self._notes.append(Note(mask.robot, mask.task_id, note))
                comp = self._compose(prob, chosen, track)
        if comp.features is not None:
            track.direction, track.point = comp.features.direction, comp.features.point
        if not comp.found and (why := absence_reason(mask)) is not None:
            comp = replace(comp, reason=why)
        return comp

    def _compose(self, prob: np.ndarray, names: tuple[str, ...], track: _Track) -> Composition:
        return compose(
            prob,
            names,
            self.heuristics,
            threshold=self.threshold,
            min_support=self.min_support,
            largest_component=self.track_target,
            previous_direction=track.direction,
            previous_point=track.point if self.track_target else None,
        )
