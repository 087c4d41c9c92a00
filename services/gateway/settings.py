"""What the gateway app is told at construction: timeouts, limits, which services it needs.

Plain data, validated once, so a bad value fails at start with a message instead of as odd
behaviour later. Where the app listens (host, port) is the command line's business, not the
app's; how it joins the bus is :class:`services.bus.session.BusSettings`.
"""

from __future__ import annotations

import math
import unicodedata
from dataclasses import dataclass
from typing import Final

from services.bus import keys
from services.composer.registry import DEFAULT_CONSTRAINTS  # the one definition

__all__ = [
    "DEFAULT_CONSTRAINTS",
    "DEFAULT_DB",
    "DEFAULT_REQUIRED_SERVICES",
    "DEFAULT_WATCHED_SERVICES",
    "ENV_DB",
    "MAX_PROMPT_LENGTH",
    "PROMPT_PATTERN",
    "GatewaySettings",
    "prompt_problem",
    "strip_prompt",
]

MAX_PROMPT_LENGTH: Final = 200
"""Longest prompt accepted, in characters: CLIP's text encoder reads 77 tokens, and a referring
expression that needs more than about 200 characters is almost certainly not one."""


PROMPT_PATTERN: Final = r"^[^\x00-\x1f\x7f-\x9f]*[^\s\x00-\x1f\x7f-\x9f][^\x00-\x1f\x7f-\x9f]*$"
"""The OpenAPI ``pattern`` of a prompt: something not blank, and no control characters (what
:func:`prompt_problem` checks, so generated clients and fuzzers know it too)."""


PROMPT_SPACE: Final = (
    " \t\n\v\f\r\u00a0\u1680\u2000\u2001\u2002\u2003\u2004\u2005\u2006\u2007\u2008"
    "\u2009\u200a\u2028\u2029\u202f\u205f\u3000\ufeff"
)
"""What is stripped around a prompt: the white space of ECMA-262's ``\\s``, the one the OpenAPI
``pattern`` uses. Python's ``str.strip()`` differs (it strips the controls U+001C-U+001F and
U+0085, and keeps U+FEFF), which would accept prompts the schema refuses."""


def strip_prompt(value: str) -> str:
    """``value`` without surrounding white space (:data:`PROMPT_SPACE`)."""
    return value.strip(PROMPT_SPACE)


def prompt_problem(raw: str) -> str | None:
    """Why ``raw`` (as received) cannot be a prompt, or None; the prompt is then
    :func:`strip_prompt` of it.

    Control characters (NUL, escapes, tabs, line breaks: category Cc, anywhere, surrounding or
    not) and lone surrogates (Cs) are refused: a referring expression never holds them, and
    downstream they break logs, file names and the tokenizer.
    """
    for i, ch in enumerate(raw):
        if unicodedata.category(ch) in ("Cc", "Cs"):
            return (
                f"prompt holds the control character U+{ord(ch):04X} at position {i}; send "
                "plain text (no NUL, escapes, tabs or line breaks)"
            )
    text = strip_prompt(raw)
    if not text:
        return "prompt is empty: say what to look for, e.g. 'the yellow banana'"
    if len(text) > MAX_PROMPT_LENGTH:
        return (
            f"prompt has {len(text)} characters; at most {MAX_PROMPT_LENGTH} are accepted "
            "(a referring expression, not a paragraph)"
        )
    return None


DEFAULT_REQUIRED_SERVICES: Final[tuple[str, ...]] = ("segmenter", "composer", "servo")
"""A task needs all three: masks, then constraint errors, then joint commands."""

DEFAULT_WATCHED_SERVICES: Final[tuple[str, ...]] = (
    "segmenter",
    "composer",
    "servo",
    "sim",
    "gateway",
)
"""Services listed by ``GET /v1/services`` (each gets a liveliness watcher)."""


ENV_DB: Final = "PROMPTSERVO_DB"
DEFAULT_DB: Final = "runs/gateway.sqlite3"
"""Where the gateway keeps its tasks (:mod:`services.gateway.store`) unless told otherwise."""


def _positive(value: float, name: str, *, zero_ok: bool = False) -> float:
    ok = math.isfinite(value) and (value >= 0 if zero_ok else value > 0)
    if not ok:
        bound = ">= 0 (0 turns it off)" if zero_ok else "> 0"
        raise ValueError(f"gateway setting {name} must be a finite number {bound}, got {value}")
    return float(value)


@dataclass(frozen=True)
class GatewaySettings:
    """Behaviour of the gateway app (see :func:`services.gateway.app.create_app`)."""

    required_services: tuple[str, ...] = DEFAULT_REQUIRED_SERVICES
    """``POST /v1/tasks`` answers 503 while any of these has no live instance."""
    robot_timeout_s: float = 3.0
    """A robot counts as connected while its last joint state is at most this old."""
    ack_timeout_s: float = 10.0
    """A queued task that no servo acknowledges (with any TaskStatus) within this long fails;
    a cancel the servo does not confirm within this long is recorded as cancelled anyway."""
    status_timeout_s: float = 30.0
    """An active task whose servo goes silent this long fails (0: wait forever)."""
    max_tasks: int = 10_000
    """Tasks kept in memory; beyond it the oldest finished ones are forgotten."""
    max_history: int = 5_000
    """Rows of error history kept per task (the newest)."""
    sweep_interval_s: float = 0.5
    """How often the app checks the timeouts above in the background."""

    def __post_init__(self) -> None:
        for name in self.required_services:
            keys.validate_id(name, "service name")
        object.__setattr__(self, "required_services", tuple(self.required_services))
        _positive(self.robot_timeout_s, "robot_timeout_s")
        _positive(self.ack_timeout_s, "ack_timeout_s")
        _positive(self.status_timeout_s, "status_timeout_s", zero_ok=True)
        _positive(self.sweep_interval_s, "sweep_interval_s")
        if self.max_tasks < 1 or self.max_history < 1:
            raise ValueError(
                f"gateway settings max_tasks and max_history must be >= 1, got "
                f"{self.max_tasks} and {self.max_history}"
            )
