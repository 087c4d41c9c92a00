#!/usr/bin/env python3
"""Container health check: ask a service's ``/healthz`` and exit 0 only on 200 ``{"status":"ok"}``.

Every promptservo image copies this file to ``/usr/local/bin/promptservo-healthcheck`` and
names it in its ``HEALTHCHECK`` and in ``deploy/docker-compose.yml``. Standard library only, so
the same check runs in the torch image, the slim images and on a plain host (the tests run it
against the services started as local processes).

Usage: ``promptservo-healthcheck [URL]``. Without a URL it asks ``$PROMPTSERVO_HEALTHCHECK_URL``
when that is set (the image's build argument ``HEALTHCHECK_URL``), else
``http://127.0.0.1:$PROMPTSERVO_METRICS_PORT/healthz``, the endpoint ``--metrics-port`` serves;
the gateway serves ``/healthz`` on its HTTP port, so its check names that URL. A
``tcp://HOST:PORT`` URL only checks that the port accepts a connection: the router image
(``promptservo router`` has no HTTP endpoint) is healthy once it listens.
"""

from __future__ import annotations

import json
import os
import socket
import sys
import urllib.error
import urllib.request
from collections.abc import Mapping, Sequence

METRICS_PORT_ENV = "PROMPTSERVO_METRICS_PORT"
URL_ENV = "PROMPTSERVO_HEALTHCHECK_URL"
TIMEOUT_S = 3.0


def default_url(env: Mapping[str, str]) -> str:
    """``$PROMPTSERVO_HEALTHCHECK_URL``, else the ``/healthz`` of the container's metrics port."""
    url = env.get(URL_ENV, "").strip()
    if url:
        return url
    port = env.get(METRICS_PORT_ENV, "").strip()
    if not port.isdigit() or int(port) == 0:
        raise ValueError(
            f"{METRICS_PORT_ENV}={port!r}: the metrics server is off, so there is no /healthz "
            "to ask; run the service with --metrics-port PORT (compose uses 9100) or pass the "
            "URL to check"
        )
    return f"http://127.0.0.1:{int(port)}/healthz"


def check(url: str, timeout: float = TIMEOUT_S) -> str | None:
    """``None`` when ``url`` answers 200 with ``{"status": "ok"}``, else why not.

    ``tcp://HOST:PORT``: ``None`` when the port accepts a connection.
    """
    if url.startswith("tcp://"):
        host, _, port = url[len("tcp://") :].rstrip("/").rpartition(":")
        if not host or not port.isdigit():
            return f"{url}: expected tcp://HOST:PORT"
        try:
            with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout):
                return None
        except OSError as exc:
            return f"{url} refused a connection: {exc}"
    try:
        with urllib.request.urlopen(url, timeout=timeout) as resp:
            code, body = resp.status, resp.read()
    except urllib.error.HTTPError as exc:
        return f"{url} answered HTTP {exc.code}"
    except (OSError, ValueError) as exc:
        return f"{url} did not answer: {exc}"
    try:
        payload = json.loads(body)
    except ValueError:
        return f"{url} answered {code} with a body that is not JSON: {body[:80]!r}"
    status = payload.get("status") if isinstance(payload, dict) else None
    if code != 200 or status != "ok":
        return f"{url} answered {code} with status {status!r}"
    return None


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if len(args) > 1 or (args and args[0] in ("-h", "--help")):
        print(__doc__.strip(), file=sys.stderr)
        return 0 if args and args[0] in ("-h", "--help") else 2
    try:
        url = args[0] if args else default_url(os.environ)
    except ValueError as exc:
        print(f"unhealthy: {exc}", file=sys.stderr)
        return 1
    problem = check(url)
    if problem is not None:
        print(f"unhealthy: {problem}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
