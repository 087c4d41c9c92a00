#!/usr/bin/env python3
"""Multi-host faults across containers and compose networks (``make compose-test``, part 2).

Runs on the Docker host, standard library only, against deploy/docker-compose.mtls.yml already
up (the segmenters on the `gpu` network that reaches only the router, everything over mutual
TLS with the deploy ACL). A probe container (deploy/faults/mask_probe.py, the ``monitor``
identity) timestamps every mask. Checks, in order, each printed as one ``faults:`` line with
what was measured:

1. ``kill``: the segmenter that owns the robot is ``docker kill``-ed mid-task; masks (from the
   other one) flow again within ``--max-gap`` s (3) and the task succeeds;
2. ``disconnect``: the owner is cut off with ``docker network disconnect``; the same;
3. ``no-credentials``: a container on the `gpu` network with no client certificate, and one
   with plain TCP, cannot join: the router refuses both (they exit non-zero, never live);
4. ``router-restart``: ``docker restart`` of the router; every service is live again (the
   gateway's /v1/services) and the next task succeeds.

Exit status 0 when every check passed; the last line is a JSON summary of the measurements.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
DEPLOY = HERE.parent
REQUIRED = ("segmenter", "composer", "servo", "sim")


def log(msg: str) -> None:
    print(f"faults: {msg}", file=sys.stderr, flush=True)


def docker(*args: str, check: bool = True, timeout: float = 120) -> subprocess.CompletedProcess:
    out = subprocess.run(["docker", *args], capture_output=True, text=True, timeout=timeout)
    if check and out.returncode != 0:
        raise RuntimeError(f"docker {' '.join(args)} failed: {out.stderr.strip()[-400:]}")
    return out


def load_drive() -> Any:
    spec = importlib.util.spec_from_file_location("drive_task", DEPLOY / "drive_task.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


class Probe:
    """The mask probe container; its JSON lines collected in a thread."""

    def __init__(self, project: str, image: str, certs: Path) -> None:
        self.name = f"{project}-probe"
        docker("rm", "-f", self.name, check=False)
        z = "/data/deploy/zenoh"
        mounts = [
            f"{HERE / 'mask_probe.py'}:/data/mask_probe.py:ro",
            f"{DEPLOY / 'zenoh' / 'client-monitor.json5'}:{z}/client-monitor.json5:ro",
            f"{certs / 'ca.pem'}:{z}/certs/ca.pem:ro",
            f"{certs / 'monitor.pem'}:{z}/certs/monitor.pem:ro",
            f"{certs / 'monitor.key'}:{z}/certs/monitor.key:ro",
        ]
        cmd = ["docker", "run", "--rm", "--name", self.name, "--network", f"{project}_robot"]
        for m in mounts:
            cmd += ["-v", m]
        cmd += ["--entrypoint", "python", image, "/data/mask_probe.py",
                "--zenoh-config", "deploy/zenoh/client-monitor.json5",
                "--connect", "tls/router:7447", "--connect-wait", "60"]  # fmt: skip
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
        self.masks: list[dict[str, Any]] = []
        self.ready = threading.Event()
        self.lock = threading.Lock()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            try:
                rec = json.loads(line)
            except ValueError:
                continue
            if rec.get("ready"):
                self.ready.set()
            elif "segmenter" in rec:
                with self.lock:
                    self.masks.append(rec)

    def of_task(self, task_id: str) -> list[dict[str, Any]]:
        with self.lock:
            return [m for m in self.masks if m.get("task") == task_id]

    def close(self) -> None:
        docker("rm", "-f", self.name, check=False)
        self.proc.wait(timeout=30)


class Faults:
    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.project = args.project
        drive = load_drive()
        self.drive = drive
        self.client = drive.Client(args.url, drive.read_key(args.key_file), timeout=10.0)
        self.results: dict[str, Any] = {}

    # --- helpers -----------------------------------------------------------------------------
    def container(self, service: str) -> str:
        return f"{self.project}-{service}-1"

    def live(self) -> dict[str, list[str]]:
        code, body = self.client.call("GET", "/v1/services")
        return body.get("services", {}) if code == 200 and isinstance(body, dict) else {}

    def wait_live(self, segmenters: int, timeout: float) -> float:
        """Seconds until every required service is live with ``segmenters`` segmenters."""
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            try:
                live = self.live()
                code, health = self.client.call("GET", "/healthz", auth=False)
            except OSError:
                live, code, health = {}, 0, {}
            ok = all(live.get(s) for s in REQUIRED) and len(live.get("segmenter", [])) == segmenters
            if ok and code == 200 and health.get("robots_connected", 0) >= 1:
                return time.monotonic() - t0
            time.sleep(0.5)
        raise TimeoutError(f"services not live within {timeout:g} s: {self.live()}")

    def start_task(self) -> str:
        body = {"prompt": "grasp the yellow banana", "constraints": ["p2p", "par"], "grasp": True}
        deadline = time.monotonic() + 60
        while True:
            code, task = self.client.call("POST", "/v1/tasks", body)
            if code == 202:
                return str(task["id"])
            if time.monotonic() > deadline:
                raise AssertionError(f"POST /v1/tasks answered {code}: {task}")
            time.sleep(1.0)  # 409 (robot still busy) or 503 (a service re-joining)

    def wait_end(self, tid: str, timeout: float) -> dict[str, Any]:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            code, task = self.client.call("GET", f"/v1/tasks/{tid}")
            if code == 200 and task["state"] in self.drive.TERMINAL:
                return task
            time.sleep(0.3)
        self.client.call("DELETE", f"/v1/tasks/{tid}")
        raise TimeoutError(f"task {tid} did not end within {timeout:g} s")

    def wait_masks(self, probe: Probe, tid: str, n: int, timeout: float) -> list[dict[str, Any]]:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            masks = probe.of_task(tid)
            if len(masks) >= n:
                return masks
            time.sleep(0.1)
        raise TimeoutError(f"fewer than {n} masks of task {tid} within {timeout:g} s")

    def owner_service(self, instance: str) -> str:
        for svc in ("segmenter-a", "segmenter-b"):
            if svc in instance:
                return svc
        raise AssertionError(f"mask from an unknown segmenter instance {instance!r}")

    # --- checks ------------------------------------------------------------------------------
    def segmenter_fault(self, probe: Probe, kind: str) -> None:
        self.wait_live(2, self.args.timeout)
        tid = self.start_task()
        masks = self.wait_masks(probe, tid, 5, self.args.timeout)
        owner_id = masks[-1]["segmenter"]
        owner = self.owner_service(owner_id)
        t_fault = time.time()
        if kind == "kill":
            docker("kill", self.container(owner))
        else:
            docker("network", "disconnect", f"{self.project}_gpu", self.container(owner))
        log(f"{kind}: {owner} ({owner_id}) at {t_fault:.3f}, task {tid} running")
        task = self.wait_end(tid, self.args.timeout)
        masks = probe.of_task(tid)
        before = [m["t"] for m in masks if m["t"] <= t_fault]
        after = [m for m in masks if m["t"] > t_fault and m["segmenter"] != owner_id]
        if not after:
            raise AssertionError(f"{kind}: no mask from another segmenter after the fault")
        recovery = after[0]["t"] - t_fault
        gap = after[0]["t"] - (before[-1] if before else t_fault)
        # Masks in flight may still arrive just after the fault; later ones from the owner would
        # mean it was not cut off. (A killed container that Docker restarts can rejoin under
        # the same id later, so only the first seconds count.)
        late = [
            m
            for m in masks
            if t_fault + 1.0 < m["t"] < t_fault + self.args.max_gap and m["segmenter"] == owner_id
        ]
        result = {
            "owner": owner,
            "recovery_s": round(recovery, 3),
            "mask_gap_s": round(gap, 3),
            "masks_before": len(before),
            "masks_after": len(after),
            "task": task["state"],
            "task_reason": task.get("reason"),
        }
        self.results[kind] = result
        log(f"{kind}: {json.dumps(result)}")
        if late:
            raise AssertionError(f"{kind}: {len(late)} masks from {owner_id} after the fault")
        if recovery > self.args.max_gap:
            raise AssertionError(f"{kind}: masks flowed again after {recovery:.2f} s")
        if task["state"] != "succeeded":
            raise AssertionError(f"{kind}: the task ended {task['state']}: {task.get('reason')}")
        # bring the segmenter back for the next check
        if kind == "kill":
            docker("start", self.container(owner))
        else:
            docker("network", "connect", f"{self.project}_gpu", self.container(owner))
        self.results[kind]["rejoin_s"] = round(self.wait_live(2, self.args.timeout), 3)

    def no_credentials(self, image: str) -> None:
        """Containers on the gpu network without a client certificate cannot join: one over TLS
        that trusts the router's CA but has no certificate of its own, one over plain TCP."""
        z = "/data/deploy/zenoh"
        tls = [
            "-v",
            f"{DEPLOY / 'zenoh' / 'client-tls.json5'}:{z}/client-tls.json5:ro",
            "-v",
            f"{self.args.certs / 'ca.pem'}:{z}/certs/ca.pem:ro",
        ]
        attempts = {
            "tls-without-client-certificate": (tls, [
                "composer", "--zenoh-config", "deploy/zenoh/client-tls.json5",
                "--connect", "tls/router:7447", "--connect-wait", "5",
            ]),
            "plain-tcp": ([], [
                "composer", "--mode", "client", "--no-multicast",
                "--connect", "tcp/router:7447", "--connect-wait", "5",
            ]),
        }  # fmt: skip
        out: dict[str, Any] = {}
        for name, (mounts, argv) in attempts.items():
            t0 = time.monotonic()
            run = docker(
                "run", "--rm", "--network", f"{self.project}_gpu", "--hostname", f"intruder-{name}",
                *mounts, image, *argv, check=False, timeout=180,
            )  # fmt: skip
            said = [ln for ln in (run.stderr + run.stdout).strip().splitlines() if ln][-1:] or [""]
            out[name] = {"exit": run.returncode, "s": round(time.monotonic() - t0, 1),
                         "said": said[0][-200:]}  # fmt: skip
            if run.returncode == 0:
                raise AssertionError(f"no-credentials: {name} joined the bus: {run.stdout[-400:]}")
        intruders = [i for ids in self.live().values() for i in ids if "intruder" in i]
        if intruders:
            raise AssertionError(f"no-credentials: intruders live: {intruders}")
        self.results["no_credentials"] = out
        log(f"no-credentials: {json.dumps(out)}")

    def router_restart(self) -> None:
        self.wait_live(2, self.args.timeout)
        t0 = time.monotonic()
        docker("restart", "--time", "5", self.container("router"))
        restarted = time.monotonic() - t0
        back = self.wait_live(2, self.args.timeout)
        tid = self.start_task()
        task = self.wait_end(tid, self.args.timeout)
        result = {
            "restart_s": round(restarted, 2),
            "all_live_again_s": round(back, 2),
            "task": task["state"],
            "task_reason": task.get("reason"),
        }
        self.results["router_restart"] = result
        log(f"router-restart: {json.dumps(result)}")
        if task["state"] != "succeeded":
            raise AssertionError(f"router-restart: the next task ended {task['state']}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--project", required=True, help="compose project name")
    p.add_argument("--url", required=True, help="gateway base URL")
    p.add_argument("--key-file", required=True, help="API-keys file")
    p.add_argument("--certs", required=True, type=Path, help="make-certs.sh output folder")
    p.add_argument("--image", default="promptservo/composer:latest", help="for intruders")
    p.add_argument("--probe-image", default="promptservo/composer:latest")
    p.add_argument("--max-gap", type=float, default=3.0, help="seconds masks may stop (3)")
    p.add_argument("--timeout", type=float, default=240.0, help="seconds per wait (240)")
    args = p.parse_args(argv)
    faults = Faults(args)
    probe = Probe(args.project, args.probe_image, args.certs)
    t0 = time.monotonic()
    failed: str | None = None
    try:
        if not probe.ready.wait(90):
            raise TimeoutError("the mask probe did not join the bus within 90 s")
        for check in (
            lambda: faults.segmenter_fault(probe, "kill"),
            lambda: faults.segmenter_fault(probe, "disconnect"),
            lambda: faults.no_credentials(args.image),
            faults.router_restart,
        ):
            check()
    except (AssertionError, TimeoutError, RuntimeError, OSError) as exc:
        failed = str(exc)
        log(f"FAILED: {exc}")
    finally:
        probe.close()
    faults.results["seconds"] = round(time.monotonic() - t0, 1)
    faults.results["passed"] = failed is None
    print(json.dumps(faults.results))
    return 0 if failed is None else 1


if __name__ == "__main__":
    sys.exit(main())
