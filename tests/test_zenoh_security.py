"""The Zenoh security of deploy/zenoh/ on the wire: a real router (``promptservo router``) runs
the committed router-mtls.json5 / router-usrpwd.json5 with certificates from make-certs.sh, and
clients join with the committed client configs, exactly as the services do.

Shown: the servo's joint commands and the gateway's tasks reach their subscribers; the same
messages from any other identity are dropped by the router's access control, even though that
identity's shared topics still flow; a client without a valid certificate, or with a wrong
password, cannot connect at all.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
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
from services.bus.messages import JointCommand, JointState, Message, ServiceInfo, TaskSpec
from services.bus.runtime import (
    ChannelSubscriber,
    FifoSubscriber,
    LivelinessWatcher,
    declare_liveliness,
    declare_publisher,
    query_info,
    serve_info,
)
from services.bus.session import BusConfigError, BusSettings, open_session

REPO = Path(__file__).resolve().parents[1]
ZDIR = REPO / "deploy" / "zenoh"
MAKE_CERTS = ZDIR / "make-certs.sh"
SERVICES = ("gateway", "servo", "sim", "segmenter", "composer", "monitor")
INTRUDER = "intruder"
"""Holds a certificate (and a password) from the real CA, but is in no ACL subject."""
ROBOT = "arm-1"


def need_openssl() -> None:
    if shutil.which("openssl") is None or shutil.which("bash") is None:
        pytest.skip("openssl (and bash) are needed to make the test certificates: install openssl")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def make_certs(cwd: Path, *args: str) -> str:
    out = subprocess.run(
        ["bash", str(MAKE_CERTS), *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    return out.stdout


# ------------------------------------------------------------------------------------ fixtures


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A working directory laid out like the repo root: deploy/zenoh/certs from make-certs.sh,
    so the committed configs' relative paths resolve; rogue/certs is another, untrusted CA."""
    need_openssl()
    root = tmp_path_factory.mktemp("zenoh-pki")
    make_certs(root, *SERVICES, INTRUDER)
    make_certs(root, "--out", "rogue/certs", "servo")
    return root


@contextlib.contextmanager
def run_router(cwd: Path, config: str, *, listen: bool = True) -> Iterator[str]:
    """``promptservo router --zenoh-config deploy/zenoh/<config>`` (on a free port, or where
    the file says); yields the endpoint it announces."""
    port = free_port()
    cmd = [sys.executable, "-m", "services", "router", "--zenoh-config", str(ZDIR / config)]
    cmd += ["--listen", f"tls/127.0.0.1:{port}"] if listen else []
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(
        cmd, cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert "listening on" in line, line + proc.stdout.read()
        # Keep reading, so that a chatty RUST_LOG cannot fill the pipe and stall the router.
        threading.Thread(target=proc.stdout.read, daemon=True).start()
        yield line.rsplit("listening on ", 1)[1].strip()
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.fixture(scope="module")
def mtls_router(pki: Path) -> Iterator[str]:
    with run_router(pki, "router-mtls.json5") as ep:
        yield ep


@pytest.fixture(scope="module")
def usrpwd_router(pki: Path) -> Iterator[str]:
    with run_router(pki, "router-usrpwd.json5") as ep:
        yield ep


Join = Callable[[str], zenoh.Session]


@contextlib.contextmanager
def _joiner(pki: Path, endpoint: str, config_of: Callable[[str], Path]) -> Iterator[Join]:
    opened: list[zenoh.Session] = []

    def join(name: str) -> zenoh.Session:
        # The committed config, overriding only the endpoint (as --connect does in compose).
        settings = BusSettings(config_file=str(config_of(name)), connect=(endpoint,))
        with contextlib.chdir(pki):  # the configs' paths are relative to the working dir
            session = open_session(settings)
        opened.append(session)
        return session

    yield join
    for s in opened:
        s.close()


@pytest.fixture
def mtls(pki: Path, mtls_router: str) -> Iterator[Join]:
    """Open a session as ``name`` with deploy/zenoh/client-<name>.json5 (mutual TLS)."""

    def config_of(name: str) -> Path:
        if name == INTRUDER:  # same CA, CN unknown to the ACL: client-servo.json5, other files
            return write_config(pki, "client-servo.json5", "servo", INTRUDER)
        return ZDIR / f"client-{name}.json5"

    with _joiner(pki, mtls_router, config_of) as join:
        yield join


@pytest.fixture
def usrpwd(pki: Path, usrpwd_router: str) -> Iterator[Join]:
    """Open a session as ``name`` with the client config make-certs.sh made for it."""
    with _joiner(
        pki, usrpwd_router, lambda n: pki / "deploy/zenoh/certs" / f"client-{n}-usrpwd.json5"
    ) as join:
        yield join


def write_config(pki: Path, base: str, old: str, new: str, src: Path = ZDIR) -> Path:
    """A variant of a committed config with one string replaced (a cert path, a password)."""
    text = (src / base).read_text()
    assert old in text
    path = pki / f"variant-{len(list(pki.glob('variant-*')))}.json5"
    path.write_text(text.replace(old, new))
    return path


# ------------------------------------------------------------------------------------ helpers


def command(i: int, task: str) -> JointCommand:
    return JointCommand(robot=ROBOT, frame_id=i, q_target=np.array([0.1 * i, -0.2]), task_id=task)


def task(i: int, task_id: str) -> TaskSpec:
    return TaskSpec(robot=ROBOT, frame_id=i, task_id=task_id, prompt="the red mug")


def joints(i: int) -> JointState:
    return JointState(robot=ROBOT, frame_id=i, q=np.array([0.3, 0.4]))


def deliver(
    session: zenoh.Session, probe: Message, sub: ChannelSubscriber, timeout: float = 3.0
) -> list[Message] | None:
    """Publish ``probe`` until ``sub`` receives a message equal to it (a new subscription
    reaches the router asynchronously); returns everything received meanwhile, or None if the
    probe never arrived."""
    got: list[Message] = []
    with declare_publisher(session, probe.robot, probe.TYPE) as pub:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            pub.put(probe)
            msg = sub.recv(timeout=0.05)
            while msg is not None:
                got.append(msg)
                if msg == probe:
                    return got
                msg = sub.try_recv()
    return None


def drain(sub: ChannelSubscriber, settle: float = 0.3) -> list[Message]:
    time.sleep(settle)
    out = []
    while (m := sub.try_recv()) is not None:
        out.append(m)
    return out


# ------------------------------------------------------------------------------------ mTLS


def test_authorised_services_work_over_mutual_tls(mtls: Join) -> None:
    """Commands, tasks, shared streams, liveliness and queries all pass for the right CNs."""
    servo, sim, gateway, segmenter = mtls("servo"), mtls("sim"), mtls("gateway"), mtls("segmenter")
    with (
        FifoSubscriber(sim, keys.all_robots_key("command"), JointCommand) as commands,
        FifoSubscriber(servo, keys.all_robots_key("task"), TaskSpec) as tasks,
        FifoSubscriber(gateway, keys.all_robots_key("joints"), JointState) as states,
    ):
        assert deliver(servo, command(1, "t-servo"), commands) is not None
        assert deliver(gateway, task(2, "t-gateway"), tasks) is not None
        assert deliver(sim, joints(3), states) is not None

    token = declare_liveliness(segmenter, "segmenter", "seg-0")
    info = serve_info(segmenter, ServiceInfo(service="segmenter", instance="seg-0"))
    try:
        with LivelinessWatcher(gateway, "segmenter") as watcher:
            assert watcher.wait_for(lambda live: "seg-0" in live, timeout=3.0)
        deadline = time.monotonic() + 3.0
        found: list[ServiceInfo] = []
        while not found and time.monotonic() < deadline:
            found = query_info(gateway, "segmenter", timeout=1.0)
        assert [i.instance for i in found] == ["seg-0"]
    finally:
        info.close()
        token.undeclare()


@pytest.mark.parametrize("rogue", ["sim", "gateway", "composer", "monitor", INTRUDER])
def test_only_the_servo_can_publish_joint_commands(mtls: Join, rogue: str) -> None:
    servo, sim, intruder = mtls("servo"), mtls("sim"), mtls(rogue)
    with (
        FifoSubscriber(sim, keys.all_robots_key("command"), JointCommand) as commands,
        FifoSubscriber(mtls("gateway"), keys.all_robots_key("joints"), JointState) as states,
    ):
        # Joint states pass from the sim, their one publisher, and from nobody else: every
        # identity may publish only its own topics (services/bus/access.py).
        reached = deliver(intruder, joints(7), states, timeout=3.0 if rogue == "sim" else 1.0)
        assert (reached is not None) == (rogue == "sim")
        # The sim's subscription is live at the router before the rogue tries.
        assert deliver(servo, command(0, "t-servo"), commands) is not None
        with declare_publisher(intruder, ROBOT, "command") as pub:
            for i in range(20):
                pub.put(command(i, "t-rogue"))
        time.sleep(0.2)
        got = deliver(servo, command(99, "t-servo"), commands)
        assert got is not None, "the servo's command did not arrive"
        got += drain(commands)
        assert {m.task_id for m in got} == {"t-servo"}, f"{rogue}'s command was delivered"


@pytest.mark.parametrize("rogue", ["sim", "servo", "segmenter", INTRUDER])
def test_only_the_gateway_can_publish_tasks(mtls: Join, rogue: str) -> None:
    gateway, servo, intruder = mtls("gateway"), mtls("servo"), mtls(rogue)
    with FifoSubscriber(servo, keys.all_robots_key("task"), TaskSpec) as tasks:
        assert deliver(gateway, task(0, "t-gateway"), tasks) is not None
        with declare_publisher(intruder, ROBOT, "task") as pub:
            for i in range(20):
                pub.put(task(i, "t-rogue"))
                pub.put(task(i, "t-rogue").replace(action="cancel", prompt=""))
        time.sleep(0.2)
        got = deliver(gateway, task(99, "t-gateway"), tasks)
        assert got is not None, "the gateway's task did not arrive"
        got += drain(tasks)
        assert {m.task_id for m in got} == {"t-gateway"}, f"{rogue}'s task was delivered"


def test_an_identity_in_no_subject_receives_nothing(mtls: Join) -> None:
    sim, monitor, intruder = mtls("sim"), mtls("monitor"), mtls(INTRUDER)
    with (
        FifoSubscriber(intruder, keys.robot_pattern(ROBOT), None) as spy,
        # A wide subscription (every topic of one robot) passes for a known identity.
        FifoSubscriber(monitor, keys.robot_pattern(ROBOT), None) as watcher,
    ):
        assert deliver(sim, joints(5), watcher) is not None
        assert drain(spy) == []


def _no_cert(pki: Path) -> Path:
    return ZDIR / "client-tls.json5"  # trusts the router, presents no certificate


def _other_ca(pki: Path) -> Path:  # a servo certificate signed by an untrusted CA
    return write_config(
        pki, "client-servo.json5", "deploy/zenoh/certs/servo.", "rogue/certs/servo."
    )


def _plain_tcp(pki: Path) -> Path:
    path = pki / "plain-client.json5"
    path.write_text('{ mode: "client", scouting: { multicast: { enabled: false } } }')
    return path


@pytest.mark.parametrize("client", [_no_cert, _other_ca, _plain_tcp])
def test_a_client_without_a_valid_certificate_cannot_connect(
    pki: Path, mtls_router: str, mtls: Join, client: Callable[[Path], Path]
) -> None:
    mtls("servo").close()  # the router is up and takes a valid certificate
    endpoint = mtls_router.replace("tls/", "tcp/") if client is _plain_tcp else mtls_router
    settings = BusSettings(config_file=str(client(pki)), connect=(endpoint,))
    with contextlib.chdir(pki), pytest.raises(BusConfigError, match="cannot open a Zenoh session"):
        open_session(settings)


def test_a_missing_certificate_file_is_named(tmp_path: Path) -> None:
    settings = BusSettings(config_file=str(ZDIR / "client-servo.json5"))
    with contextlib.chdir(tmp_path), pytest.raises(BusConfigError, match="servo.pem.*make-certs"):
        settings.to_config()


# ------------------------------------------------------------------------------------ usrpwd


def test_user_password_authorises_by_username(usrpwd: Join) -> None:
    servo, sim, gateway = usrpwd("servo"), usrpwd("sim"), usrpwd("gateway")
    rogue = usrpwd("composer")
    with FifoSubscriber(sim, keys.all_robots_key("command"), JointCommand) as commands:
        assert deliver(servo, command(0, "t-servo"), commands) is not None
        with declare_publisher(rogue, ROBOT, "command") as pub:
            for i in range(10):
                pub.put(command(i, "t-rogue"))
        with declare_publisher(gateway, ROBOT, "command") as pub:
            pub.put(command(0, "t-gateway"))
        time.sleep(0.2)
        got = deliver(servo, command(99, "t-servo"), commands)
        assert got is not None
        assert {m.task_id for m in got + drain(commands)} == {"t-servo"}


@pytest.mark.parametrize("case", ["wrong-password", "unknown-user", "no-credentials"])
def test_user_password_refuses_bad_credentials(
    pki: Path, usrpwd_router: str, usrpwd: Join, case: str
) -> None:
    usrpwd("servo").close()  # the right password gets in
    certs = pki / "deploy/zenoh/certs"
    password = dict(line.split(":", 1) for line in (certs / "usrpwd.txt").read_text().splitlines())[
        "servo"
    ]
    if case == "wrong-password":
        config = write_config(pki, "client-servo-usrpwd.json5", password, "0" * 48, certs)
    elif case == "unknown-user":
        config = write_config(pki, "client-servo-usrpwd.json5", 'user: "servo"', 'user: "x"', certs)
    else:
        config = ZDIR / "client-tls.json5"
    settings = BusSettings(config_file=str(config), connect=(usrpwd_router,))
    with contextlib.chdir(pki), pytest.raises(BusConfigError, match="cannot open a Zenoh session"):
        open_session(settings)


# ------------------------------------------------------------------------------------ configs


def _acl(name: str) -> dict:
    config = zenoh.Config.from_file(str(ZDIR / name))
    return json.loads(config.get_json("access_control"))


def test_the_deploy_routers_carry_the_grant_table_of_services_bus_access() -> None:
    """One table for every router: `up`'s closed bus and both deploy configs (the per-identity
    rules themselves are tested on the wire in tests/test_bus_access.py)."""
    from services.bus.access import deploy_access_control

    for name, field in (("router-mtls.json5", "cert_common_names"),
                        ("router-usrpwd.json5", "usernames")):  # fmt: skip
        acl, want = _acl(name), deploy_access_control(field)
        assert acl["enabled"] and acl["default_permission"] == "deny"
        assert _same_rules(acl, want)
        subjects = {s["id"]: s[field] for s in acl["subjects"]}
        assert subjects == {s["id"]: s[field] for s in want["subjects"]}
        assert set(subjects["known"]) == set(SERVICES)
        assert [(p["id"], p["rules"], p["subjects"]) for p in acl["policies"]] == [
            (p["id"], p["rules"], p["subjects"]) for p in want["policies"]
        ]


def _same_rules(acl: dict, want: dict) -> bool:
    keep = ("id", "permission", "flows", "messages", "key_exprs")
    return [{k: r[k] for k in keep} for r in acl["rules"]] == [
        {k: r[k] for k in keep} for r in want["rules"]
    ]


def test_make_certs_is_idempotent_and_adds_only_what_is_missing(tmp_path: Path) -> None:
    need_openssl()
    assert "Usage:" in make_certs(tmp_path, "--help")
    make_certs(tmp_path, "--out", "c", "servo")
    before = {p.name: p.read_bytes() for p in (tmp_path / "c").iterdir()}
    assert "already exists" in make_certs(tmp_path, "--out", "c", "servo")
    make_certs(tmp_path, "--out", "c", "servo", "sim")
    after = {p.name: p.read_bytes() for p in (tmp_path / "c").iterdir()}
    assert {k: after[k] for k in before if k != "ca.srl" and k != "usrpwd.txt"} == {
        k: v for k, v in before.items() if k != "ca.srl" and k != "usrpwd.txt"
    }
    assert after["usrpwd.txt"].startswith(before["usrpwd.txt"])
    assert {"sim.pem", "sim.key", "client-sim-usrpwd.json5"} <= set(after) - set(before)
    subject = subprocess.run(
        ["openssl", "x509", "-in", str(tmp_path / "c/sim.pem"), "-noout", "-subject"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    assert "CN = sim" in subject or "CN=sim" in subject


def test_router_listens_where_its_config_file_says(tmp_path: Path) -> None:
    """Without --listen, `promptservo router --zenoh-config` uses the file's endpoints (a
    TLS-only file must not get the tcp default, which its protocol whitelist would refuse)."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    config = write_config(tmp_path, "router.json5", "tcp/[::]:7447", ep)
    with run_router(tmp_path, str(config), listen=False) as announced:
        assert announced == ep
        open_session(BusSettings(mode="client", connect=(ep,), multicast=False)).close()


@pytest.mark.parametrize("name", sorted(p.name for p in ZDIR.glob("*.json5")))
def test_every_config_loads_on_the_installed_zenoh(name: str) -> None:
    """Zenoh parses its config strictly (an unknown key or message type is an error)."""
    config = zenoh.Config.from_file(str(ZDIR / name))
    assert json.loads(config.get_json("mode")) == name.split("-")[0].removesuffix(".json5")
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False


def test_tls_router_takes_any_client_that_trusts_it(pki: Path) -> None:
    with run_router(pki, "router-tls.json5") as ep:
        with _joiner(pki, ep, lambda _: ZDIR / "client-tls.json5") as join:
            a, b = join("a"), join("b")
            with FifoSubscriber(b, keys.all_robots_key("command"), JointCommand) as commands:
                # No identities, so no access control: anyone may command (hence mtls/usrpwd).
                assert deliver(a, command(1, "t-any"), commands) is not None
        plain = BusSettings(mode="client", connect=(ep.replace("tls/", "tcp/"),), multicast=False)
        with pytest.raises(BusConfigError, match="cannot open a Zenoh session"):
            open_session(plain)
