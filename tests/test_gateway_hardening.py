"""Issue 14's REST findings, each a regression test: D6, D11-D15, and /docs without a CDN."""

from __future__ import annotations

import re
from collections.abc import Iterator
from html.parser import HTMLParser
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from services.bus.messages import JointState
from services.gateway.app import create_app
from services.gateway.bus import InMemoryBus
from services.gateway.security import SecuritySettings, parse_rate_limit
from services.gateway.settings import PROMPT_SPACE, prompt_problem

KEY = "hardening-test-key-0123456789"


@pytest.fixture
def bus() -> InMemoryBus:
    bus = InMemoryBus()
    for service in ("segmenter", "composer", "servo"):
        bus.set_instances(service, f"{service}-1")
    bus.see_joints(JointState(robot="robot-0", frame_id=1, q=np.zeros(3)))
    return bus


@pytest.fixture
def client(bus: InMemoryBus) -> Iterator[TestClient]:
    app = create_app(bus, security=SecuritySettings(api_keys=(KEY,), rate_limit=None))
    with TestClient(app, headers={"Authorization": f"Bearer {KEY}"}) as c:
        yield c


def raw_post(client: TestClient, body: str) -> Any:
    return client.post("/v1/tasks", content=body, headers={"content-type": "application/json"})


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity"])
@pytest.mark.parametrize("field", ["prompt", "robot", "grasp", "constraints"])
def test_non_finite_json_literals_are_a_422(client: TestClient, field: str, literal: str) -> None:
    body = {"prompt": '"the apple"', "robot": '"robot-0"', field: literal}
    text = "{" + ", ".join(f'"{k}": {v}' for k, v in body.items()) + "}"
    r = raw_post(client, text)
    assert r.status_code == 422, r.text
    (err,) = r.json()["detail"]
    assert err["loc"][:2] == ["body", field] and err["input"] == literal


def test_a_string_422_detail_becomes_fastapis_list(client: TestClient) -> None:
    r = client.get("/v1/robots/bad*id/stream")
    assert r.status_code == 422, r.text
    (err,) = r.json()["detail"]
    assert err["loc"] == ["path"] and "robot id" in err["msg"]


def test_post_tasks_documents_400_and_413(client: TestClient) -> None:
    spec = client.get("/openapi.json").json()
    for path in ("/v1/tasks", "/v1/segment"):
        assert {"400", "413"} <= set(spec["paths"][path]["post"]["responses"]), path
    r = client.post(
        "/v1/tasks", content=b"{}", headers={"content-type": "application/json",
                                             "content-length": "zz"}
    )  # fmt: skip
    assert r.status_code == 400


@pytest.mark.parametrize(
    ("path", "allow"),
    [
        ("/v1/tasks", {"GET", "POST", "OPTIONS"}),
        ("/v1/tasks/abc", {"GET", "DELETE", "OPTIONS"}),
        ("/v1/segment", {"POST", "OPTIONS"}),
        ("/healthz", {"GET", "OPTIONS"}),
        ("/docs-assets/swagger-ui.css", {"GET", "HEAD", "OPTIONS"}),
    ],
)
def test_options_and_405_list_every_allowed_method(
    client: TestClient, path: str, allow: set[str]
) -> None:
    r = client.options(path)
    assert r.status_code == 204 and set(r.headers["allow"].split(", ")) == allow
    r = client.put(path, json={})
    assert r.status_code == 405 and set(r.headers["allow"].split(", ")) == allow


def test_examples_use_the_robot_names_up_uses(client: TestClient) -> None:
    from services.sim.service import robot_ids

    text = client.get("/openapi.json").text
    assert "arm-0" not in text and robot_ids(1)[0] in text


@pytest.mark.parametrize("timeout", ["5e-324", "0", "0.01", "-1", "61"])
def test_segment_timeout_has_a_sane_range(client: TestClient, timeout: str) -> None:
    r = client.post(f"/v1/segment?prompt=x&timeout_s={timeout}", content=b"\x89PNG",
                    headers={"content-type": "image/png"})  # fmt: skip
    assert r.status_code == 422, r.text
    assert r.json()["detail"][0]["loc"] == ["query", "timeout_s"]


@pytest.mark.parametrize("grasp", ["yes", "true", 1, 0, None])
def test_grasp_is_a_strict_bool(client: TestClient, grasp: object) -> None:
    r = client.post("/v1/tasks", json={"prompt": "the apple", "grasp": grasp})
    assert r.status_code == 422, r.text
    assert r.json()["detail"][0]["loc"] == ["body", "grasp"]


@pytest.mark.parametrize("prompt", ["the\x00apple", "the apple\x1b[2J", "a\nb", "a\x7f", "x\x85y"])
def test_prompts_with_control_characters_are_refused(client: TestClient, prompt: str) -> None:
    r = client.post("/v1/tasks", json={"prompt": prompt, "robot": "robot-0"})
    assert r.status_code == 422, r.text
    (err,) = r.json()["detail"]
    assert err["loc"] == ["body", "prompt"] and "control character" in err["msg"]
    r = client.post("/v1/segment", params={"prompt": prompt}, content=b"x",
                    headers={"content-type": "image/png"})  # fmt: skip
    assert r.status_code == 422 and "control character" in r.text


def test_the_openapi_pattern_matches_the_prompt_rule(client: TestClient) -> None:
    spec = client.get("/openapi.json").json()
    pattern = spec["components"]["schemas"]["TaskCreate"]["properties"]["prompt"]["pattern"]
    ecma = pattern.replace("$", r"\Z")  # JSON Schema's "$" ends the input; Python's may not
    ecma = ecma.replace(r"\s", PROMPT_SPACE.replace("\v", "\\v"))  # ECMA-262's \s, not Python's
    cases = ["the apple", " é ", "a", "", "   ", "a\x00", "b\n", "\x9f", "a\x1c", "\x85a"]
    cases += ["\ufeff", "\ufeffa", "\u3000a\u00a0", "\u2028", "a\u200b"]
    for prompt in cases:
        schema_ok = re.search(ecma, prompt) is not None
        assert schema_ok == (prompt_problem(prompt) is None), repr(prompt)


def test_unkeyed_attempts_are_rate_limited(bus: InMemoryBus) -> None:
    security = SecuritySettings(api_keys=(KEY,), rate_limit=parse_rate_limit("1/h"))
    with TestClient(create_app(bus, security=security)) as c:
        codes = [c.get("/v1/robots", headers={"Authorization": "Bearer wrong"}).status_code
                 for _ in range(3)]  # fmt: skip
        assert codes == [401, 429, 429]  # one try, then the bucket of this client is empty
        assert c.get("/v1/robots").status_code == 429  # no key at all: the same client
        assert "retry-after" in c.get("/v1/tasks").headers


class _Refs(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.urls: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        self.urls += [v for k, v in attrs if k in ("src", "href") and v]


@pytest.mark.parametrize("page", ["/docs", "/redoc"])
def test_docs_load_only_local_assets(client: TestClient, page: str) -> None:
    r = client.get(page)
    assert r.status_code == 200
    refs = _Refs()
    refs.feed(r.text)
    urls = refs.urls + re.findall(r"url: ?'([^']+)'", r.text)
    assert urls and not re.search(r"https?://", r.text.replace("http://www.w3.org", ""))
    for url in urls:
        assert url.startswith("/"), url
        assert client.get(url).status_code == 200, url
    assert "/openapi.json" in r.text
