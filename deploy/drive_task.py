#!/usr/bin/env python3
"""Drive one task through a running promptservo gateway, the way an integrator would.

Waits until the gateway is healthy, every required service is live and a robot is connected;
with ``--check-auth`` shows that ``/v1/`` refuses a request without the API key; then posts the
task, follows it to its end and prints one JSON line (the final task) last. Exit status 0 when
the task succeeded, 1 when it ended otherwise or a wait ran out, 2 on bad arguments.

``make compose-test`` runs it against the Docker stack; ``tests/test_compose.py`` against the
same topology started as local processes. Standard library only: it runs on any host with
Python 3.9+, nothing of promptservo installed.

The default prompt names the banana of the compose file's sim scene (``--scene seed:19``,
whose start view shows a yellow banana).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import urllib.error
import urllib.request
from typing import Any

TERMINAL = ("succeeded", "failed", "cancelled")
KEY_ENV = "PROMPTSERVO_API_KEY"


def read_key(path: str) -> str:
    """The first key of an API-keys file (one per line, ``#`` comments), as the gateway reads."""
    with open(path, encoding="utf-8") as fh:
        for line in fh:
            key = line.split("#", 1)[0].strip()
            if key:
                return key
    raise ValueError(f"{path} holds no API key (one key per line, # comments)")


class Client:
    def __init__(self, base: str, key: str | None, timeout: float = 5.0) -> None:
        self.base = base.rstrip("/")
        self.key = key
        self.timeout = timeout

    def call(
        self, method: str, path: str, body: Any = None, *, auth: bool = True
    ) -> tuple[int, Any]:
        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(self.base + path, data=data, method=method)
        req.add_header("Accept", "application/json")
        if data is not None:
            req.add_header("Content-Type", "application/json")
        if auth and self.key:
            req.add_header("Authorization", f"Bearer {self.key}")
        try:
            with urllib.request.urlopen(req, timeout=self.timeout) as resp:
                return resp.status, _json(resp.read())
        except urllib.error.HTTPError as exc:
            return exc.code, _json(exc.read())


def _json(raw: bytes) -> Any:
    try:
        return json.loads(raw or b"null")
    except ValueError:
        return raw.decode("utf-8", "replace")


def log(msg: str) -> None:
    print(f"drive_task: {msg}", file=sys.stderr, flush=True)


def wait_ready(client: Client, timeout: float) -> dict[str, Any]:
    """Block until ``/healthz`` says the bus works, tasks can start and a robot is connected."""
    deadline = time.monotonic() + timeout
    last: Any = "no answer yet"
    while time.monotonic() < deadline:
        try:
            code, health = client.call("GET", "/healthz", auth=False)
        except OSError as exc:  # not listening yet
            last = str(exc)
        else:
            last = health
            if (
                code == 200
                and isinstance(health, dict)
                and health.get("ready")
                and health.get("robots_connected", 0) >= 1
            ):
                return health
        time.sleep(0.5)
    raise TimeoutError(f"the gateway was not ready within {timeout:g} s; last /healthz: {last}")


def check_auth(client: Client) -> None:
    """``/v1/`` must refuse a request without a key and accept it with the key."""
    code, body = client.call("GET", "/v1/tasks", auth=False)
    if code != 401:
        raise AssertionError(f"GET /v1/tasks without an API key answered {code}, not 401: {body}")
    code, body = client.call("GET", "/v1/tasks")
    if code != 200:
        raise AssertionError(f"GET /v1/tasks with the API key answered {code}: {body}")


def run_task(client: Client, body: dict[str, Any], timeout: float) -> dict[str, Any]:
    code, task = client.call("POST", "/v1/tasks", body)
    if code != 202:
        raise AssertionError(f"POST /v1/tasks answered {code}: {task}")
    tid = task["id"]
    log(f"task {tid} accepted for {task.get('robot')}: {body['prompt']!r}")
    deadline = time.monotonic() + timeout
    state = None
    while True:
        code, task = client.call("GET", f"/v1/tasks/{tid}")
        if code != 200:
            raise AssertionError(f"GET /v1/tasks/{tid} answered {code}: {task}")
        if task["state"] != state:
            state = task["state"]
            log(f"task {tid}: {state} {task.get('reason') or ''}".rstrip())
        if state in TERMINAL:
            return task
        if time.monotonic() > deadline:
            client.call("DELETE", f"/v1/tasks/{tid}")
            raise TimeoutError(f"task {tid} did not end within {timeout:g} s (last: {state})")
        time.sleep(0.2)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--url", default="http://127.0.0.1:8000", help="gateway base URL")
    p.add_argument("--key-file", default=None, help=f"API-keys file (else ${KEY_ENV})")
    p.add_argument("--prompt", default="grasp the yellow banana", help="the task's prompt")
    p.add_argument("--constraints", default="p2p,par", help="comma-separated (p2p,par)")
    p.add_argument("--no-grasp", action="store_true", help="servo only, do not grasp")
    p.add_argument("--robot", default=None, help="robot id (default: the one connected)")
    p.add_argument("--check-auth", action="store_true", help="require 401 without the key")
    p.add_argument("--ready-timeout", type=float, default=180.0, help="seconds to wait (180)")
    p.add_argument("--timeout", type=float, default=180.0, help="seconds the task may take")
    return p


def main(argv: list[str] | None = None) -> int:
    p = build_parser()
    args = p.parse_args(argv)
    try:
        key = read_key(args.key_file) if args.key_file else os.environ.get(KEY_ENV) or None
    except (OSError, ValueError) as exc:
        p.error(str(exc))
    if args.check_auth and not key:
        p.error(f"--check-auth needs a key: --key-file FILE or ${KEY_ENV}")
    client = Client(args.url, key)
    body: dict[str, Any] = {
        "prompt": args.prompt,
        "constraints": [c for c in args.constraints.split(",") if c],
        "grasp": not args.no_grasp,
    }
    if args.robot:
        body["robot"] = args.robot
    try:
        health = wait_ready(client, args.ready_timeout)
        log(f"gateway ready: {health}")
        if args.check_auth:
            check_auth(client)
            log("the API refuses requests without the key and accepts the key")
        task = run_task(client, body, args.timeout)
    except (AssertionError, TimeoutError, OSError) as exc:
        log(f"FAILED: {exc}")
        return 1
    print(json.dumps(task))
    if task["state"] != "succeeded":
        log(f"FAILED: the task ended {task['state']}: {task.get('reason')}")
        return 1
    log(f"task {task['id']} succeeded: {task.get('reason')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
