"""The honest verdict of a run: what was grasped, what the prompt referred to, and whether the
two are the same object.

The robot's grasp judge (:class:`~services.sim.task.GraspTask`) says whether *an* object was
grasped and carried; the model's masks alone decided which. Only here, after the fact, is the
grasped object compared with the prompt's referent, which comes from ``--target`` or from the
world's description grammar (:func:`services.world.referent.resolve_referent`). So a success
rate counts what the system decided by itself.

``correct`` is True or False when the referent is known, and None when it is not (the prompt
fits several objects, or none of the world's words); for a prompt about an object the scene
lacks, grasping nothing is the correct answer.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

from services.world.referent import Resolution

__all__ = ["ReferentSource", "Verdict", "judge"]

ReferentSource = Literal["target", "grammar"]


@dataclass(frozen=True)
class Verdict:
    success: bool
    """The robot's own judgement: for a grasp task, an object grasped and carried without
    slipping; without a grasp, the servo converged."""
    failure: str | None
    reason: str
    grasped: str | None
    """The object held at the end (``<kind>-<id>``), or None."""
    referent: str | None
    """The prompt's referent (``<kind>-<id>``), or None when absent or unknown."""
    referent_status: str
    """``resolved`` (or given by ``--target``), ``absent`` or ``unknown``."""
    referent_note: str
    correct: bool | None

    def to_json(self) -> dict[str, Any]:
        return {
            "grasped": self.grasped,
            "referent": self.referent,
            "referent_status": self.referent_status,
            "referent_note": self.referent_note,
            "correct": self.correct,
        }


def judge(
    success: bool,
    failure: str | None,
    reason: str,
    *,
    grasp: bool,
    grasped: str | None,
    referent: str | None,
    resolution: Resolution,
) -> Verdict:
    """Combine the robot's judgement with the referent into a :class:`Verdict`.

    ``referent`` is the label of ``resolution.object_id`` (None unless resolved). A task that
    does not grasp cannot be compared (nothing was picked), so its ``correct`` is None.
    """
    status = resolution.status
    correct: bool | None = None
    if grasp and status == "resolved":
        correct = bool(success and grasped is not None and grasped == referent)
    elif grasp and status == "absent":
        correct = grasped is None
    if correct is False and success:
        failure = "wrong_object" if status == "resolved" else "grasped_absent"
        why = (
            f"grasped {grasped}, but the prompt refers to {referent} ({resolution.reason})"
            if status == "resolved"
            else f"grasped {grasped}, but {resolution.reason}"
        )
        reason = f"{reason}; {why}"
    elif correct is None and grasp:
        reason = f"{reason}; whether that is what the prompt meant is unknown: {resolution.reason}"
    return Verdict(
        success=success,
        failure=failure,
        reason=reason,
        grasped=grasped,
        referent=referent,
        referent_status=status,
        referent_note=resolution.reason,
        correct=correct,
    )
