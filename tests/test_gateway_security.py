"""Gateway security: API keys, body size, rate limits, CORS, metrics of refusals, no key in logs."""

from __future__ import annotations

import argparse
import logging
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from starlette.applications import Starlette
from starlette.routing import WebSocketRoute
from starlette.websockets import WebSocket, WebSocketDisconnect

from services.gateway.app import create_app
from services.gateway.bus import InMemoryBus
from services.gateway.security import (
    ENV_API_KEYS,
    ENV_API_KEYS_FILE,
    ENV_AUTH,
    RateLimit,
    RedactTokenFilter,
    SecurityConfigError,
    SecurityMiddleware,
    SecuritySettings,
    TokenBuckets,
    fingerprint,
    load_key_file,
    new_api_key,
    parse_rate_limit,
    redact_token,
)

KEY = "k-" + "a" * 30
OTHER = "k-" + "b" * 30


def make_client(**kw: Any) -> TestClient:
    security = kw.pop("security", None) or SecuritySettings(api_keys=[KEY, OTHER], **kw)
    return TestClient(create_app(InMemoryBus(), security=security))


@pytest.fixture
def client() -> Iterator[TestClient]:
    with make_client(rate_limit=None) as c:
        yield c


def auth(key: str = KEY) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


def metric(client: TestClient, line_start: str) -> float:
    for line in client.get("/metrics").text.splitlines():
        if line.startswith(line_start):
            return float(line.rsplit(" ", 1)[1])
    raise AssertionError(f"no metric line starts with {line_start!r}")


# ------------------------------------------------------------------------------------ settings


def test_no_keys_refuses_with_a_message_that_says_what_to_do() -> None:
    with pytest.raises(SecurityConfigError) as err:
        SecuritySettings()
    msg = str(err.value)
    for hint in ("--api-keys-file", ENV_API_KEYS_FILE, ENV_API_KEYS, "--no-auth", ENV_AUTH):
        assert hint in msg
    with pytest.raises(SecurityConfigError):
        SecuritySettings.from_sources(env={})
    with pytest.raises(SecurityConfigError):  # create_app reads the environment by default
        create_app(InMemoryBus())


def test_keys_from_file_and_environment_add_up(tmp_path: Path) -> None:
    f = tmp_path / "keys"
    f.write_text(f"# the gateway's keys\n\n  {KEY}  \n# {OTHER} is commented out\n")
    assert load_key_file(f) == [KEY]
    third = new_api_key()
    s = SecuritySettings.from_sources(keys_file=f, env={ENV_API_KEYS: f" {OTHER}, ,{third}"})
    assert s.auth and len(s.digests) == 3
    assert s.check(KEY) and s.check(OTHER) and s.check(third) == fingerprint(third)
    assert s.check("k-" + "c" * 30) is None and s.check("") is None
    env = {ENV_API_KEYS_FILE: str(f)}
    assert SecuritySettings.from_sources(env=env).check(KEY) == fingerprint(KEY)
    # the settings hold digests only: no key in their repr, nor in what the log line says
    assert KEY not in repr(s) and OTHER not in repr(s) and KEY not in s.describe()
    assert fingerprint(KEY) in s.describe() and len(fingerprint(KEY)) == 12


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("short\n", "at least 16"),
        ("has a space in it, long enough\n", "spaces"),
        ("# only comments\n\n", "holds no keys"),
    ],
)
def test_bad_key_files_are_named(tmp_path: Path, text: str, needle: str) -> None:
    f = tmp_path / "keys"
    f.write_text(text)
    with pytest.raises(SecurityConfigError, match=needle) as err:
        load_key_file(f)
    assert str(f) in str(err.value)
    with pytest.raises(SecurityConfigError, match="does not exist"):
        load_key_file(tmp_path / "missing")


def test_auth_off_only_when_asked_and_never_with_keys() -> None:
    assert SecuritySettings.from_sources(no_auth=True, env={}).auth is False
    assert SecuritySettings.from_sources(env={ENV_AUTH: "off"}).auth is False
    assert SecuritySettings.from_sources(env={ENV_AUTH: "on", ENV_API_KEYS: KEY}).auth is True
    with pytest.raises(SecurityConfigError, match="drop one"):
        SecuritySettings.from_sources(no_auth=True, env={ENV_API_KEYS: KEY})
    with pytest.raises(SecurityConfigError, match=ENV_AUTH):
        SecuritySettings.from_sources(env={ENV_AUTH: "maybe"})
    with pytest.raises(SecurityConfigError, match="CORS origin"):
        SecuritySettings.disabled(cors_origins=("http://x.org/path",))
    with pytest.raises(SecurityConfigError, match="max body"):
        SecuritySettings.disabled(max_body_bytes=0)


def test_rate_limit_parsing() -> None:
    assert parse_rate_limit("20/s") == RateLimit(20.0, 20.0)
    assert parse_rate_limit("600/min") == RateLimit(10.0, 10.0)
    assert parse_rate_limit("5") == RateLimit(5.0, 5.0)
    assert parse_rate_limit("30/h") == RateLimit(30 / 3600, 1.0)
    assert parse_rate_limit("2/s", burst=8) == RateLimit(2.0, 8.0)
    assert parse_rate_limit("0") is None and parse_rate_limit("off") is None
    for bad in ("fast", "5/week", "-1/s"):
        with pytest.raises(SecurityConfigError, match="N/s"):
            parse_rate_limit(bad)


def test_token_buckets_refill_per_caller_on_a_fake_clock() -> None:
    now = [100.0]
    buckets = TokenBuckets(RateLimit(2.0, 3.0), clock=lambda: now[0], max_buckets=2)
    assert [buckets.take("a") for _ in range(3)] == [0.0, 0.0, 0.0]
    assert buckets.take("a") == pytest.approx(0.5)  # empty: one token back in 1/2 s
    assert buckets.take("b") == 0.0  # another caller has its own bucket
    now[0] += 0.5
    assert buckets.take("a") == 0.0 and buckets.take("a") == pytest.approx(0.5)
    now[0] += 10
    assert [buckets.take("a") for _ in range(4)][-1] > 0  # refills to the burst, not beyond
    buckets.take("c")  # a third caller drops the least recently seen ("b")
    assert set(buckets._buckets) == {"a", "c"}


def test_query_tokens_are_redacted() -> None:
    assert redact_token("robot=arm-0&token=s3cret&x=1") == "robot=arm-0&token=***&x=1"
    assert redact_token("robot=arm-0") == "robot=arm-0"
    record = logging.LogRecord(
        "uvicorn.access", logging.INFO, "", 0, '%s - "%s %s HTTP/%s" %d',
        ("1.2.3.4:5", "GET", "/v1/robots/a/stream?token=s3cret", "1.1", 200), None,
    )  # fmt: skip
    assert RedactTokenFilter().filter(record)
    assert "s3cret" not in record.getMessage() and "token=***" in record.getMessage()


# ------------------------------------------------------------------------------------ the app


def test_v1_needs_a_key_and_other_paths_do_not(client: TestClient) -> None:
    r = client.get("/v1/tasks")
    assert r.status_code == 401 and r.headers["www-authenticate"].startswith("Bearer")
    assert "Authorization: Bearer" in r.json()["detail"]
    r = client.get("/v1/tasks", headers=auth("k-" + "z" * 30))
    assert r.status_code == 401 and r.json() == {
        "detail": "the API key is not valid for this gateway"
    }
    r = client.get("/v1/tasks", headers={"Authorization": f"Basic {KEY}"})
    assert r.status_code == 401 and "Bearer" in r.json()["detail"]
    assert client.get("/v1/tasks", headers=auth()).status_code == 200
    assert client.get("/v1/tasks", headers=auth(OTHER)).status_code == 200
    assert client.get("/v1/nothing-here", headers=auth()).status_code == 404
    assert client.get("/v1/nothing-here").status_code == 401  # no probing for routes
    for path in ("/healthz", "/metrics", "/docs", "/openapi.json"):
        assert client.get(path).status_code == 200, path
    assert client.get("/").status_code != 401


def test_token_in_the_query_on_get_only(client: TestClient) -> None:
    assert client.get(f"/v1/tasks?token={KEY}&limit=5").status_code == 200
    assert client.get(f"/v1/robots?token={OTHER}").status_code == 200
    assert client.get("/v1/tasks?token=wrong-but-long-enough").status_code == 401
    r = client.post(f"/v1/tasks?token={KEY}", json={"prompt": "the mug"})
    assert r.status_code == 401 and "GET only" in r.json()["detail"]
    r = client.post("/v1/tasks", json={"prompt": "the mug"}, headers=auth())
    assert r.status_code == 422  # authenticated: on to the API's own checks (no robot)


def test_body_size_limit_by_length_and_while_chunked() -> None:
    with make_client(rate_limit=None, max_body_bytes=1000) as c:
        big = {"prompt": "x" * 2000}
        r = c.post("/v1/tasks", json=big, headers=auth())
        assert r.status_code == 413 and "--max-body-bytes" in r.json()["detail"]

        def chunks(n: int) -> Iterator[bytes]:
            yield b'{"prompt": "'
            for _ in range(n):
                yield b"x" * 100
            yield b'"}'

        headers = {**auth(), "Content-Type": "application/json"}
        r = c.post("/v1/tasks", content=chunks(20), headers=headers)
        assert r.status_code == 413
        r = c.post("/v1/tasks", content=chunks(1), headers=headers)
        assert r.status_code == 422, r.text  # small enough: read, replayed, validated
        assert r.json()["detail"][0]["loc"] == ["body", "robot"]
        assert metric(c, "promptservo_gateway_request_body_too_large_total") == 2


def test_rate_limit_per_key_with_retry_after() -> None:
    with make_client(rate_limit=RateLimit(0.1, 2.0)) as c:
        assert [c.get("/v1/tasks", headers=auth()).status_code for _ in range(2)] == [200, 200]
        r = c.get("/v1/tasks", headers=auth())
        assert r.status_code == 429
        assert 1 <= int(r.headers["retry-after"]) <= 10
        assert "rate limit of 0.1 requests/s" in r.json()["detail"]
        assert c.get("/v1/tasks", headers=auth(OTHER)).status_code == 200  # its own bucket
        assert c.get("/healthz").status_code == 200  # not limited
        assert metric(c, "promptservo_gateway_rate_limited_requests_total") == 1


def test_rate_limit_per_client_when_auth_is_off() -> None:
    security = SecuritySettings.disabled(rate_limit=RateLimit(0.1, 1.0))
    with make_client(security=security) as c:
        assert c.get("/v1/tasks").status_code == 200
        assert c.get("/v1/tasks").status_code == 429


def test_refusals_are_counted_and_requests_labelled_by_route(client: TestClient) -> None:
    client.get("/v1/tasks")
    client.get("/v1/tasks", headers=auth("k-" + "z" * 30))
    client.get("/v1/tasks/abc", headers=auth())
    client.get("/no/such/path")
    assert metric(client, 'promptservo_gateway_auth_failures_total{reason="missing"}') == 1
    assert metric(client, 'promptservo_gateway_auth_failures_total{reason="invalid"}') == 1
    text = client.get("/metrics").text
    assert (
        'promptservo_gateway_http_requests_total{method="GET",route="/v1/tasks",status="401"} 2.0'
        in text
    )
    assert 'route="/v1/tasks/{task_id}",status="404"' in text  # the template, not the id
    assert 'route="unmatched",status="404"' in text and "/no/such/path" not in text
    assert 'promptservo_service_info{instance="gateway",service="gateway"' in text


def test_cors_is_off_by_default(client: TestClient) -> None:
    origin = {"Origin": "http://evil.example"}
    r = client.get("/v1/tasks", headers={**origin, **auth()})
    assert r.status_code == 200 and "access-control-allow-origin" not in r.headers
    pre = {**origin, "Access-Control-Request-Method": "POST"}
    r = client.options("/v1/tasks", headers=pre)
    assert "access-control-allow-origin" not in r.headers


def test_cors_for_the_listed_origins() -> None:
    ok = "http://localhost:3000"
    with make_client(rate_limit=None, cors_origins=(ok,)) as c:
        pre = {"Access-Control-Request-Method": "POST"}
        pre["Access-Control-Request-Headers"] = "authorization"
        r = c.options("/v1/tasks", headers={"Origin": ok, **pre})
        assert r.status_code == 200 and r.headers["access-control-allow-origin"] == ok
        assert "authorization" in r.headers["access-control-allow-headers"].lower()
        r = c.options("/v1/tasks", headers={"Origin": "http://evil.example", **pre})
        assert r.status_code == 400 and "access-control-allow-origin" not in r.headers
        r = c.get("/v1/tasks", headers={"Origin": ok, **auth()})
        assert r.status_code == 200 and r.headers["access-control-allow-origin"] == ok
        r = c.get("/v1/tasks", headers={"Origin": ok})  # the page can read why it failed
        assert r.status_code == 401 and r.headers["access-control-allow-origin"] == ok


def test_openapi_describes_the_bearer_key(client: TestClient) -> None:
    spec = client.get("/openapi.json").json()
    assert spec["components"]["securitySchemes"]["apiKey"]["scheme"] == "bearer"
    op = spec["paths"]["/v1/tasks"]["post"]
    assert op["security"] == [{"apiKey": []}] and {"401", "429"} <= set(op["responses"])
    assert "security" not in spec["paths"]["/healthz"]["get"]


def test_keys_never_reach_the_logs(client: TestClient, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.DEBUG)
    wrong = "k-" + "w" * 30
    client.get("/v1/tasks", headers=auth(wrong))
    client.get(f"/v1/tasks?token={KEY}")
    client.get(f"/v1/tasks?token={wrong}")
    # (the test's HTTP client logs the URLs it requests; the server side is what counts)
    text = "\n".join(r.getMessage() for r in caplog.records if not r.name.startswith("httpx"))
    assert "401" in text  # refusals are logged...
    assert KEY not in text and wrong not in text  # ...without the key


def test_websockets_under_v1_need_a_key_too() -> None:
    async def echo(ws: WebSocket) -> None:
        await ws.accept()
        await ws.send_text("hello")
        await ws.close()

    inner = Starlette(routes=[WebSocketRoute("/v1/ws", echo)])
    app = SecurityMiddleware(inner, SecuritySettings(api_keys=[KEY]))  # type: ignore[arg-type]
    with TestClient(app) as c:  # type: ignore[arg-type]
        with c.websocket_connect(f"/v1/ws?token={KEY}") as ws:
            assert ws.receive_text() == "hello"
        with pytest.raises(WebSocketDisconnect) as err, c.websocket_connect("/v1/ws"):
            pass
        assert err.value.code == 1008


# ------------------------------------------------------------------------------------ command


def _gateway_args(*argv: str) -> argparse.Namespace:
    from services.gateway import cli

    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    return parser.parse_args(list(argv))


def test_cli_flags_build_the_settings(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from services.cli import CliError
    from services.gateway import cli

    for name in (ENV_API_KEYS, ENV_API_KEYS_FILE, ENV_AUTH):
        monkeypatch.delenv(name, raising=False)
    with pytest.raises(CliError, match="no API keys"):
        cli._security(_gateway_args())
    f = tmp_path / "keys"
    f.write_text(KEY + "\n")
    s = cli._security(
        _gateway_args(
            "--api-keys-file", str(f), "--rate-limit", "5/s", "--rate-burst", "9",
            "--max-body-bytes", "4096", "--cors-origin", "http://a.test", "--cors-origin",
            "http://b.test:8080",
        )
    )  # fmt: skip
    assert isinstance(s, SecuritySettings) and s.check(KEY)
    assert s.rate_limit == RateLimit(5.0, 9.0) and s.max_body_bytes == 4096
    assert s.cors_origins == ("http://a.test", "http://b.test:8080")
    s = cli._security(_gateway_args("--no-auth", "--rate-limit", "0"))
    assert isinstance(s, SecuritySettings) and not s.auth and s.rate_limit is None
    with pytest.raises(CliError, match="N/s"):
        cli._security(_gateway_args("--no-auth", "--rate-limit", "lots"))
    monkeypatch.setenv("PROMPTSERVO_DB", str(tmp_path / "x.sqlite3"))
    assert cli._db_path(_gateway_args()) == str(tmp_path / "x.sqlite3")
    assert cli._db_path(_gateway_args("--db", ":memory:")) == ":memory:"
    monkeypatch.delenv("PROMPTSERVO_DB")
    assert cli._db_path(_gateway_args()) == "runs/gateway.sqlite3"


def test_the_command_refuses_to_start_without_keys(tmp_path: Path) -> None:
    env = {k: v for k, v in __import__("os").environ.items() if not k.startswith("PROMPTSERVO_")}
    out = subprocess.run(
        [sys.executable, "-m", "services.gateway", "--db", str(tmp_path / "gw.sqlite3")],
        capture_output=True, text=True, env=env, timeout=60,
    )  # fmt: skip
    assert out.returncode == 2, out
    assert "no API keys, so it will not start" in out.stderr and "--no-auth" in out.stderr
    assert "Traceback" not in out.stderr
    assert not (tmp_path / "gw.sqlite3").exists()  # refused before touching anything


def test_up_hands_the_gateway_a_fresh_key_unless_told_otherwise(tmp_path: Path) -> None:
    from services.cli import build_parser
    from services.launcher.demo import read_key
    from services.launcher.up import API_KEY_FILE, build_specs, gateway_key_file, write_new_key

    def gateway_argv(*extra: str) -> list[str]:
        args = build_parser().parse_args(["up", "--out", str(tmp_path), *extra])
        (spec,) = [s for s in build_specs(args, live=lambda s, i: True, python="py")
                   if s.name == "gateway"]  # fmt: skip
        return spec.argv

    argv = gateway_argv()
    assert argv[argv.index("--api-keys-file") + 1] == str(tmp_path / API_KEY_FILE)
    assert "--no-auth" not in argv
    assert argv[argv.index("--db") + 1] == str(tmp_path / "gateway.sqlite3")  # under --out
    assert "--no-auth" in gateway_argv("--no-auth")
    argv = gateway_argv("--api-keys-file", "/etc/keys", "--gateway-db", "/tmp/x.sqlite3")
    assert argv[argv.index("--api-keys-file") + 1] == "/etc/keys"
    assert argv[argv.index("--db") + 1] == "/tmp/x.sqlite3"

    args = build_parser().parse_args(["up", "--out", str(tmp_path / "run")])
    path = gateway_key_file(args)
    first = write_new_key(path)
    assert path.stat().st_mode & 0o777 == 0o600
    assert load_key_file(path) == [first] == [read_key(path)]  # the gateway reads what up wrote
    assert write_new_key(path) != first  # a fresh key for every run
    assert SecuritySettings.from_sources(keys_file=path, env={}).check(read_key(path) or "")
