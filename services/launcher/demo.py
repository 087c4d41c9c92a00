"""``python -m services.launcher.demo`` (what ``make demo`` runs): the whole system on this
machine, driven through its REST API with a plain HTTP client.

1. runs the scene :data:`DEMO_SCENE` (``--scene`` picks another), whose start view shows a
   yellow banana;
2. starts ``promptservo up`` in the background (own process group; its log goes to
   ``OUT/up.log``), which writes a fresh gateway API key to ``OUT/gateway-api-key``, and waits
   until the gateway, asked with that key, reports every service live;
3. ``POST /v1/tasks`` "grasp the yellow banana" with p2p + par and grasp, then follows
   ``GET /v1/tasks/{id}`` to its end, printing each change of state (every request carries
   ``Authorization: Bearer <key>``; the tasks are kept in ``OUT/gateway.sqlite3``);
4. prints the outcome, the simulator's verdict and where the run's video and error plot were
   written, and shuts everything down (SIGTERM, then SIGKILL after a grace period).

Every wait has a deadline: a service that does not come up, or a task that does not end, fails
with a message (and the last lines of the log) instead of hanging. No GPU needed: the segmenter
runs the shipped model on the CPU.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

from services.launcher.up import API_KEY_FILE

__all__ = ["DEMO_SCENE", "DemoError", "main", "read_key", "shows"]

PROMPT = "grasp the yellow banana"
TERMINAL = ("succeeded", "failed", "cancelled")


class DemoError(RuntimeError):
    """Something did not come up or did not finish; the message says what and where to look."""


DEMO_SCENE = "seed:19"
"""The demo's scene: its start view shows a yellow banana beside a yellow lemon and a green
apple. (On ``seed:12``, the first whose start view shows a yellow banana, the shipped model
grasps the lemon instead; ``sim batch`` reports the honest rates over many scenes.)"""


def shows(scene: str, kind: str = "banana", colour: str = "yellow") -> bool:
    """Whether ``scene``'s start view shows exactly one ``colour kind`` (the demo's check)."""
    from services.sim.arm import ArmGeometry, forward_kinematics
    from services.sim.camera_rig import EyeInHandCamera
    from services.sim.scenes import load_grasp_scene, visible_ids

    geom = ArmGeometry()
    gs = load_grasp_scene(scene, geom)
    seen = set(
        visible_ids(gs.scene, forward_kinematics(geom, list(gs.q0 or ())), EyeInHandCamera())
    )
    hits = [o for o in gs.scene.objects if o.kind == kind and o.colour == colour]
    return len(hits) == 1 and hits[0].id in seen


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _http(
    method: str, url: str, body: Any = None, timeout: float = 5.0, key: str | None = None
) -> tuple[int, Any]:
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(url, data=data, method=method)
    req.add_header("Accept", "application/json")
    if key:
        req.add_header("Authorization", f"Bearer {key}")
    if data is not None:
        req.add_header("Content-Type", "application/json")
    try:
        with urllib.request.urlopen(req, timeout=timeout) as resp:
            text = resp.read().decode()
            return resp.status, json.loads(text) if text else None
    except urllib.error.HTTPError as exc:
        text = exc.read().decode()
        try:
            return exc.code, json.loads(text)
        except json.JSONDecodeError:
            return exc.code, text


def _tail(path: Path, n: int = 25) -> str:
    """The supervisor's own error (which names the service and quotes its log) when there is
    one, else the last ``n`` lines of the log."""
    try:
        lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError:
        return "    (no log)"
    start = next((i for i, ln in enumerate(lines) if ln.startswith("promptservo up: ")), None)
    if start is not None:
        end = next((i for i in range(start + 1, len(lines)) if lines[i].startswith("[")), None)
        lines = lines[start:end]
    else:
        lines = lines[-n:]
    return "\n".join(f"    {line}" for line in lines)


def read_key(path: Path) -> str | None:
    """The last key in a key file (``#`` lines skipped), or None while there is none."""
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except OSError:
        return None
    keys = [ln.strip() for ln in lines if ln.strip() and not ln.strip().startswith("#")]
    return keys[-1] if keys else None


def _wait_ready(
    base: str, proc: subprocess.Popen[bytes], log: Path, timeout: float, key_file: Path
) -> str:
    """Wait until the system is up; the gateway's API key (read from ``key_file``)."""
    deadline = time.monotonic() + timeout
    last = "the gateway did not answer"
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise DemoError(
                f"`promptservo up` exited with status {proc.returncode} before the system was "
                f"ready; the last lines of {log}:\n{_tail(log)}"
            )
        key = read_key(key_file)
        if key is None:
            last = f"no API key in {key_file} yet"
            time.sleep(0.2)
            continue
        try:
            code, body = _http("GET", f"{base}/v1/services", timeout=2.0, key=key)
        except (urllib.error.URLError, OSError, TimeoutError):
            code, body = 0, None
        if code == 401:
            last = f"the gateway refused the key in {key_file}: {body}"
        if code == 200 and isinstance(body, dict):
            live = {k for k, v in body.get("services", {}).items() if v}
            missing = sorted({"segmenter", "composer", "servo", "sim"} - live)
            robots = []
            if not missing:
                _, robots = _http("GET", f"{base}/v1/robots", timeout=2.0, key=key)
                if isinstance(robots, list) and any(r.get("connected") for r in robots):
                    return key
                last = "no robot connected yet"
            else:
                last = f"waiting for {', '.join(missing)}"
        time.sleep(0.5)
    raise DemoError(
        f"the system did not come up within {timeout:g} s ({last}); the last lines of {log}:\n"
        f"{_tail(log)}"
    )


def _stop(proc: subprocess.Popen[bytes], grace: float = 20.0) -> int:
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(grace)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    return int(proc.returncode)


def run_demo(args: argparse.Namespace) -> int:
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    scene = args.scene or DEMO_SCENE
    port = args.port or _free_port()
    gport = args.gateway_port or _free_port()
    base = f"http://127.0.0.1:{gport}"
    log = out / "up.log"
    key_file = out / API_KEY_FILE
    key_file.unlink(missing_ok=True)  # `up` writes a fresh one; never read a stale key
    cmd = [
        sys.executable,
        "-m",
        "services",
        "up",
        "--robots",
        "1",
        "--port",
        str(port),
        "--gateway-port",
        str(gport),
        "--out",
        str(out),
        "--scene",
        scene,
        "--gateway-db",
        str(out / "gateway.sqlite3"),
    ]
    if args.oracle:
        cmd.append("--oracle")
    if args.checkpoint:
        cmd += ["--checkpoint", args.checkpoint]
    print(f"demo: scene {scene}; starting `promptservo up` (log: {log})", flush=True)
    with open(log, "wb") as sink:
        proc = subprocess.Popen(
            cmd, stdout=sink, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            start_new_session=True,
        )  # fmt: skip
    try:
        key = _wait_ready(base, proc, log, args.startup_timeout, key_file)
        print(
            f"demo: all services live; REST API at {base} (docs: {base}/docs); API key in "
            f"{key_file}",
            flush=True,
        )
        body = {"prompt": PROMPT, "constraints": ["p2p", "par"], "grasp": True}
        code, task = _http("POST", f"{base}/v1/tasks", body, key=key)
        if code != 202 or not isinstance(task, dict):
            raise DemoError(f"POST /v1/tasks answered {code}: {task}")
        tid = task["id"]
        print(f"demo: task {tid}: {PROMPT!r} on {task.get('robot')}", flush=True)
        deadline = time.monotonic() + args.task_timeout
        seen = None
        while True:
            code, task = _http("GET", f"{base}/v1/tasks/{tid}", key=key)
            if code != 200 or not isinstance(task, dict):
                raise DemoError(f"GET /v1/tasks/{tid} answered {code}: {task}")
            now = (task["state"], task.get("reason", ""))
            if now != seen:
                print(f"demo:   {task['state']:<10} step {task['step']:>3}  {now[1]}", flush=True)
                seen = now
            if task["state"] in TERMINAL:
                break
            if time.monotonic() > deadline:
                _http("DELETE", f"{base}/v1/tasks/{tid}", key=key)
                raise DemoError(f"task {tid} did not end within {args.task_timeout:g} s")
            time.sleep(0.25)
        robot = task.get("robot") or "robot-0"
        run_dir = out / robot / tid
        report = _wait_file(run_dir / "report.json", 20.0)
        print(f"demo: outcome: {task['state']} after {task['step']} steps: {task['reason']}")
        if report is not None:
            verdict = "success" if report.get("success") else f"failure ({report.get('failure')})"
            verdict += {True: ", the object the prompt meant", False: ", the WRONG object"}.get(
                report.get("correct"), ", whether it is what the prompt meant is unknown"
            )
            print(f"demo: simulator's verdict: {verdict}: {report.get('reason')}")
            for name, path in report.get("files", {}).items():
                print(f"demo: {name}: {path}")
        else:
            print(f"demo: the simulator wrote no report under {run_dir} (see {log})")
        return 0 if task["state"] == "succeeded" else 1
    except DemoError as exc:
        print(f"demo: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    finally:
        print("demo: shutting everything down", flush=True)
        _stop(proc)


def _wait_file(path: Path, timeout: float) -> dict[str, Any] | None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.is_file():
            with contextlib.suppress(json.JSONDecodeError, OSError):
                return json.loads(path.read_text(encoding="utf-8"))
        time.sleep(0.2)
    return None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m services.launcher.demo",
        description="Run every service, grasp the yellow banana through the REST API, report.",
    )
    p.add_argument("--out", default="runs/demo", help="where videos, plots and logs go")
    p.add_argument(
        "--scene", default=None, help=f"scene (default {DEMO_SCENE}: a yellow banana in view)"
    )
    p.add_argument("--port", type=int, default=0, help="router port (default: a free one)")
    p.add_argument("--gateway-port", type=int, default=0, help="gateway port (default: free)")
    p.add_argument("--checkpoint", default=None, help="segmenter model folder")
    p.add_argument("--oracle", action="store_true", help="debug: ground-truth masks")
    p.add_argument("--startup-timeout", type=float, default=180.0, help="seconds (180)")
    p.add_argument("--task-timeout", type=float, default=300.0, help="seconds (300)")
    return run_demo(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
