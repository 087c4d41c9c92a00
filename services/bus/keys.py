"""Zenoh key expressions of the promptservo bus, in one place.

Every key is built here so that producers and consumers cannot drift apart on spelling:

* per robot: ``promptservo/robots/<robot>/<topic>`` with ``topic`` one of :data:`TOPICS`
  (``camera``, ``joints``, ``command``, ``mask``, ``constraints``, ``task``, ``status``);
* liveliness: ``promptservo/alive/<service>/<instance>``;
* one-off segmentation (a queryable per segmenter instance): ``promptservo/segment/<instance>``;
* service metadata (a queryable per instance): ``promptservo/info/<service>/<instance>``.

Ids (robots, services, instances) each become exactly one key chunk, so they are validated: a
``/`` would silently move a message to another key, and ``*``, ``$``, ``?``, ``#`` are Zenoh
wildcard or selector syntax. Pure string functions, no Zenoh import.
"""

from __future__ import annotations

import re
from typing import Final

__all__ = [
    "ALIVE",
    "INFO",
    "ORACLE",
    "PREFIX",
    "ROBOTS",
    "SEGMENT",
    "TOPICS",
    "alive_key",
    "alive_pattern",
    "all_robots_key",
    "camera_key",
    "command_key",
    "constraints_key",
    "info_key",
    "info_pattern",
    "joints_key",
    "mask_key",
    "oracle_key",
    "parse_alive_key",
    "parse_info_key",
    "parse_robot_key",
    "parse_segment_key",
    "robot_from_key",
    "robot_key",
    "robot_pattern",
    "segment_key",
    "segment_pattern",
    "status_key",
    "task_key",
    "validate_id",
]

PREFIX: Final = "promptservo"
ROBOTS: Final = f"{PREFIX}/robots"
ALIVE: Final = f"{PREFIX}/alive"
SEGMENT: Final = f"{PREFIX}/segment"
INFO: Final = f"{PREFIX}/info"
ORACLE: Final = f"{PREFIX}/oracle"

TOPICS: Final[tuple[str, ...]] = (
    "camera",
    "joints",
    "command",
    "mask",
    "constraints",
    "task",
    "status",
)
"""Per-robot topics; each is also the ``TYPE`` of the message class carried on it."""

MAX_ID_LENGTH: Final = 64
_ID_RE: Final = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.\-]*")
_SPECIAL: Final = {"/": "'/'", "*": "'*'", "$": "'$'", "?": "'?'", "#": "'#'", " ": "spaces"}


def validate_id(value: object, what: str = "robot id") -> str:
    """Return ``value`` if it is a valid id for one key chunk, else raise ``ValueError``.

    Valid: 1-64 characters from ASCII letters, digits, ``_``, ``-``, ``.``, starting with a letter
    or digit (``arm-1``, ``seg.0``, ``ur5_left``).
    """
    if not isinstance(value, str):
        raise ValueError(f"{what} must be a string, got {type(value).__name__} {value!r}")
    if _ID_RE.fullmatch(value) and len(value) <= MAX_ID_LENGTH:
        return value
    rule = (
        f"use 1-{MAX_ID_LENGTH} characters from letters, digits, '_', '-', '.', starting with a "
        "letter or digit (e.g. 'arm-1')"
    )
    if not value:
        raise ValueError(f"{what} is empty: {rule}")
    found = [name for ch, name in _SPECIAL.items() if ch in value]
    if any(c.isspace() for c in value) and "spaces" not in found:
        found.append("whitespace")
    why = (
        f"it contains {', '.join(found)}, which would split or glob Zenoh keys"
        if found
        else f"it is longer than {MAX_ID_LENGTH} characters"
        if len(value) > MAX_ID_LENGTH
        else "it has characters outside the allowed set"
    )
    raise ValueError(f"{what} {value!r} is not valid: {why}; {rule}")


def _check_topic(topic: str) -> str:
    if topic not in TOPICS:
        raise ValueError(f"unknown robot topic {topic!r}; valid topics: {', '.join(TOPICS)}")
    return topic


def robot_key(robot: str, topic: str) -> str:
    """``promptservo/robots/<robot>/<topic>``."""
    return f"{ROBOTS}/{validate_id(robot)}/{_check_topic(topic)}"


def camera_key(robot: str) -> str:
    """Camera frames of one robot (:class:`~services.bus.messages.CameraFrame`)."""
    return robot_key(robot, "camera")


def joints_key(robot: str) -> str:
    """Measured joint state of one robot (:class:`~services.bus.messages.JointState`)."""
    return robot_key(robot, "joints")


def command_key(robot: str) -> str:
    """Joint targets sent to one robot (:class:`~services.bus.messages.JointCommand`)."""
    return robot_key(robot, "command")


def mask_key(robot: str) -> str:
    """Segmentation of one robot's camera (:class:`~services.bus.messages.MaskFrame`)."""
    return robot_key(robot, "mask")


def constraints_key(robot: str) -> str:
    """Constraint errors for one robot (:class:`~services.bus.messages.Constraints`)."""
    return robot_key(robot, "constraints")


def task_key(robot: str) -> str:
    """Task requests for one robot (:class:`~services.bus.messages.TaskSpec`)."""
    return robot_key(robot, "task")


def status_key(robot: str) -> str:
    """Task progress of one robot (:class:`~services.bus.messages.TaskStatus`)."""
    return robot_key(robot, "status")


def all_robots_key(topic: str) -> str:
    """``promptservo/robots/*/<topic>``: subscribe to one topic of every robot."""
    return f"{ROBOTS}/*/{_check_topic(topic)}"


def robot_pattern(robot: str) -> str:
    """``promptservo/robots/<robot>/*``: every topic of one robot (for logging and tools)."""
    return f"{ROBOTS}/{validate_id(robot)}/*"


def parse_robot_key(key: object) -> tuple[str, str]:
    """``promptservo/robots/<robot>/<topic>`` -> ``(robot, topic)``; ``ValueError`` otherwise."""
    text = str(key)
    parts = text.split("/")
    if len(parts) != 4 or "/".join(parts[:2]) != ROBOTS:
        raise ValueError(f"{text!r} is not a robot key of the form {ROBOTS}/<robot>/<topic>")
    robot, topic = parts[2], parts[3]
    validate_id(robot)
    _check_topic(topic)
    return robot, topic


def robot_from_key(key: object) -> str:
    """The robot id in a concrete robot key (e.g. a received sample's ``key_expr``)."""
    return parse_robot_key(key)[0]


def alive_key(service: str, instance: str) -> str:
    """``promptservo/alive/<service>/<instance>``: the liveliness token of one instance."""
    return f"{ALIVE}/{validate_id(service, 'service name')}/{validate_id(instance, 'instance id')}"


def alive_pattern(service: str | None = None) -> str:
    """Liveliness tokens of every instance of ``service``, or of every service when None."""
    if service is None:
        return f"{ALIVE}/*/*"
    return f"{ALIVE}/{validate_id(service, 'service name')}/*"


def _parse_two(key: object, base: str, names: str) -> tuple[str, str]:
    text = str(key)
    head = base + "/"
    parts = text[len(head) :].split("/") if text.startswith(head) else []
    if len(parts) != 2:
        raise ValueError(f"{text!r} is not a key of the form {base}/{names}")
    return validate_id(parts[0], "service name"), validate_id(parts[1], "instance id")


def parse_alive_key(key: object) -> tuple[str, str]:
    """``promptservo/alive/<service>/<instance>`` -> ``(service, instance)``."""
    return _parse_two(key, ALIVE, "<service>/<instance>")


def segment_key(instance: str) -> str:
    """``promptservo/segment/<instance>``: the one-off segmentation queryable of an instance.

    Per-instance keys (rather than one shared key) let the caller pick a live instance itself,
    because Zenoh's ``BEST_MATCHING`` target does not spread queries over replicas.
    """
    return f"{SEGMENT}/{validate_id(instance, 'instance id')}"


def segment_pattern() -> str:
    """``promptservo/segment/*``: every segmentation queryable."""
    return f"{SEGMENT}/*"


def parse_segment_key(key: object) -> str:
    """``promptservo/segment/<instance>`` -> ``instance``."""
    text = str(key)
    head = SEGMENT + "/"
    rest = text[len(head) :] if text.startswith(head) else ""
    if not rest or "/" in rest:
        raise ValueError(f"{text!r} is not a key of the form {SEGMENT}/<instance>")
    return validate_id(rest, "instance id")


def oracle_key(robot: str) -> str:
    """``promptservo/oracle/<robot>``: the simulator's ground-truth segmentation queryable of one
    robot (``segmenter --oracle``; debugging only)."""
    return f"{ORACLE}/{validate_id(robot)}"


def info_key(service: str, instance: str) -> str:
    """``promptservo/info/<service>/<instance>``: metadata queryable of one instance."""
    return f"{INFO}/{validate_id(service, 'service name')}/{validate_id(instance, 'instance id')}"


def info_pattern(service: str | None = None) -> str:
    """Metadata queryables of every instance of ``service`` (or of every service)."""
    if service is None:
        return f"{INFO}/*/*"
    return f"{INFO}/{validate_id(service, 'service name')}/*"


def parse_info_key(key: object) -> tuple[str, str]:
    """``promptservo/info/<service>/<instance>`` -> ``(service, instance)``."""
    return _parse_two(key, INFO, "<service>/<instance>")
