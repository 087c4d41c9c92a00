"""The dashboard: the overlay drawing, the SSE stream on a real uvicorn server, and the page in
headless Chromium (Debian's ``chromium`` + ``chromium-driver``; ``make browser`` installs them)
driven with Selenium against a gateway whose in-memory bus is fed by a fake robot, segmenter,
composer and servo."""

from __future__ import annotations

import json
import shutil
import socket
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import pytest
import uvicorn

from services.bus.messages import CameraFrame, Constraints, JointState, MaskFrame, TaskStatus
from services.composer.constraints import compose
from services.composer.wire import to_message
from services.gateway.app import create_app
from services.gateway.bus import InMemoryBus, LiveView
from services.gateway.dashboard import (
    CONTENT_SECURITY_POLICY,
    composition_from,
    render_view,
    sse,
)
from services.gateway.security import SecuritySettings
from services.gateway.settings import GatewaySettings

pytestmark = pytest.mark.timeout(120)

ROBOT = "arm-0"
KEY = "dashboard-test-key-0123456789"
SIZE = 224
TABLE = (176, 140, 100)
BANANA = (235, 205, 40)
REPO = Path(__file__).resolve().parents[1]
S = 1_000_000_000


# ------------------------------------------------------------------------------------ scene


def scene(t: float, size: int = SIZE) -> tuple[np.ndarray, np.ndarray]:
    """A table with a banana-like ellipse drifting towards the end-effector point, and its
    exact mask (x 255)."""
    img = np.empty((size, size, 3), np.uint8)
    img[:] = TABLE
    img[:, :, 0] = np.clip(TABLE[0] + 12 * np.sin(np.arange(size) / 9.0), 0, 255).astype(np.uint8)
    cx = int(size * (0.30 + 0.15 * min(t, 1.0)))
    cy = int(size * (0.35 + 0.25 * min(t, 1.0)))
    mask = np.zeros((size, size), np.uint8)
    cv2.ellipse(mask, (cx, cy), (size // 6, size // 18), 30 + 20 * min(t, 1.0), 0, 360, 255, -1)
    img[mask > 0] = BANANA
    return img, mask


def camera(frame_id: int, t: float = 0.0, robot: str = ROBOT) -> tuple[CameraFrame, np.ndarray]:
    img, mask = scene(t)
    return CameraFrame(robot=robot, frame_id=frame_id, image=img), mask


def mask_frame(frame: CameraFrame, prob: np.ndarray, task_id: str | None, prompt: str) -> MaskFrame:
    return MaskFrame(
        robot=frame.robot,
        frame_id=frame.frame_id,
        source_frame_id=frame.frame_id,
        source_stamp_ns=frame.stamp_ns,
        prob=prob,
        prompt=prompt,
        segmenter="seg-test",
        latency_ms=12.5,
        task_id=task_id,
    )


def constraints_for(mask: MaskFrame, names: tuple[str, ...] = ("p2p", "par")) -> Constraints:
    return to_message(mask, compose(mask.prob.astype(np.float32) / 255.0, names), mask.frame_id)


def green_fraction(rgb: np.ndarray) -> float:
    """Pixels tinted by the overlay's mask colour (banana yellow blended with green)."""
    r, g, b = (rgb[..., i].astype(int) for i in range(3))
    return float(((g > r + 25) & (g > b + 80)).mean())


def near_fraction(rgb: np.ndarray, color: tuple[int, int, int], tol: int = 30) -> float:
    return float((np.abs(rgb.astype(int) - np.array(color)).max(axis=2) <= tol).mean())


# ------------------------------------------------------------------------------------ pure


def test_composition_from_the_wire_matches_the_composer() -> None:
    frame, prob = camera(1, 0.5)
    mask = mask_frame(frame, prob, "t1", "the banana")
    comp = compose(prob.astype(np.float32) / 255.0, ("p2p", "par"))
    msg = to_message(mask, comp, 7)
    back = composition_from(msg, (SIZE, SIZE))
    assert back.found and back.labels == comp.labels
    assert back.values == pytest.approx(comp.values)
    assert back.error_px == pytest.approx(comp.error_px)
    assert set(back.keypoints.points) == set(comp.keypoints.points)
    twice = composition_from(msg, (2 * SIZE, 2 * SIZE), scale=2)
    for name, p in comp.keypoints.points.items():
        assert twice.keypoints.points[name] == pytest.approx(2 * np.asarray(p[:2]))
    # a line a.x + b.y + c = 0 scaled by 2 keeps (a, b) and doubles c
    line = np.asarray(comp.keypoints.lines["target_line"])
    assert twice.keypoints.lines["target_line"] == pytest.approx([line[0], line[1], 2 * line[2]])


def test_render_view_draws_only_current_masks_and_scales_small_frames() -> None:
    assert render_view(LiveView(), now_ns=0) is None
    frame, prob = camera(3, 0.2)
    mask = mask_frame(frame, prob, "t1", "the banana")
    cons = constraints_for(mask)
    now = 100 * S
    view = LiveView(frame, now, mask, now, cons, now)
    out, summary = render_view(view, now_ns=now, task_id="t1")  # type: ignore[misc]
    assert out.shape == (2 * SIZE, 2 * SIZE, 3) and out.dtype == np.uint8
    assert summary["mask"]["prompt"] == "the banana" and summary["constraints"]["found"]
    assert summary["camera_frame_id"] == 3 and (summary["width"], summary["height"]) == (SIZE, SIZE)
    assert green_fraction(out) > 0.02  # the mask tint is drawn
    # stale (older than 2 s), or of another task: the bare camera frame, scaled up
    stale = LiveView(frame, now, mask, now - 3 * S, cons, now - 3 * S)
    for shown, task in ((stale, "t1"), (view, "t2")):
        bare, info = render_view(shown, now_ns=now, task_id=task)  # type: ignore[misc]
        assert info["mask"] is None and info["constraints"] is None
        assert green_fraction(bare) == 0.0
        big = cv2.resize(frame.image, (2 * SIZE, 2 * SIZE), interpolation=cv2.INTER_LINEAR)
        assert np.array_equal(bare, big)
    # constraints measured on another image size are not placed on this frame
    odd = cons.replace(image_shape=(SIZE, SIZE + 10))
    _, info = render_view(LiveView(frame, now, None, 0, odd, now), now_ns=now)  # type: ignore[misc]
    assert info["constraints"] is None


def test_sse_frames_are_one_line_events() -> None:
    text = sse("task", {"a": "x\ny", "b": [1, 2]})
    assert text.startswith("event: task\ndata: ") and text.endswith("\n\n")
    assert text.count("\n") == 3 and json.loads(text.split("data: ", 1)[1]) == {
        "a": "x\ny",
        "b": [1, 2],
    }


# ------------------------------------------------------------------------------------ server


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def until(pred: Callable[[], Any], timeout: float = 10.0, every: float = 0.05) -> Any:
    deadline = time.monotonic() + timeout
    while True:
        got = pred()
        if got or time.monotonic() > deadline:
            return got
        time.sleep(every)


@dataclass
class Served:
    base: str
    bus: InMemoryBus
    server: uvicorn.Server
    headers: dict[str, str] = field(default_factory=lambda: {"Authorization": f"Bearer {KEY}"})


@pytest.fixture
def served() -> Iterator[Served]:
    """The gateway on uvicorn (a thread, a free loopback port), API keys on, in-memory bus with
    the three services a task needs marked live."""
    bus = InMemoryBus()
    for service in ("segmenter", "composer", "servo"):
        bus.set_instances(service, f"{service}-1")
    app = create_app(
        bus,
        GatewaySettings(robot_timeout_s=5.0, ack_timeout_s=30.0, status_timeout_s=30.0),
        security=SecuritySettings(api_keys=(KEY,), rate_limit=None),
    )
    port = free_port()
    server = uvicorn.Server(
        uvicorn.Config(
            app,
            host="127.0.0.1",
            port=port,
            log_level="warning",
            lifespan="on",
            timeout_graceful_shutdown=1,
        )
    )
    thread = threading.Thread(target=server.run, name="uvicorn", daemon=True)
    thread.start()
    assert until(lambda: server.started, 15), "uvicorn did not start"
    try:
        yield Served(f"http://127.0.0.1:{port}", bus, server)
    finally:
        server.should_exit = True
        thread.join(10)


def see_robot(bus: InMemoryBus, robot: str = ROBOT) -> None:
    bus.see_joints(JointState(robot=robot, frame_id=1, q=np.array([0.1, -0.2, 0.3])))


class Events:
    """Reads an SSE response line by line into ``(event, data)`` pairs."""

    def __init__(self, response: httpx.Response) -> None:
        self.lines = response.iter_lines()

    def next(self) -> tuple[str, Any]:
        event, data, got = "message", None, False
        for line in self.lines:
            if line.startswith("event: "):
                event = line[7:]
            elif line.startswith("data: "):
                data, got = json.loads(line[6:]), True
            elif line == "" and got:
                return event, data
        raise EOFError("the stream ended")

    def until(self, event: str, pred: Callable[[Any], bool] = lambda d: True) -> Any:
        while True:
            name, data = self.next()
            if name == event and pred(data):
                return data


def test_stream_sends_frames_task_changes_and_ends(served: Served) -> None:
    bus = served.bus
    see_robot(bus)
    url = f"{served.base}/v1/robots/{ROBOT}/stream"
    with httpx.Client(timeout=10) as http:
        assert http.get(url).status_code == 401  # the API key middleware guards it
        r = http.get(f"{served.base}/v1/robots/arm-9/stream", headers=served.headers)
        assert r.status_code == 404 and "arm-0" in r.json()["detail"]
        frame, prob = camera(10)
        bus.see_live(frame)
        with http.stream("GET", url, params={"token": KEY, "fps": 10, "max_s": 20}) as resp:
            assert resp.status_code == 200
            assert resp.headers["content-type"].startswith("text/event-stream")
            events = Events(resp)
            assert events.until("hello")["robot"] == ROBOT
            assert until(lambda: bus.watchers.get(ROBOT) == 1, 2)
            first = events.until("frame")
            assert first["camera_frame_id"] == 10 and first["mask"] is None
            assert first["image"].startswith("data:image/jpeg;base64,")
            # a new camera frame, and a task with a mask: both show up
            task = http.post(
                f"{served.base}/v1/tasks",
                json={"robot": ROBOT, "prompt": "the banana", "constraints": ["p2p", "par"]},
                headers=served.headers,
            ).json()
            assert events.until("task", lambda d: d is not None)["state"] == "queued"
            assert events.until("robot", lambda d: d["busy"])["active_task"] == task["id"]
            frame2, prob2 = camera(11, 0.5)
            bus.see_live(frame2)
            mask = mask_frame(frame2, prob2, task["id"], "the banana")
            bus.see_live(mask)
            bus.see_live(constraints_for(mask))
            got = events.until("frame", lambda d: d["mask"] is not None)
            assert got["camera_frame_id"] == 11 and got["constraints"]["found"]
            bus.emit_status(
                TaskStatus(
                    robot=ROBOT,
                    frame_id=1,
                    task_id=task["id"],
                    state="servoing",
                    step=3,
                    history=np.array([[1, 9.0], [2, 6.0], [3, 4.0]]),
                )
            )
            servoing = events.until("task", lambda d: d["state"] == "servoing")
            assert servoing["history"] == [[1, 9.0], [2, 6.0], [3, 4.0]]
        # the client went away: the stream stops watching the robot
        assert until(lambda: ROBOT not in bus.watchers, 5), bus.watchers
        with http.stream("GET", url, params={"token": KEY, "max_s": 1}) as resp:
            events = Events(resp)
            assert events.until("bye")["reason"]
            with pytest.raises(EOFError):
                events.next()


def test_zenoh_bus_receives_a_robots_live_view_only_while_watched() -> None:
    from services.bus.runtime import declare_publisher, open_router
    from services.bus.session import BusSettings, open_session
    from services.gateway.zenoh_bus import ZenohGatewayBus

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_router([endpoint])
    settings = BusSettings(mode="client", connect=(endpoint,), multicast=False)
    peer = open_session(settings)
    bus = ZenohGatewayBus.open(settings, instance="gw-dash")
    pubs = {t: declare_publisher(peer, ROBOT, t) for t in ("camera", "mask", "constraints")}
    try:
        bus.start(lambda status: None)
        frame, prob = camera(5, 0.3)
        mask = mask_frame(frame, prob, "t1", "the banana")
        cons = constraints_for(mask)

        def publish_all() -> None:
            pubs["camera"].put(frame)
            pubs["mask"].put(mask)
            pubs["constraints"].put(cons)

        publish_all()
        assert bus.live_view(ROBOT) == LiveView()  # not watched: nothing received
        bus.watch(ROBOT)
        bus.watch(ROBOT)  # a second viewer shares the subscriptions

        def complete() -> LiveView | None:
            publish_all()
            view = bus.live_view(ROBOT)
            return view if None not in (view.camera, view.mask, view.constraints) else None

        view = until(complete, 10)
        assert view, "the watched robot's camera, mask and constraints never arrived"
        assert view.camera == frame and view.mask == mask and view.constraints == cons
        assert min(view.revision) > 0
        time.sleep(0.3)  # let the last puts land, then nothing new: the revision stands still
        settled = bus.live_view(ROBOT).revision
        assert bus.live_view(ROBOT).revision == settled
        bus.unwatch(ROBOT)
        assert bus.live_view(ROBOT).camera == frame  # one viewer left
        bus.unwatch(ROBOT)
        assert bus.live_view(ROBOT) == LiveView()
        bus.unwatch(ROBOT)  # harmless once gone
    finally:
        for pub in pubs.values():
            pub.close()
        bus.close()
        peer.close()
        router.close()


# ------------------------------------------------------------------------------------ browser


class FakePipeline:
    """Robot, segmenter, composer and servo in one thread, on the in-memory bus: camera at
    10 Hz; masks and constraints while a task is active; a servo that follows the task specs
    the gateway sends (probing, then servoing with a falling error, cancelled on cancel)."""

    def __init__(self, bus: InMemoryBus) -> None:
        self.bus = bus
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.run, name="fake-pipeline", daemon=True)

    def __enter__(self) -> FakePipeline:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join(5)

    def run(self) -> None:
        bus, seen, frame_id = self.bus, 0, 0
        active: dict[str, Any] | None = None
        while not self.stop.wait(0.1):
            frame_id += 1
            see_robot(bus)
            # take the new specs once: one the gateway appends meanwhile is read next time
            new = bus.sent[seen:]
            seen += len(new)
            for spec in new:
                if spec.action == "start":
                    active = {"spec": spec, "step": 0, "hist": [], "t0": time.monotonic()}
                    self.status(spec, "probing", 0, [])
                elif active is not None and spec.task_id == active["spec"].task_id:
                    self.status(spec, "cancelled", active["step"], active["hist"], "cancelled")
                    active = None
            t = 0.0 if active is None else min(1.0, (time.monotonic() - active["t0"]) / 6)
            frame, prob = camera(frame_id, t)
            bus.see_live(frame)
            if active is None:
                continue
            spec = active["spec"]
            mask = mask_frame(frame, prob, spec.task_id, spec.prompt)
            cons = to_message(mask, compose(prob / 255.0, spec.constraints), frame_id)
            bus.see_live(mask)
            bus.see_live(cons)
            active["step"] += 1
            err = float(np.linalg.norm(cons.error)) if cons.found else 0.0
            active["hist"].append([active["step"], err])
            self.status(spec, "servoing", active["step"], active["hist"])

    def status(self, spec: Any, state: str, step: int, hist: list, reason: str = "") -> None:
        self.bus.emit_status(
            TaskStatus(
                robot=spec.robot,
                frame_id=step,
                task_id=spec.task_id,
                state=state,  # type: ignore[arg-type]
                reason=reason,
                step=step,
                history=np.array(hist, dtype=float).reshape(-1, 2),
            )
        )


def chromium_paths() -> tuple[str, str]:
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    driver = shutil.which("chromedriver")
    if not browser or not driver:
        pytest.skip(
            "chromium / chromedriver not installed: run `make browser` "
            "(apt-get install chromium chromium-driver) to test the dashboard in a browser"
        )
    return browser, driver


@pytest.fixture
def browser(monkeypatch: pytest.MonkeyPatch) -> Iterator[Any]:
    chrome, chromedriver = chromium_paths()
    webdriver = pytest.importorskip("selenium.webdriver", reason="selenium (the dev extra)")
    from selenium.webdriver.chrome.service import Service

    monkeypatch.setenv("SE_OFFLINE", "true")  # Selenium Manager must never download a driver
    options = webdriver.ChromeOptions()
    options.binary_location = chrome
    for arg in (
        "--headless=new",
        "--no-sandbox",  # root in a container
        "--disable-dev-shm-usage",
        "--disable-gpu",
        "--window-size=1360,900",
        "--force-device-scale-factor=1",
        "--no-first-run",
        "--disable-extensions",
        "--disable-background-networking",
    ):
        options.add_argument(arg)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(executable_path=chromedriver), options=options)
    driver.set_page_load_timeout(30)
    try:
        yield driver
    finally:
        driver.quit()


def test_dashboard_in_headless_chromium(served: Served, browser: Any, tmp_path: Path) -> None:
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    def wait(pred: Callable[[Any], Any], what: str, timeout: float = 20) -> Any:
        return WebDriverWait(browser, timeout, poll_frequency=0.1).until(
            pred, message=f"{what}; page says: {text('message')!r}, {text('stream-state')!r}"
        )

    def text(element_id: str) -> str:
        return str(browser.find_element(By.ID, element_id).text)

    def attr(element_id: str, name: str) -> str:
        return str(browser.find_element(By.ID, element_id).get_attribute(name) or "")

    page = httpx.get(f"{served.base}/")
    assert page.status_code == 200 and page.headers["content-security-policy"]
    assert page.headers["content-security-policy"] == CONTENT_SECURITY_POLICY
    with FakePipeline(served.bus):
        browser.get(f"{served.base}/")
        # without a key the API answers 401 and the page says what to do
        wait(lambda d: "API key" in text("message"), "no hint about the missing API key")
        key = browser.find_element(By.ID, "api-key")
        key.send_keys(KEY)
        browser.find_element(By.CSS_SELECTOR, "#key-form button").click()
        wait(lambda d: attr("robot", "value") == ROBOT, "the robot list never offered arm-0")
        wait(lambda d: attr("live", "data-frame-id"), "no live frame arrived")
        first = int(attr("live", "data-frame-id"))
        wait(lambda d: int(attr("live", "data-frame-id") or 0) > first, "the live image froze")
        assert browser.execute_script("return localStorage.getItem('promptservo.apiKey')") == KEY

        prompt = browser.find_element(By.ID, "prompt")
        prompt.clear()
        prompt.send_keys("grasp the yellow banana")
        browser.find_element(By.CSS_SELECTOR, "#constraints input[value='p2l']").click()
        browser.find_element(By.ID, "start").click()
        wait(
            lambda d: attr("task-state", "data-state") in ("probing", "servoing"),
            "the task never started",
        )
        wait(lambda d: attr("task-state", "data-state") == "servoing", "never servoing")
        wait(lambda d: int(attr("plot", "data-points")) >= 15, "the error plot stayed empty")
        wait(lambda d: "grasp the yellow banana" in text("frame-info"), "no mask overlay")
        assert served.bus.sent[0].constraints == ("p2p", "p2l", "par")
        assert not browser.find_element(By.ID, "cancel").get_attribute("disabled")

        shot = tmp_path / "dashboard.png"
        assert browser.save_screenshot(str(shot))
        rect = browser.execute_script(
            "const r = document.getElementById('live').getBoundingClientRect();"
            "return [r.left, r.top, r.width, r.height, window.devicePixelRatio];"
        )
        resources = browser.execute_script(
            "return performance.getEntriesByType('resource').map(e => e.name);"
        )

        browser.find_element(By.ID, "cancel").click()
        wait(lambda d: attr("task-state", "data-state") == "cancelled", "cancel not shown")
        assert served.bus.sent[-1].action == "cancel"
        logs = browser.get_log("browser")

    runs = REPO / "runs"
    runs.mkdir(exist_ok=True)
    shutil.copyfile(shot, runs / "dashboard-screenshot.png")
    print(f"dashboard screenshot: {shot} (copied to {runs / 'dashboard-screenshot.png'})")

    # nothing but the gateway itself was fetched, and the page logged no errors
    assert resources and all(u.startswith(served.base) for u in resources), resources
    # (Chromium logs each 401 the page got before its key was entered; those are expected)
    severe = [e for e in logs if e["level"] == "SEVERE" and "(Unauthorized)" not in e["message"]]
    assert not severe, severe

    img = cv2.cvtColor(cv2.imread(str(shot), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    assert img.shape[0] > 400 and img.shape[1] > 800
    assert img.std() > 20, "the screenshot is blank"
    left, top, width, height, dpr = (float(v) for v in rect)
    assert width > 200 and height > 200, rect
    x0, y0 = int(left * dpr), int(top * dpr)
    live = img[y0 : y0 + int(height * dpr), x0 : x0 + int(width * dpr)]
    # the camera image fills its box (object-fit: contain, square frames): table colour,
    # the banana under the mask tint, and the overlay's drawing
    assert near_fraction(live, TABLE, 40) > 0.3, "the camera image is not in the live view"
    assert green_fraction(live) > 0.005, "the mask overlay is not in the live view"
    outside = np.concatenate(
        [img[:y0].reshape(-1, 3), img[y0 + int(height * dpr) :].reshape(-1, 3)]
    )
    assert near_fraction(outside[None], TABLE, 25) < 0.05  # the table is only in the live view


def test_dashboard_takes_the_key_from_its_address_and_says_idle(
    served: Served, browser: Any
) -> None:
    """``/?token=KEY`` logs the page in (and leaves the address); an idle robot reads as idle."""
    from selenium.webdriver.support.ui import WebDriverWait

    def wait(pred: Callable[[Any], Any], what: str, timeout: float = 20) -> Any:
        return WebDriverWait(browser, timeout, poll_frequency=0.1).until(pred, message=what)

    def attr(element_id: str, name: str) -> str:
        el = browser.execute_script(f"return document.getElementById('{element_id}')")
        return str(el.get_attribute(name) or "")

    with FakePipeline(served.bus):
        browser.get(f"{served.base}/?token={KEY}&fps=5")
        wait(lambda d: attr("robot", "value") == ROBOT, "the key from the address was not used")
        assert browser.execute_script("return localStorage.getItem('promptservo.apiKey')") == KEY
        assert "token" not in browser.current_url and "fps=5" in browser.current_url
        wait(lambda d: attr("live", "data-frame-id"), "no live frame arrived")
        wait(lambda d: attr("frame-info", "data-liveness") == "live", "a fresh frame is not live")
    # no task ran and the camera stopped: the last picture is an idle robot's, not a freeze
    wait(lambda d: attr("frame-info", "data-liveness") == "idle", "an idle robot not shown idle")
    text = browser.execute_script("return document.getElementById('frame-info').textContent")
    assert "robot idle" in text
