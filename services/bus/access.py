"""Who may do what on the bus: one grant table per identity, turned into Zenoh access control.

The table is the single source of the bus's access rules: ``promptservo up`` builds its
router's ``access_control`` section from it (identities by user name, with per-service
passwords), and ``deploy/zenoh/router-{mtls,usrpwd}.json5`` carry the same rules (a test keeps
them equal). Pure: dicts in, dicts out; no Zenoh, no files.

Zenoh's model, as checked against eclipse-zenoh 1.10.2 (``tests/test_bus_access.py`` runs a
router with these rules): default deny; a message passes the router only if a rule allows it
on the face it came in on (``ingress``, the sender's identity) and on the face it leaves by
(``egress``, the receiver's); a rule matches when its key expression *contains* the message's
(a subscription to ``promptservo/robots/arm-1/camera`` is covered by
``promptservo/robots/*/camera``). A reply is checked against the *query's* key expression, so
a querier asks one service's keys at a time (``promptservo/info/sim/*``, not
``promptservo/info/**``): a wide query would need every queryable allowed to reply on the wide
key, which would let one service answer in another's name. So each grant below becomes
ingress rules for what the identity sends (puts, declarations, queries, replies, liveliness
tokens) and egress rules for
what it may receive. An identity may publish only its own topics, declare a liveliness token
only under its own service name, and serve only its own queryables:

* the gateway alone sends tasks; the servo alone sends joint commands and task status;
* the sim alone sends camera frames and joint states and answers the oracle;
* a segmenter alone sends masks and answers segment queries, a composer alone constraints;
* nobody can forge another service's liveliness token or info;
* ``launcher`` (``up`` itself) and ``monitor`` (tools) only watch.

A client whose credentials the router does not know is refused at the handshake, before any
of this applies.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any, Final

from services.bus import keys

__all__ = [
    "DEPLOY_IDENTITIES",
    "GRANTS",
    "IDENTITIES",
    "Grant",
    "access_control",
    "deploy_access_control",
    "client_auth_config",
    "router_auth_config",
]

_R: Final = keys.ROBOTS


def _topics(*names: str) -> tuple[str, ...]:
    for name in names:
        if name not in keys.TOPICS:
            raise ValueError(f"unknown robot topic {name!r}")
    return tuple(f"{_R}/*/{n}" for n in names)


@dataclass(frozen=True)
class Grant:
    """What one identity may do; each field is a tuple of key expressions."""

    publish: tuple[str, ...] = ()
    """Put (and delete) on these keys."""
    subscribe: tuple[str, ...] = ()
    """Subscribe to these keys and receive their puts."""
    serve: tuple[str, ...] = ()
    """Declare queryables here, receive their queries and reply."""
    query: tuple[str, ...] = ()
    """Query these keys and receive the replies."""
    alive_as: str | None = None
    """The service name whose liveliness token (``promptservo/alive/<name>/*``) it may hold."""
    watch: tuple[str, ...] = ()
    """Liveliness keys it may subscribe to and query."""


_ALL_ALIVE: Final = (f"{keys.ALIVE}/**",)
_INFO_OF: Final = tuple(f"{keys.INFO}/{n}/*" for n in ("servo", "sim", "segmenter", "composer"))
"""Read-only metadata of each service, asked one service at a time (see the module note)."""

GRANTS: Final[Mapping[str, Grant]] = {
    "gateway": Grant(
        publish=_topics("task"),
        subscribe=_topics("status", "joints", "camera", "mask", "constraints"),
        query=(f"{keys.SEGMENT}/*", *_INFO_OF),
        alive_as="gateway",
        watch=_ALL_ALIVE,
    ),
    "servo": Grant(
        publish=_topics("command", "status"),
        subscribe=_topics("task", "joints", "constraints"),
        serve=(f"{keys.INFO}/servo/*",),
        query=(f"{keys.INFO}/sim/*",),
        alive_as="servo",
        watch=_ALL_ALIVE,
    ),
    "sim": Grant(
        publish=_topics("camera", "joints"),
        subscribe=_topics("command", "task", "status", "mask"),
        serve=(f"{keys.ORACLE}/*", f"{keys.INFO}/sim/*"),
        alive_as="sim",
    ),
    "segmenter": Grant(
        publish=_topics("mask"),
        subscribe=_topics("camera", "task", "status"),
        serve=(f"{keys.SEGMENT}/*", f"{keys.INFO}/segmenter/*"),
        query=(f"{keys.ORACLE}/*", f"{keys.INFO}/segmenter/*"),
        alive_as="segmenter",
        watch=(f"{keys.ALIVE}/segmenter/*",),
    ),
    "composer": Grant(
        publish=_topics("constraints"),
        subscribe=_topics("task", "mask"),
        serve=(f"{keys.INFO}/composer/*",),
        alive_as="composer",
    ),
    "launcher": Grant(watch=_ALL_ALIVE),
    "monitor": Grant(
        subscribe=(f"{_R}/**",),
        query=_INFO_OF,
        watch=_ALL_ALIVE,
    ),
}
"""Every identity of the bus and its grant."""

IDENTITIES: Final = tuple(GRANTS)
DEPLOY_IDENTITIES: Final = tuple(n for n in GRANTS if n != "launcher")
"""The identities of ``deploy/zenoh`` (``launcher`` is ``up``'s own and exists only there)."""


def _rule(rid: str, flow: str, messages: Iterable[str], exprs: Iterable[str]) -> dict[str, Any]:
    return {
        "id": rid,
        "permission": "allow",
        "flows": [flow],
        "messages": list(messages),
        "key_exprs": list(exprs),
    }


def _rules_of(name: str, g: Grant) -> list[dict[str, Any]]:
    rules: list[dict[str, Any]] = []

    def add(suffix: str, flow: str, messages: tuple[str, ...], exprs: tuple[str, ...]) -> None:
        if exprs:
            rules.append(_rule(f"{name}-{suffix}", flow, messages, exprs))

    add("publish", "ingress", ("put", "delete"), g.publish)
    add("subscribe", "ingress", ("declare_subscriber",), g.subscribe)
    add("receive", "egress", ("put", "delete"), g.subscribe)
    add("serve", "ingress", ("declare_queryable", "reply"), g.serve)
    add("answer", "egress", ("query",), g.serve)
    add("query", "ingress", ("query",), g.query)
    add("replies", "egress", ("reply",), g.query)
    if g.alive_as is not None:
        token = (f"{keys.ALIVE}/{keys.validate_id(g.alive_as, 'service name')}/*",)
        add("alive", "ingress", ("liveliness_token",), token)
    add("watch", "ingress", ("declare_liveliness_subscriber", "liveliness_query"), g.watch)
    add("see", "egress", ("liveliness_token", "reply"), g.watch)
    return rules


_SHARED_RULE: Final = _rule(
    "declarations-out",
    "egress",
    ("declare_subscriber", "declare_queryable", "declare_liveliness_subscriber"),
    (f"{keys.PREFIX}/**",),
)
"""Routing declarations may reach every known identity (so publishers learn where their
subscribers are); who may *make* a declaration is the per-identity ingress rules above."""


def access_control(
    subject_field: str = "usernames", grants: Mapping[str, Grant] | None = None
) -> dict[str, Any]:
    """The router's ``access_control`` section; subjects are matched on ``subject_field``
    (``usernames`` for user/password, ``cert_common_names`` for mutual TLS)."""
    if subject_field not in ("usernames", "cert_common_names"):
        raise ValueError(f"subject_field must be usernames or cert_common_names: {subject_field}")
    grants = GRANTS if grants is None else grants
    rules: list[dict[str, Any]] = [_SHARED_RULE]
    subjects: list[dict[str, Any]] = [
        {"id": "known", subject_field: list(grants)},
    ]
    policies: list[dict[str, Any]] = [
        {"id": "known-declarations", "rules": [_SHARED_RULE["id"]], "subjects": ["known"]}
    ]
    for name, grant in grants.items():
        own = _rules_of(name, grant)
        rules += own
        subjects.append({"id": name, subject_field: [name]})
        if own:
            policies.append({"id": name, "rules": [r["id"] for r in own], "subjects": [name]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def router_auth_config(listen: Iterable[str], dictionary_file: str) -> dict[str, Any]:
    """A router config: user/password on every link, the access control of :data:`GRANTS`,
    multicast scouting off (loopback and explicit endpoints only)."""
    return {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"auth": {"usrpwd": {"dictionary_file": dictionary_file}}},
        "access_control": access_control("usernames"),
    }


def client_auth_config(connect: Iterable[str], user: str, password: str) -> dict[str, Any]:
    """A client config that logs in to the router as ``user``."""
    if user not in GRANTS:
        raise ValueError(f"unknown bus identity {user!r}; known: {', '.join(GRANTS)}")
    if not password or ":" in password or "\n" in password:
        raise ValueError("a bus password must be non-empty, without ':' or newlines")
    return {
        "mode": "client",
        "connect": {"endpoints": list(connect)},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"auth": {"usrpwd": {"user": user, "password": password}}},
    }


def deploy_access_control(subject_field: str) -> dict[str, Any]:
    """The ``access_control`` of ``deploy/zenoh/router-*.json5`` (every identity but
    ``launcher``); ``python -m services.bus.access mtls|usrpwd`` prints it."""
    return access_control(subject_field, {n: GRANTS[n] for n in DEPLOY_IDENTITIES})


if __name__ == "__main__":
    import json
    import sys

    field = {"mtls": "cert_common_names", "usrpwd": "usernames"}[sys.argv[1]]
    print(json.dumps(deploy_access_control(field), indent=2))
