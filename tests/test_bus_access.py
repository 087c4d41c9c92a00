"""The closed bus of `promptservo up` on the wire: a real router with the configs that
services/launcher/buslock.py writes (user/password per identity, the access control of
services/bus/access.py), and clients that log in as each identity.

Shown: every robot topic reaches its subscribers from its one owner and from nobody else; a
liveliness token passes only under its holder's own service name; a queryable declared under
another service's key answers nothing; a client without credentials, or with a wrong password,
cannot join at all.
"""

from __future__ import annotations

import json
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from services.bus import keys
from services.bus.access import GRANTS, access_control
from services.launcher.buslock import write_bus_files

pytestmark = pytest.mark.timeout(120)

ROBOT = "arm-1"
OWNER = {
    "camera": "sim",
    "joints": "sim",
    "command": "servo",
    "status": "servo",
    "task": "gateway",
    "mask": "segmenter",
    "constraints": "composer",
}
"""The one identity allowed to publish each robot topic."""
READER = {
    "camera": "gateway",
    "joints": "servo",
    "command": "sim",
    "status": "gateway",
    "task": "servo",
    "mask": "composer",
    "constraints": "servo",
}
"""An identity allowed to subscribe to each topic (the test's listener)."""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def bus(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, zenoh.Session]]:
    port = _free_port()
    ep = f"tcp/127.0.0.1:{port}"
    files = write_bus_files(tmp_path_factory.mktemp("bus"), ep, ep)
    router = zenoh.open(zenoh.Config.from_file(str(files.router)))
    sessions = {n: zenoh.open(zenoh.Config.from_file(str(files.client(n)))) for n in GRANTS}
    sessions["_files"] = files  # type: ignore[assignment]
    try:
        yield sessions
    finally:
        for name, s in sessions.items():
            if not name.startswith("_"):
                s.close()
        router.close()


def _identities(bus: dict) -> list[str]:
    return [n for n in bus if not n.startswith("_")]


def test_the_files_are_private_and_fresh_at_every_start(tmp_path: Path) -> None:
    a = write_bus_files(tmp_path, "tcp/127.0.0.1:1", "tcp/127.0.0.1:1")
    first = (a.folder / "usrpwd.txt").read_text()
    b = write_bus_files(tmp_path, "tcp/127.0.0.1:1", "tcp/127.0.0.1:1")
    assert (b.folder / "usrpwd.txt").read_text() != first  # old passwords stop working
    assert a.folder.stat().st_mode & 0o777 == 0o700
    for path in a.folder.iterdir():
        assert path.stat().st_mode & 0o077 == 0, path
    users = [ln.split(":", 1)[0] for ln in first.splitlines()]
    assert users == list(GRANTS)
    cfg = json.loads(a.client("servo").read_text())
    assert cfg["transport"]["auth"]["usrpwd"]["user"] == "servo"
    assert "access_control" in json.loads(a.router.read_text())


def test_the_grants_reject_nonsense() -> None:
    with pytest.raises(ValueError):
        access_control("zids")


def test_each_robot_topic_passes_from_its_owner_only(bus: dict) -> None:
    got: dict[str, set[str]] = {t: set() for t in OWNER}
    lock = threading.Lock()
    subs = []
    for topic, reader in READER.items():

        def on(sample: zenoh.Sample, topic: str = topic) -> None:
            with lock:
                got[topic].add(sample.payload.to_string())

        subs.append(bus[reader].declare_subscriber(keys.all_robots_key(topic), on))
    time.sleep(0.5)
    for topic in OWNER:
        for who in _identities(bus):
            bus[who].put(keys.robot_key(ROBOT, topic), who)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        with lock:
            if all(OWNER[t] in got[t] for t in OWNER):
                break
        time.sleep(0.05)
    time.sleep(0.3)  # let any forged message that passed arrive too
    with lock:  # a session receives its own puts locally, past the router: leave those out
        assert {t: got[t] - {READER[t]} for t in got} == {t: {OWNER[t]} for t in OWNER}
    for sub in subs:
        sub.undeclare()


def test_a_subscriber_gets_only_what_it_is_granted(bus: dict) -> None:
    """The composer may not listen to commands (it has no use for them): a subscription
    beyond an identity's grant receives nothing."""
    got: list[str] = []
    sub = bus["composer"].declare_subscriber(
        keys.all_robots_key("command"), lambda s: got.append(s.payload.to_string())
    )
    ok: list[str] = []
    sub2 = bus["sim"].declare_subscriber(
        keys.all_robots_key("command"), lambda s: ok.append(s.payload.to_string())
    )
    time.sleep(0.5)
    deadline = time.monotonic() + 10
    while not ok and time.monotonic() < deadline:
        bus["servo"].put(keys.command_key(ROBOT), "cmd")
        time.sleep(0.1)
    time.sleep(0.3)
    assert ok and got == []
    sub.undeclare()
    sub2.undeclare()


def test_liveliness_tokens_pass_only_under_their_own_service_name(bus: dict) -> None:
    seen: set[str] = set()
    lock = threading.Lock()

    def on(sample: zenoh.Sample) -> None:
        with lock:
            seen.add(str(sample.key_expr))

    sub = bus["launcher"].liveliness().declare_subscriber(f"{keys.ALIVE}/**", on, history=True)
    tokens = []
    services = ("gateway", "servo", "sim", "segmenter", "composer")
    for who in _identities(bus):
        for service in services:
            tokens.append(bus[who].liveliness().declare_token(keys.alive_key(service, who)))
    expected = {keys.alive_key(s, s) for s in services}
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        with lock:
            if expected <= seen:
                break
        time.sleep(0.05)
    time.sleep(0.3)
    with lock:  # the watcher's own tokens are seen locally, past the router: leave them out
        assert {k for k in seen if not k.endswith("/launcher")} == expected
    for t in tokens:
        t.undeclare()
    sub.undeclare()


def test_a_queryable_under_another_services_key_answers_nothing(bus: dict) -> None:
    real = bus["sim"].declare_queryable(
        keys.info_key("sim", "sim-0"), lambda q: q.reply(q.key_expr, b"real")
    )
    forged = bus["composer"].declare_queryable(
        keys.info_key("sim", "sim-evil"), lambda q: q.reply(q.key_expr, b"forged")
    )
    seg = bus["composer"].declare_queryable(
        keys.segment_key("evil"), lambda q: q.reply(q.key_expr, b"forged-mask")
    )
    time.sleep(0.5)
    answers: list[str] = []
    deadline = time.monotonic() + 10
    while "real" not in answers and time.monotonic() < deadline:
        replies = bus["servo"].get(keys.info_pattern("sim"), timeout=1.0)
        answers = [r.ok.payload.to_string() for r in replies if r.ok is not None]
    assert answers == ["real"]
    masks = bus["gateway"].get(keys.segment_key("evil"), timeout=1.0)
    assert [r.ok.payload.to_string() for r in masks if r.ok is not None] == []
    for q in (real, forged, seg):
        q.undeclare()


@pytest.mark.parametrize("case", ["no-credentials", "wrong-password", "unknown-user"])
def test_a_client_without_valid_credentials_cannot_join(bus: dict, case: str) -> None:
    files = bus["_files"]
    cfg = json.loads(files.client("servo").read_text())
    if case == "no-credentials":
        del cfg["transport"]
    elif case == "wrong-password":
        cfg["transport"]["auth"]["usrpwd"]["password"] = "not-the-password"
    else:
        cfg["transport"]["auth"]["usrpwd"]["user"] = "mallory"
    config = zenoh.Config.from_json5(json.dumps(cfg))
    with pytest.raises(zenoh.ZError):
        zenoh.open(config)
