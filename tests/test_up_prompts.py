"""No prompt crashes anything (issue 12, point 5): through a real `promptservo up`, prompts that
name no object, several objects, only non-ASCII text or a word the world does not know each
end in a clear state with a reason, every process stays alive, and a sensible prompt still
succeeds afterwards."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from test_bus_fuzz import SERVICES, Up, http, join

from services.bus.runtime import LivelinessWatcher

pytestmark = [pytest.mark.timeout(420), pytest.mark.slow]

HOSTILE_PROMPTS = [
    "0",
    "the curved yellow fruit",  # words the sim's old keyword matcher did not know
    "the yellow fruit on the left",
    "the apple and the banana and the marker",
    "香蕉をつかんで",
    "🍌🍌🍌",
    "the laptop",
    "'; DROP TABLE tasks; --",
]
TERMINAL = ("succeeded", "failed", "cancelled")


def wait_end(base: str, tid: str, up: Up, timeout: float = 60.0) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        code, task = http("GET", f"{base}/v1/tasks/{tid}")
        assert code == 200, task
        if task["state"] in TERMINAL:
            return task
        assert time.monotonic() < deadline, f"task {tid} did not end: {task}\n{up.tail()}"
        time.sleep(0.2)


def test_prompts_about_nothing_end_clearly_and_nothing_dies(tmp_path: Path) -> None:
    up = Up(tmp_path)
    session = None
    watchers: list[LivelinessWatcher] = []
    try:
        session, watchers = join(up)
        base = f"http://127.0.0.1:{up.gport}"
        deadline = time.monotonic() + 30
        while not any(r["connected"] for r in http("GET", f"{base}/v1/robots")[1] or []):
            assert time.monotonic() < deadline, f"no robot connected\n{up.tail()}"
            time.sleep(0.2)
        ended = []
        for prompt in HOSTILE_PROMPTS:
            code, task = http("POST", f"{base}/v1/tasks", {"prompt": prompt, "grasp": True})
            assert code == 202, (prompt, task)
            task = wait_end(base, task["id"], up)
            assert task["reason"], (prompt, task)
            ended.append((prompt, task["state"], task["reason"]))
        for prompt, state, reason in ended:
            print(f"{prompt!r}: {state}: {reason}")
        assert up.proc.poll() is None, f"`up` stopped\n{up.tail()}"
        for w, (service, inst) in zip(watchers, SERVICES.items(), strict=True):
            assert inst in w.instances, f"{service} died\n{up.tail()}"
        tracebacks = [ln for ln in up.lines if "Traceback" in ln]
        assert not tracebacks, up.tail(200)
        code, task = http("POST", f"{base}/v1/tasks", {"prompt": "grasp the yellow banana"})
        assert code == 202, task
        task = wait_end(base, task["id"], up, 120)
        assert task["state"] == "succeeded", f"{task}\n{up.tail()}"
    finally:
        for w in watchers:
            w.close()
        if session is not None:
            session.close()
        code = up.stop()
    assert code == 0, up.tail()
