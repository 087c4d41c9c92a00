"""The thin shell every service shares: publishing, channel subscribers, liveliness, work
sharing by rendezvous hashing, request/reply, clean shutdown, and an in-process router.

Zenoh runs subscriber callbacks on its own receive threads, so nothing here does real work in
a callback: subscribers read from a channel (``RingChannel(1)``: newest frame wins, for camera
streams; ``FifoChannel(n)``: every message in order, for tasks and commands) and the heavy
consumer reads it in its own thread (:meth:`ChannelSubscriber.run_in_thread`).

The code is split by concern: :mod:`.pubsub` (publishers, channel subscribers),
:mod:`.liveliness`, :mod:`.rendezvous`, :mod:`.rpc` (responders, requests, service info) and
:mod:`.lifecycle` (closing at exit, signals, the router). Everything is re-exported here, so
``services.bus.runtime`` stays the one import a service needs.
"""

from __future__ import annotations

from services.bus.runtime.lifecycle import (
    ShutdownFlag,
    install_signal_handlers,
    open_router,
    run_router,
)
from services.bus.runtime.liveliness import (
    LivelinessWatcher,
    declare_liveliness,
    default_instance_id,
    live_instances,
)
from services.bus.runtime.pubsub import (
    TOPIC_QOS,
    ChannelSubscriber,
    FifoSubscriber,
    LatestSubscriber,
    MessagePublisher,
    Qos,
    declare_publisher,
    decode_sample,
    publish,
)
from services.bus.runtime.rendezvous import (
    rendezvous_assign,
    rendezvous_owner,
    rendezvous_score,
)
from services.bus.runtime.rpc import (
    BusRequestError,
    Responder,
    local_service_info,
    query_info,
    request,
    serve_info,
)

__all__ = [
    "TOPIC_QOS",
    "BusRequestError",
    "ChannelSubscriber",
    "FifoSubscriber",
    "LatestSubscriber",
    "LivelinessWatcher",
    "MessagePublisher",
    "Qos",
    "Responder",
    "ShutdownFlag",
    "declare_liveliness",
    "declare_publisher",
    "decode_sample",
    "default_instance_id",
    "install_signal_handlers",
    "local_service_info",
    "live_instances",
    "open_router",
    "publish",
    "query_info",
    "rendezvous_assign",
    "rendezvous_owner",
    "rendezvous_score",
    "request",
    "run_router",
    "serve_info",
]
