"""Session settings, and the bus plumbing live over a real Zenoh router on loopback."""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from services.bus import keys
from services.bus.messages import (
    CameraFrame,
    ContractError,
    JointState,
    Message,
    SegmentReply,
    SegmentRequest,
    ServiceInfo,
    TaskSpec,
    encode,
)
from services.bus.runtime import (
    BusRequestError,
    ChannelSubscriber,
    FifoSubscriber,
    LatestSubscriber,
    LivelinessWatcher,
    MessagePublisher,
    Responder,
    declare_liveliness,
    declare_publisher,
    default_instance_id,
    live_instances,
    open_router,
    publish,
    query_info,
    request,
    run_router,
    serve_info,
)
from services.bus.session import BusConfigError, BusSettings, add_bus_arguments, open_session

pytestmark = pytest.mark.timeout(60)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_bus_arguments(parser)
    return parser.parse_args(argv)


# ------------------------------------------------------------------------------------ settings


def test_flags_override_environment() -> None:
    env = {
        "PROMPTSERVO_ZENOH_CONNECT": "tcp/router:7447, tcp/backup:7447",
        "PROMPTSERVO_ZENOH_LISTEN": "tcp/0.0.0.0:7448",
        "PROMPTSERVO_ZENOH_MODE": "client",
        "PROMPTSERVO_ZENOH_MULTICAST": "off",
    }
    from_env = BusSettings.from_args(parse([]), env)
    assert from_env == BusSettings(
        mode="client",
        connect=("tcp/router:7447", "tcp/backup:7447"),
        listen=("tcp/0.0.0.0:7448",),
        multicast=False,
    )
    flags = parse(["--connect", "tcp/a:1", "--connect", "tcp/b:2", "--mode", "peer"])
    s = BusSettings.from_args(flags, env)
    assert s.connect == ("tcp/a:1", "tcp/b:2") and s.mode == "peer"
    assert s.listen == ("tcp/0.0.0.0:7448",)  # not given as a flag: the environment's
    assert BusSettings.from_args(parse(["--no-multicast"]), {}).multicast is False
    assert BusSettings.from_args(parse([]), {}) == BusSettings()
    assert BusSettings.from_args(parse(["--connect-wait", "2.5"]), {}).connect_wait_s == 2.5


def test_settings_build_the_zenoh_config(tmp_path: Path) -> None:
    cfg = BusSettings(mode="client", connect=("tcp/127.0.0.1:7447",), multicast=False).to_config()
    assert cfg.get_json("mode") == '"client"'
    assert cfg.get_json("connect/endpoints") == '["tcp/127.0.0.1:7447"]'
    assert cfg.get_json("scouting/multicast/enabled") == "false"
    base = tmp_path / "zenoh.json5"
    base.write_text(
        "{ // a json5 base file\n mode: 'peer', listen: { endpoints: ['tcp/127.0.0.1:7999'] },"
        " scouting: { multicast: { enabled: false } } }"
    )
    env = {"PROMPTSERVO_ZENOH_CONFIG": str(base)}
    s = BusSettings.from_args(parse(["--mode", "client", "--connect", "tcp/r:7447"]), env)
    cfg = s.to_config()
    assert cfg.get_json("mode") == '"client"'  # the flag wins over the file
    assert cfg.get_json("listen/endpoints") == '["tcp/127.0.0.1:7999"]'  # the file's
    assert cfg.get_json("scouting/multicast/enabled") == "false"


@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda: BusSettings(mode="server"), "not one of peer, client, router"),
        (lambda: BusSettings(connect=("localhost:7447",)), "<protocol>/<address>"),
        (lambda: BusSettings.from_env({"PROMPTSERVO_ZENOH_MULTICAST": "maybe"}), "1/0"),
        (lambda: BusSettings.from_env({"PROMPTSERVO_ZENOH_CONNECT_WAIT": "soon"}), "seconds"),
        (lambda: BusSettings(config_file="/nonexistent/zenoh.json5").to_config(), "not exist"),
    ],
)
def test_bad_settings_fail_clearly(make: Callable[[], object], match: str) -> None:
    with pytest.raises(BusConfigError, match=match):
        make()


def test_invalid_config_file_fails_clearly(tmp_path: Path) -> None:
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: 'server' }")
    with pytest.raises(BusConfigError, match="bad.json5' is invalid"):
        BusSettings(config_file=str(bad)).to_config()


def test_client_without_router_fails_with_a_hint() -> None:
    port = free_port()
    s = BusSettings(mode="client", connect=(f"tcp/127.0.0.1:{port}",), multicast=False)
    with pytest.raises(BusConfigError, match="promptservo router --listen"):
        open_session(s)
    t0 = time.monotonic()
    with pytest.raises(BusConfigError, match="after 0.4 s"):
        open_session(s.__class__(**{**s.__dict__, "connect_wait_s": 0.4}), retry_interval_s=0.1)
    assert time.monotonic() - t0 >= 0.35


def test_default_instance_id_is_a_valid_key_chunk() -> None:
    inst = default_instance_id("seg")
    assert keys.validate_id(inst, "instance id") == inst
    assert inst.startswith("seg-") and inst.endswith(str(os.getpid()))


# ------------------------------------------------------------------------------------ live bus


@pytest.fixture(scope="module")
def endpoint() -> Iterator[str]:
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = open_router([ep], multicast=False)
    yield ep
    router.close()


@pytest.fixture
def connect(endpoint: str) -> Iterator[Callable[[], zenoh.Session]]:
    """Opens client sessions to the test router; closes every one of them at teardown."""
    opened: list[zenoh.Session] = []

    def make() -> zenoh.Session:
        s = open_session(BusSettings(mode="client", connect=(endpoint,), multicast=False))
        opened.append(s)
        return s

    yield make
    for s in opened:
        if not s.is_closed():
            s.close()


def until(pred: Callable[[], bool], timeout: float = 3.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return pred()


def frame(i: int, robot: str = "arm-1", encoding: str = "raw") -> CameraFrame:
    img = np.zeros((24, 32, 3), np.uint8)
    img[..., 0] = i % 256
    img[4:10, 5:20] = (255, 200, 0)
    return CameraFrame(robot=robot, frame_id=i, image=img, encoding=encoding)  # type: ignore[arg-type]


def handshake(pub: MessagePublisher, sub: ChannelSubscriber, probe: Message) -> None:
    """Publish ``probe`` until it arrives, then drain: a new subscription reaches the router
    asynchronously (and a client's ``matching_status`` is no proof), so the first message
    published right after declaring can be missed."""
    deadline = time.monotonic() + 3.0
    while time.monotonic() < deadline:
        pub.put(probe)
        if sub.recv(timeout=0.05) is not None:
            time.sleep(0.05)
            while sub.try_recv() is not None:
                pass
            return
    raise AssertionError(f"{sub.key} never received from {pub.key}")


@pytest.mark.parametrize("encoding", ["raw", "png"])
def test_camera_frame_round_trip_over_the_router(
    connect: Callable[[], zenoh.Session], encoding: str
) -> None:
    a, b = connect(), connect()
    with (
        LatestSubscriber(b, keys.all_robots_key("camera"), CameraFrame) as sub,
        declare_publisher(a, "arm-7", "camera") as pub,
    ):
        handshake(pub, sub, frame(0, "arm-7"))
        sent = frame(3, "arm-7", encoding)
        pub.put(sent)
        got = sub.recv(timeout=3.0)
        assert got == sent
        assert got is not None and keys.robot_from_key(pub.key) == got.robot == "arm-7"


def test_latest_subscriber_keeps_only_the_newest_frame(
    connect: Callable[[], zenoh.Session],
) -> None:
    a, b = connect(), connect()
    with (
        LatestSubscriber(b, keys.camera_key("arm-1"), CameraFrame) as sub,
        declare_publisher(a, "arm-1", "camera") as pub,
    ):
        handshake(pub, sub, frame(0))
        for i in range(30):
            pub.put(frame(i))
        # The last frame is in once the channel holds frame 29; nothing older may be left.
        first = sub.recv(timeout=3.0)
        assert first is not None
        if first.frame_id != 29:  # the consumer raced ahead of the burst: newest must follow
            assert until(lambda: (m := sub.try_recv()) is not None and m.frame_id == 29)
        time.sleep(0.1)
        assert sub.try_recv() is None


def test_fifo_subscriber_keeps_every_task_in_order(connect: Callable[[], zenoh.Session]) -> None:
    a, b = connect(), connect()
    with (
        FifoSubscriber(b, keys.task_key("arm-1"), TaskSpec) as sub,
        declare_publisher(a, "arm-1", "task") as pub,
    ):
        handshake(pub, sub, TaskSpec(robot="arm-1", frame_id=99, task_id="probe", prompt="x"))
        for i in range(20):
            pub.put(TaskSpec(robot="arm-1", frame_id=i, task_id=f"t{i}", prompt="the mug"))
        got = [sub.recv(timeout=3.0) for _ in range(20)]
        assert [m.task_id for m in got if m is not None] == [f"t{i}" for i in range(20)]


def test_off_contract_samples_are_skipped_and_counted(
    connect: Callable[[], zenoh.Session],
) -> None:
    a, b = connect(), connect()
    with (
        FifoSubscriber(b, keys.all_robots_key("camera"), CameraFrame) as sub,
        declare_publisher(a, "arm-1", "camera") as pub,
    ):
        handshake(pub, sub, frame(0))
        a.put(keys.camera_key("arm-1"), b"not a promptservo message")
        a.put(keys.camera_key("arm-2"), encode(frame(1, "arm-1")))  # arm-1 frame, arm-2 key
        pub.put(frame(2))
        got = sub.recv(timeout=3.0)
        assert got is not None and got.frame_id == 2
        assert sub.rejected == 2
        assert sub.last_error is not None and "does not belong on" in str(sub.last_error)


def test_publishing_on_the_wrong_key_is_refused(connect: Callable[[], zenoh.Session]) -> None:
    a = connect()
    js = JointState(robot="arm-1", frame_id=0, q=[0.0])
    with pytest.raises(ContractError, match="does not belong on"):
        publish(a, js, key=keys.joints_key("arm-2"))
    with (
        pytest.raises(ContractError, match="does not belong on"),
        declare_publisher(a, "arm-1", "camera") as pub,
    ):
        pub.put(js)
    assert publish(a, js) > 0  # its own key


def test_consumer_thread_reads_until_closed(connect: Callable[[], zenoh.Session]) -> None:
    a, b = connect(), connect()
    seen: list[int] = []
    sub = FifoSubscriber(b, keys.joints_key("arm-1"), JointState)
    with declare_publisher(a, "arm-1", "joints") as pub:
        handshake(pub, sub, JointState(robot="arm-1", frame_id=99, q=[0.0]))
        thread = sub.run_in_thread(lambda m: seen.append(m.frame_id))
        for i in range(5):
            pub.put(JointState(robot="arm-1", frame_id=i, q=[float(i)]))
        assert until(lambda: len(seen) == 5)
    sub.close()
    thread.join(timeout=2.0)
    assert not thread.is_alive() and seen == [0, 1, 2, 3, 4]


def test_consumer_thread_ends_when_stop_is_set(connect: Callable[[], zenoh.Session]) -> None:
    stop = threading.Event()
    sub = LatestSubscriber(connect(), keys.camera_key("arm-1"), CameraFrame)
    thread = sub.run_in_thread(lambda m: None, stop=stop)
    time.sleep(0.05)
    assert thread.is_alive()
    stop.set()
    thread.join(timeout=2.0)
    assert not thread.is_alive() and sub.closed


def test_liveliness_tracks_instances_joining_and_leaving(
    connect: Callable[[], zenoh.Session],
) -> None:
    watcher_session, seg_a, seg_b = connect(), connect(), connect()
    changes: list[frozenset[str]] = []
    token_a = declare_liveliness(seg_a, "segmenter", "seg-a")  # dropped token = undeclared
    with LivelinessWatcher(watcher_session, "segmenter", on_change=changes.append) as watcher:
        # history=True: the instance alive before the watcher started is reported.
        assert watcher.wait_for(lambda s: "seg-a" in s, timeout=2.0)
        token_b = declare_liveliness(seg_b, "segmenter", "seg-b")
        token_c = declare_liveliness(seg_b, "composer", "comp-1")  # another service: not ours
        assert watcher.wait_for(lambda s: s == {"seg-a", "seg-b"}, timeout=2.0)
        assert live_instances(watcher_session, "segmenter") == ["seg-a", "seg-b"]
        assert live_instances(watcher_session, "composer") == ["comp-1"]
        token_b.undeclare()
        assert watcher.wait_for(lambda s: s == {"seg-a"}, timeout=2.0)
        t0 = time.monotonic()
        seg_a.close()  # a closed (or crashed) session takes its token with it
        del token_a, token_c
        assert watcher.wait_for(lambda s: not s, timeout=2.0)
        assert time.monotonic() - t0 < 2.0
        assert until(lambda: bool(changes) and changes[-1] == frozenset(), 1.0)
        assert changes == [
            frozenset({"seg-a"}),
            frozenset({"seg-a", "seg-b"}),
            frozenset({"seg-a"}),
            frozenset(),
        ]


def first_reply(session: zenoh.Session, key: str, req: SegmentRequest) -> SegmentReply:
    """The queryable's declaration reaches the router asynchronously: retry for a moment."""
    deadline = time.monotonic() + 3.0
    while True:
        try:
            return request(session, key, req, SegmentReply, timeout=0.5)
        except BusRequestError:
            if time.monotonic() > deadline:
                raise


def test_segment_request_reply(connect: Callable[[], zenoh.Session]) -> None:
    server, client = connect(), connect()

    def segment(req: SegmentRequest | None) -> SegmentReply:
        assert req is not None
        if req.prompt == "explode":
            raise RuntimeError("model is not loaded")
        gray = req.image if req.image.ndim == 2 else req.image.max(axis=2)
        return SegmentReply(
            frame_id=0,
            request_frame_id=req.frame_id,
            prob=np.where(gray > 128, 255, 0).astype(np.uint8),
            prompt=req.prompt,
            segmenter="seg-a",
            latency_ms=1.0,
        )

    img = np.zeros((16, 16, 3), np.uint8)
    img[2:6, 3:9, 1] = 250
    with Responder(server, keys.segment_key("seg-a"), SegmentRequest, segment):
        req = SegmentRequest(frame_id=9, image=img, prompt="the green block")
        reply = first_reply(client, keys.segment_key("seg-a"), req)
        assert reply.request_frame_id == 9 and reply.prob.shape == (16, 16)
        assert reply.prob.sum() == 255 * 4 * 6
        with pytest.raises(BusRequestError, match="RuntimeError: model is not loaded"):
            request(client, keys.segment_key("seg-a"), req.replace(prompt="explode"), SegmentReply)
        with pytest.raises(BusRequestError, match="ContractError"):
            request(client, keys.segment_key("seg-a"), frame(0), SegmentReply)
    with pytest.raises(BusRequestError, match="no reply from promptservo/segment/seg-b"):
        request(client, keys.segment_key("seg-b"), req, SegmentReply, timeout=0.3)


def test_service_info_is_served(connect: Callable[[], zenoh.Session]) -> None:
    a, b, c = connect(), connect(), connect()
    info_a = ServiceInfo(service="segmenter", instance="seg-a", pid=1, robots=("arm-1",))
    info_b = ServiceInfo(service="composer", instance="comp-1", pid=2)
    with serve_info(a, info_a), serve_info(b, info_b):
        assert until(lambda: len(query_info(c, timeout=0.5)) == 2)
        assert query_info(c, timeout=1.0) == [info_b, info_a]
        assert query_info(c, "segmenter", timeout=1.0) == [info_a]


# ------------------------------------------------------------------------------------ router


def test_run_router_stops_on_flag() -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    stop = threading.Event()
    lines: list[str] = []
    result: list[int] = []
    t = threading.Thread(
        target=lambda: result.append(run_router([ep], stop=stop, announce=lines.append))
    )
    t.start()
    try:
        assert until(lambda: bool(lines))
        assert ep in lines[0]
        s = open_session(BusSettings(mode="client", connect=(ep,), multicast=False))
        s.close()
    finally:
        stop.set()
        t.join(timeout=5)
    assert result == [0] and "shutting down" in lines[-1]


def test_router_command_runs_until_sigterm() -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen(
        [sys.executable, "-m", "services", "router", "--listen", ep, "--no-multicast"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert "listening on" in line and ep in line
        s = open_session(BusSettings(mode="client", connect=(ep,), multicast=False))
        s.close()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=5) == 0
        assert "shutting down" in proc.stdout.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_exit_with_channels_left_open_is_clean() -> None:
    """Without the atexit close, a reader blocked in Zenoh aborts the interpreter (status 134)."""
    code = f"""
import time
from services.bus import keys
from services.bus.messages import CameraFrame
from services.bus.runtime import LatestSubscriber, LivelinessWatcher, Responder, open_router
from services.bus.session import BusSettings, open_session
ep = "tcp/127.0.0.1:{free_port()}"
router = open_router([ep])
s = open_session(BusSettings(mode="client", connect=(ep,), multicast=False))
watcher = LivelinessWatcher(s, "segmenter")
sub = LatestSubscriber(s, keys.camera_key("arm-1"), CameraFrame)
sub.run_in_thread(print)
responder = Responder(s, keys.segment_key("seg-a"), None, lambda _: None)
print("ready", flush=True)
time.sleep(0.2)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=20)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "ready" in out.stdout
