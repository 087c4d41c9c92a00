"""Work sharing by rendezvous (highest-random-weight) hashing: which instance owns a robot."""

from __future__ import annotations

import hashlib
from collections.abc import Iterable

__all__ = ["rendezvous_assign", "rendezvous_owner", "rendezvous_score"]

# ------------------------------------------------------------------------------------ sharing


def rendezvous_score(robot: str, instance: str) -> int:
    """Highest-random-weight score of ``instance`` for ``robot``: stable across processes and
    Python versions (blake2b, not ``hash()``, which is salted per process)."""
    digest = hashlib.blake2b(
        f"{instance}\x00{robot}".encode(), digest_size=8, person=b"promptservo"
    ).digest()
    return int.from_bytes(digest, "big")


def rendezvous_owner(robot: str, instances: Iterable[str]) -> str | None:
    """The instance that owns ``robot``: the one with the highest score; None when none live.

    Every instance computes the same answer from the same live set, with no coordination, and
    when an instance leaves only the robots it owned move (each to its runner-up).
    """
    best: tuple[int, str] | None = None
    for inst in instances:
        cand = (rendezvous_score(robot, inst), inst)
        if best is None or cand > best:
            best = cand
    return None if best is None else best[1]


def rendezvous_assign(robots: Iterable[str], instances: Iterable[str]) -> dict[str, str | None]:
    """``robot -> owning instance`` for many robots at once."""
    live = list(instances)
    return {robot: rendezvous_owner(robot, live) for robot in robots}
