"""Metrics and logs: the shared module (registries, exporter, flags, JSON lines), then each
service run in-process on a loopback router and scraped over HTTP while it works."""

from __future__ import annotations

import argparse
import io
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest
import zenoh
from prometheus_client import REGISTRY
from prometheus_client.parser import text_string_to_metric_families

from services import __version__
from services.bus.messages import (
    CameraFrame,
    Constraints,
    JointCommand,
    JointState,
    MaskFrame,
    SegmentReply,
    SegmentRequest,
    TaskSpec,
    TaskStatus,
)
from services.bus.observability import (
    ENV_LOG_FORMAT,
    ENV_METRICS_HOST,
    ENV_METRICS_PORT,
    JsonFormatter,
    MetricsServer,
    ObservabilityConfigError,
    ObservabilitySettings,
    ServiceMetrics,
    add_observability_arguments,
    configure_logging,
    configure_logging_from_args,
    log_ids,
    start_metrics,
)
from services.bus.runtime import Responder, open_router, publish
from services.bus.session import BusSettings, open_session

pytestmark = pytest.mark.timeout(60)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def get(url: str, accept: str | None = None) -> tuple[int, str, bytes]:
    req = urllib.request.Request(url)
    if accept:
        req.add_header("Accept", accept)
    try:
        with urllib.request.urlopen(req, timeout=5) as resp:
            return resp.status, resp.headers.get("Content-Type", ""), resp.read()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.headers.get("Content-Type", ""), exc.read()


Samples = dict[tuple[str, frozenset[tuple[str, str]]], float]


def scrape(base: str) -> Samples:
    code, _, body = get(f"{base}/metrics")
    assert code == 200, body
    out: Samples = {}
    for family in text_string_to_metric_families(body.decode()):
        for s in family.samples:
            out[(s.name, frozenset(s.labels.items()))] = float(s.value)
    return out


def value(samples: Samples, name: str, **labels: str) -> float:
    """One sample's value (0 when absent, as Prometheus reads a series not yet born)."""
    return samples.get((name, frozenset(labels.items())), 0.0)


def total(samples: Samples, name: str) -> float:
    """Sum over every label set of ``name``."""
    return sum(v for (n, _), v in samples.items() if n == name)


def until(pred: Callable[[], Any], timeout: float = 10.0, every: float = 0.05) -> Any:
    deadline = time.monotonic() + timeout
    while True:
        got = pred()
        if got or time.monotonic() > deadline:
            return got
        time.sleep(every)


@pytest.fixture
def root_logging() -> Iterator[None]:
    """Put the root logger back as it was after a test that configures it."""
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield
    for h in list(root.handlers):
        if h not in handlers:
            root.removeHandler(h)
    root.setLevel(level)


# ------------------------------------------------------------------------------------ module


def test_each_service_has_its_own_registry() -> None:
    a, b = ServiceMetrics("composer", "c-0"), ServiceMetrics("composer", "c-1")
    ca = a.counter("promptservo_masks_in_total", "masks", ["robot"])
    cb = b.counter("promptservo_masks_in_total", "masks", ["robot"])  # same name: no clash
    ca.labels("r").inc(3)
    cb.labels("r").inc()
    assert a.registry.get_sample_value("promptservo_masks_in_total", {"robot": "r"}) == 3
    assert b.registry.get_sample_value("promptservo_masks_in_total", {"robot": "r"}) == 1
    assert REGISTRY.get_sample_value("promptservo_masks_in_total", {"robot": "r"}) is None
    info = {"service": "composer", "instance": "c-1", "version": "0.1.0"}
    assert b.registry.get_sample_value("promptservo_service_info", info) == 1
    body, ctype = b.render()
    assert b'promptservo_masks_in_total{robot="r"} 1.0' in body and "text/plain" in ctype


def test_metric_names_follow_the_convention() -> None:
    m = ServiceMetrics("sim", "s-0")
    with pytest.raises(ValueError, match="promptservo_"):
        m.gauge("frames", "no prefix")
    with pytest.raises(ValueError, match="_total"):
        m.counter("promptservo_frames", "a counter without _total")
    m.histogram("promptservo_step_seconds", "ok", buckets=(0.1, 1.0)).observe(0.5)
    assert m.registry.get_sample_value("promptservo_step_seconds_count") == 1


def test_server_serves_metrics_and_healthz_then_stops() -> None:
    m = ServiceMetrics("servo", "s-0")
    m.gauge("promptservo_tasks_active", "tasks").set(2)
    server = MetricsServer(m, 0, "127.0.0.1")
    base = server.url
    assert server.port > 0 and base == f"http://127.0.0.1:{server.port}"
    assert value(scrape(base), "promptservo_tasks_active") == 2
    code, ctype, body = get(f"{base}/healthz")
    assert code == 200 and ctype == "application/json" and json.loads(body) == {"status": "ok"}
    code, ctype, _ = get(f"{base}/metrics", accept="application/openmetrics-text; version=1.0.0")
    assert code == 200 and ctype.startswith("application/openmetrics-text")
    assert get(f"{base}/nothing-here")[0] == 404
    head = urllib.request.Request(f"{base}/healthz", method="HEAD")
    with urllib.request.urlopen(head, timeout=5) as resp:
        assert resp.status == 200 and resp.read() == b""
    server.close()
    server.close()  # idempotent
    with pytest.raises(urllib.error.URLError):
        urllib.request.urlopen(f"{base}/healthz", timeout=2)
    MetricsServer(m, server.port, "127.0.0.1").close()  # the port was freed


def test_a_busy_port_fails_with_a_hint() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        settings = ObservabilitySettings(metrics_port=port, metrics_host="127.0.0.1")
        with pytest.raises(ObservabilityConfigError, match="--metrics-port"):
            start_metrics(ServiceMetrics("sim", "s-0"), settings)


def test_metrics_are_off_unless_a_port_is_given() -> None:
    assert start_metrics(ServiceMetrics("sim", "s-0"), ObservabilitySettings()) is None


def test_json_lines_carry_service_instance_and_ids(root_logging: None) -> None:
    buf = io.StringIO()
    configure_logging("servo", "servo-7", "json", "DEBUG", stream=buf)
    configure_logging("servo", "servo-7", "json", "DEBUG", stream=buf)  # replaces, no doubling
    lg = logging.getLogger("promptservo.test")
    lg.info("arm-1 task %s: %s", "t-9", "servoing", extra=log_ids("arm-1", "t-9"))
    lg.debug("robot only\nsecond line", extra=log_ids("arm-2"))
    lg.warning("no ids", extra=log_ids(None, None))
    try:
        raise RuntimeError("boom")
    except RuntimeError:
        lg.exception("it failed", extra=log_ids(task="t-1"))
    lines = buf.getvalue().splitlines()
    assert len(lines) == 4
    rows = [json.loads(line) for line in lines]
    first = rows[0]
    assert {k: first[k] for k in ("level", "service", "instance", "logger", "msg")} == {
        "level": "INFO",
        "service": "servo",
        "instance": "servo-7",
        "logger": "promptservo.test",
        "msg": "arm-1 task t-9: servoing",
    }
    assert first["robot"] == "arm-1" and first["task"] == "t-9"
    assert first["ts"].endswith("Z") and "T" in first["ts"]
    assert rows[1]["robot"] == "arm-2" and "task" not in rows[1]
    assert rows[1]["msg"] == "robot only\nsecond line" and rows[1]["level"] == "DEBUG"
    assert "robot" not in rows[2] and "task" not in rows[2]
    assert rows[3]["task"] == "t-1" and "RuntimeError: boom" in rows[3]["exc"]


def test_text_format_stays_readable(root_logging: None) -> None:
    buf = io.StringIO()
    configure_logging("composer", "c-0", "text", "INFO", stream=buf)
    logging.getLogger("promptservo.test").info("hello %s", "arm-0", extra=log_ids("arm-0"))
    logging.getLogger("promptservo.test").debug("not shown")
    (line,) = buf.getvalue().splitlines()
    assert line.endswith("INFO promptservo.test: hello arm-0")
    fmt = JsonFormatter("composer", "c-0")
    record = logging.LogRecord("x", logging.INFO, __file__, 1, "m", None, None)
    assert json.loads(fmt.format(record))["msg"] == "m"


def parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    parser.add_argument("--log-level", default="INFO")
    add_observability_arguments(parser)
    return parser.parse_args(argv)


def test_flags_override_the_environment() -> None:
    assert ObservabilitySettings.from_args(parse([]), env={}) == ObservabilitySettings(
        0, "0.0.0.0", "text"
    )
    env = {ENV_METRICS_PORT: "9100", ENV_LOG_FORMAT: "JSON", ENV_METRICS_HOST: "127.0.0.1"}
    assert ObservabilitySettings.from_args(parse([]), env=env) == ObservabilitySettings(
        9100, "127.0.0.1", "json"
    )
    args = parse(["--metrics-port", "0", "--log-format", "text", "--metrics-host", "::"])
    assert ObservabilitySettings.from_args(args, env=env) == ObservabilitySettings(0, "::", "text")
    bare = argparse.Namespace()  # built by hand, without the flags: the environment decides
    assert ObservabilitySettings.from_args(bare, env=env).metrics_port == 9100


@pytest.mark.parametrize(
    ("env", "match"),
    [
        ({ENV_METRICS_PORT: "nine"}, "PROMPTSERVO_METRICS_PORT='nine' is not a port"),
        ({ENV_METRICS_PORT: "70000"}, "out of range"),
        ({ENV_LOG_FORMAT: "xml"}, "PROMPTSERVO_LOG_FORMAT='xml' is not a log format"),
    ],
)
def test_bad_environment_fails_clearly(env: dict[str, str], match: str) -> None:
    with pytest.raises(ObservabilityConfigError, match=match):
        ObservabilitySettings.from_args(parse([]), env=env)


def test_bad_flags_fail_clearly(root_logging: None, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        parse(["--log-format", "xml"])
    assert "invalid choice: 'xml'" in capsys.readouterr().err
    with pytest.raises(ObservabilityConfigError, match="out of range"):
        ObservabilitySettings.from_args(parse(["--metrics-port", "-1"]), env={})
    with pytest.raises(SystemExit, match="composer: log level 'LOUD' is not one of"):
        configure_logging_from_args("composer", "c-0", parse(["--log-level", "LOUD"]))


@pytest.mark.parametrize(
    "argv",
    [["segmenter"], ["composer"], ["servo"], ["sim", "serve"]],
)
def test_every_service_command_takes_the_flags(argv: list[str]) -> None:
    from services.cli import build_parser

    flags = ["--metrics-port", "9100", "--metrics-host", "127.0.0.1", "--log-format", "json"]
    args = build_parser().parse_args([*argv, *flags])
    assert ObservabilitySettings.from_args(args, env={}) == ObservabilitySettings(
        9100, "127.0.0.1", "json"
    )


def test_the_module_imports_neither_torch_nor_zenoh() -> None:
    code = (
        "import sys, services.bus.observability; "
        "bad = {'torch', 'zenoh'} & set(sys.modules); assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=30)


# ------------------------------------------------------------------------------------ services


@pytest.fixture(scope="module")
def endpoint() -> Iterator[str]:
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = open_router([ep], multicast=False)
    yield ep
    router.close()


@pytest.fixture
def peer(endpoint: str) -> Iterator[zenoh.Session]:
    """The rest of the pipeline, faked from one client session."""
    session = open_session(BusSettings(mode="client", connect=(endpoint,), multicast=False))
    yield session
    session.close()


def bus_flags(endpoint: str) -> list[str]:
    return ["--mode", "client", "--connect", endpoint, "--no-multicast"]


class Running:
    """A service's ``run(args, stop)`` on a thread, with its metrics on a free port."""

    def __init__(self, module: ModuleType, argv: list[str]) -> None:
        parser = argparse.ArgumentParser()
        module.add_arguments(parser)
        self.port = free_port()
        flags = ["--metrics-port", str(self.port), "--metrics-host", "127.0.0.1"]
        self.args = parser.parse_args([*argv, *flags])
        self.base = f"http://127.0.0.1:{self.port}"
        self.stop = threading.Event()
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, args=(module,), daemon=True)
        self.thread.start()
        assert until(self.healthy, timeout=20), f"{module.__name__} never served /healthz"

    def _run(self, module: ModuleType) -> None:
        try:
            module.run(self.args, self.stop)
        except BaseException as exc:  # shown by the test that waits for it
            self.error = exc

    def healthy(self) -> bool:
        assert self.error is None, self.error
        try:
            return get(f"{self.base}/healthz")[0] == 200
        except OSError:
            return False

    def scrape(self) -> Samples:
        return scrape(self.base)

    def wait(self, pred: Callable[[Samples], bool], what: str, timeout: float = 10.0) -> Samples:
        got: Samples = {}

        def check() -> bool:
            nonlocal got
            got = self.scrape()
            return pred(got)

        assert until(check, timeout), f"{what}: {sorted(k for k in got if k[0].startswith('p'))}"
        return got

    def close(self) -> None:
        self.stop.set()
        self.thread.join(10)
        assert not self.thread.is_alive() and self.error is None, self.error
        with pytest.raises(OSError):  # the exporter went with the service
            urllib.request.urlopen(f"{self.base}/healthz", timeout=2)


def with_ids(caplog: pytest.LogCaptureFixture, logger: str, robot: str, task: str) -> bool:
    return any(
        r.name == logger and getattr(r, "robot", None) == robot and getattr(r, "task", None) == task
        for r in caplog.records
    )


def blob(h: int = 64, w: int = 64) -> np.ndarray:
    prob = np.zeros((h, w), np.uint8)
    prob[20:30, 10:50] = 255
    return prob


def test_segmenter_counts_frames_masks_and_latency(
    endpoint: str, peer: zenoh.Session, caplog: pytest.LogCaptureFixture
) -> None:
    from services.segmenter import service
    from services.sim.oracle import oracle_key

    caplog.set_level(logging.INFO)
    robot, tid = "obs-seg-0", "t-seg"

    def oracle(req: SegmentRequest | None) -> SegmentReply:
        assert req is not None
        return SegmentReply(robot=robot, frame_id=0, request_frame_id=req.frame_id, prob=blob(),
                            prompt=req.prompt, segmenter="oracle", latency_ms=0.1,
                            encoding="raw")  # fmt: skip

    responder = Responder(peer, oracle_key(robot), SegmentRequest, oracle)
    svc = Running(service, ["--oracle", "--instance", "seg-obs", *bus_flags(endpoint)])
    try:
        before = svc.scrape()
        assert value(before, "promptservo_robots_assigned") == 0
        assert value(before, "promptservo_frames_in_total", robot=robot) == 0
        publish(peer, TaskSpec(robot=robot, frame_id=0, task_id=tid, prompt="the banana"))
        image = np.zeros((64, 64, 3), np.uint8)

        def sent_frames(samples: Samples) -> bool:
            publish(peer, CameraFrame(robot=robot, frame_id=int(time.monotonic() * 1e3),
                                      image=image))  # fmt: skip
            return value(samples, "promptservo_masks_out_total", robot=robot) >= 2

        got = svc.wait(sent_frames, "two masks")
        assert value(got, "promptservo_frames_in_total", robot=robot) >= 2
        assert value(got, "promptservo_segmentation_seconds_count") >= 2
        assert value(got, "promptservo_segmentation_batch_size_count") >= 2
        assert value(got, "promptservo_mask_latency_seconds_count") >= 2
        assert value(got, "promptservo_robots_assigned") == 1
        assert value(got, "promptservo_active_tasks") == 1
        publish(peer, TaskStatus(robot=robot, frame_id=1, task_id=tid, state="cancelled"))
        svc.wait(lambda s: value(s, "promptservo_robots_assigned") == 0, "robot released")
    finally:
        svc.close()
        responder.close()
    assert with_ids(caplog, "promptservo.segmenter", robot, tid)


def test_composer_counts_masks_constraints_and_lost_targets(
    endpoint: str, peer: zenoh.Session, caplog: pytest.LogCaptureFixture
) -> None:
    from services.composer import service

    caplog.set_level(logging.INFO)
    robot, tid = "obs-comp-0", "t-comp"
    svc = Running(service, ["--instance", "comp-obs", *bus_flags(endpoint)])
    try:
        publish(peer, TaskSpec(robot=robot, frame_id=0, task_id=tid, prompt="the banana",
                               constraints=("p2p", "nope")))  # fmt: skip

        def mask(prob: np.ndarray, fid: int) -> MaskFrame:
            return MaskFrame(robot=robot, frame_id=fid, source_frame_id=fid,
                             source_stamp_ns=time.time_ns(), prob=prob, prompt="the banana",
                             segmenter="seg-0", latency_ms=1.0, task_id=tid,
                             encoding="raw")  # fmt: skip

        def composed(samples: Samples, prob: np.ndarray, name: str) -> bool:
            if value(samples, name, robot=robot) >= 1:
                return True
            publish(peer, mask(prob, int(time.monotonic() * 1e3)))
            return False

        got = svc.wait(lambda s: composed(s, blob(), "promptservo_constraints_out_total"), "out")
        assert value(got, "promptservo_target_lost_total", robot=robot) == 0
        empty = np.zeros((64, 64), np.uint8)
        got = svc.wait(lambda s: composed(s, empty, "promptservo_target_lost_total"), "lost")
        assert value(got, "promptservo_constraints_out_total", robot=robot) >= 2
        assert value(got, "promptservo_masks_in_total", robot=robot) >= 2
        assert value(got, "promptservo_compose_seconds_count") >= 2
    finally:
        svc.close()
    assert with_ids(caplog, "promptservo.composer", robot, tid)  # the unknown constraint


def test_servo_counts_commands_loop_rate_holds_and_outcomes(
    endpoint: str, peer: zenoh.Session, caplog: pytest.LogCaptureFixture
) -> None:
    from services.servo import service

    caplog.set_level(logging.INFO)
    robot, tid = "obs-servo-0", "t-servo"
    argv = ["--instance", "servo-obs", "--stale-hold", "0.3", "--stale-fail", "30"]
    svc = Running(service, [*argv, "--tick", "0.05", *bus_flags(endpoint)])
    q = np.array([0.0, 0.5, -0.5])
    fid = [0]

    def joints() -> JointState:
        fid[0] += 1
        js = JointState(robot=robot, frame_id=fid[0], q=q)
        publish(peer, js)
        return js

    try:
        start = TaskSpec(robot=robot, frame_id=0, task_id=tid, prompt="the banana")
        publish(peer, start)
        svc.wait(lambda s: value(s, "promptservo_tasks_active") == 1, "task running")

        def step(samples: Samples) -> bool:
            if value(samples, "promptservo_commands_out_total", robot=robot, kind="move") >= 3:
                return True
            js = joints()
            c = Constraints(robot=robot, frame_id=js.frame_id, source_frame_id=js.frame_id,
                            source_stamp_ns=js.stamp_ns, found=True, task_id=tid,
                            error=np.array([30.0, -20.0]), constraints=("p2p",),
                            labels=("p2p.x", "p2p.y"))  # fmt: skip
            publish(peer, c)
            return False

        svc.wait(step, "three controller steps", timeout=15)
        joints()  # a joint state, then silence: the watchdog holds the arm it moved
        got = svc.wait(
            lambda s: value(s, "promptservo_watchdog_holds_total", robot=robot) >= 1, "hold"
        )
        assert value(got, "promptservo_constraints_in_total", robot=robot) >= 3
        assert value(got, "promptservo_joint_states_in_total", robot=robot) >= 3
        assert value(got, "promptservo_commands_out_total", robot=robot, kind="hold") >= 1
        assert value(got, "promptservo_control_period_seconds_count") >= 2
        assert value(got, "promptservo_control_rate_hz", robot=robot) > 0
        assert total(got, "promptservo_task_outcomes_total") == 0
        cancel = TaskSpec(robot=robot, frame_id=1, task_id=tid, action="cancel")
        publish(peer, cancel)
        got = svc.wait(lambda s: total(s, "promptservo_task_outcomes_total") == 1, "outcome")
        assert value(got, "promptservo_task_outcomes_total", state="cancelled") == 1
        assert value(got, "promptservo_tasks_active") == 0
        assert value(got, "promptservo_control_rate_hz", robot=robot) == 0
        publish(peer, cancel)  # re-sent: its status is re-published, the outcome not recounted
        got = svc.wait(
            lambda s: value(s, "promptservo_task_messages_in_total", action="cancel") >= 2, "dup"
        )
        time.sleep(0.2)
        assert total(svc.scrape(), "promptservo_task_outcomes_total") == 1
    finally:
        svc.close()
    assert with_ids(caplog, "promptservo.servo", robot, tid)


def test_sim_counts_frames_commands_physics_and_outcomes(
    endpoint: str, peer: zenoh.Session, caplog: pytest.LogCaptureFixture, tmp_path: Path
) -> None:
    from services.sim import service

    caplog.set_level(logging.INFO)
    robot, tid = "robot-0", "t-sim"
    argv = ["--instance", "sim-obs", "--scene", "seed:5", "--rate", "20", "--no-video"]
    svc = Running(service, [*argv, "--out", str(tmp_path), *bus_flags(endpoint)])
    try:
        svc.wait(lambda s: value(s, "promptservo_frames_out_total", robot=robot) >= 1, "idle")
        publish(peer, TaskSpec(robot=robot, frame_id=0, task_id=tid, prompt="the yellow banana"))
        assert until(lambda: with_ids(caplog, "promptservo.sim", robot, tid))
        q = np.array([0.1, 0.4, -0.4])
        publish(peer, JointCommand(robot=robot, frame_id=1, q_target=q, task_id=tid))
        publish(peer, JointCommand(robot=robot, frame_id=2, q_target=q, task_id=tid, hold=True))
        got = svc.wait(lambda s: value(s, "promptservo_physics_steps_total", robot=robot) >= 2,
                       "two physics steps")  # fmt: skip
        assert value(got, "promptservo_commands_in_total", robot=robot, kind="move") == 1
        assert value(got, "promptservo_commands_in_total", robot=robot, kind="hold") == 1
        assert value(got, "promptservo_sim_seconds_total", robot=robot) > 0
        assert value(got, "promptservo_physics_step_seconds_count") >= 2
        assert value(got, "promptservo_joint_states_out_total", robot=robot) >= 2
        assert total(got, "promptservo_grasp_outcomes_total") == 0
        publish(peer, TaskStatus(robot=robot, frame_id=3, task_id=tid, state="cancelled",
                                 reason="cancelled by request"))  # fmt: skip
        svc.wait(lambda s: total(s, "promptservo_grasp_outcomes_total") == 1, "outcome")
    finally:
        svc.close()
    assert (tmp_path / robot / tid / "report.json").is_file()


def test_the_command_writes_json_logs_and_serves_metrics_from_the_environment(
    endpoint: str, peer: zenoh.Session
) -> None:
    """`python -m services.composer` as deployed: settings from the environment only."""
    port = free_port()
    env = {**os.environ, ENV_METRICS_PORT: str(port), ENV_LOG_FORMAT: "json"}
    env[ENV_METRICS_HOST] = "127.0.0.1"
    argv = [sys.executable, "-m", "services.composer", "--instance", "comp-cli", "--log-level",
            "INFO", *bus_flags(endpoint)]  # fmt: skip
    proc = subprocess.Popen(argv, env=env, stderr=subprocess.PIPE, text=True)
    base = f"http://127.0.0.1:{port}"
    try:

        def healthy() -> bool:
            assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
            try:
                return get(f"{base}/healthz")[0] == 200
            except OSError:
                return False

        assert until(healthy, timeout=30)
        publish(peer, TaskSpec(robot="obs-cli-0", frame_id=0, task_id="t-cli", prompt="x",
                               constraints=("bogus",)))  # fmt: skip
        samples = scrape(base)
        assert value(samples, "promptservo_service_info", service="composer",
                     instance="comp-cli", version=__version__) == 1  # fmt: skip
        time.sleep(0.5)
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=15)
    assert proc.returncode == 0, err
    rows = [json.loads(line) for line in err.splitlines() if line.strip()]
    assert rows and all(r["service"] == "composer" and r["instance"] == "comp-cli" for r in rows)
    assert any(r.get("robot") == "obs-cli-0" and r.get("task") == "t-cli" for r in rows), rows
    assert any("metrics at" in r["msg"] for r in rows)
