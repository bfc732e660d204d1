"""The real transport: Zenoh (``chain.transport.Transport`` over eclipse-zenoh).

Zenoh's Python API is synchronous and runs callbacks on its own threads, so every callback
here only hands its sample, query or replies to the asyncio loop (``call_soon_threadsafe``);
all handling happens on the loop. Opening and closing run in worker threads. Multicast
scouting is off: peers are reached through explicit endpoints. In ``peer`` mode gossip
completes the mesh (every peer listens on an address the others can reach); in ``client``
mode a daemon keeps one link, to the first router of its ``connect`` list it reaches, and
moves to another when that link is lost; a ``router`` is a peer that relays for clients.

The session is always closed (``close``), else a declared callback keeps the interpreter
from exiting.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import re
import threading
from collections.abc import Callable, Sequence
from typing import Any

import zenoh

from chain.exceptions import TransportError
from chain.transport import LivelinessHandler, QueryHandler, RepliesHandler, SampleHandler
from chain.wire import parse_parameters

log = logging.getLogger("flotilla.transport")


RETRY_S = 1.0  # a client's wait between attempts to reach a router at start-up
RETRY_SAY = 30  # and how many attempts go by between two warnings that it still waits

_ANY = ("declare_subscriber", "declare_liveliness_subscriber", "query", "liveliness_query")
_ALL = (*_ANY, "put", "delete", "reply", "declare_queryable", "liveliness_token")


def access_control(peers: list[str], routers: Sequence[str] = ()) -> dict[str, Any]:
    """Zenoh access control for a mesh of named daemons (certificate common name = daemon
    name, mutual TLS): only ``peers`` are let in, each may subscribe and ask anywhere
    under ``flotilla/``, publish on the chains' shared channels (whatever it publishes there
    is sealed and signed: ``chain.privacy``), and publish, serve, answer and declare its
    liveliness only on the keys that carry its own name. Everything else coming in is
    dropped by Zenoh before Flotilla sees it; nothing going out is filtered. The
    ``routers`` among them relay the others' messages, so anything under ``flotilla/`` may
    come in on their links: each router holds its own clients to these rules, and is
    trusted to relay (its certificate may publish, and declare liveliness, as anyone)."""
    p = "flotilla/v1"
    shared = [f"{p}/chain/*/{c}" for c in ("tx", "ready", "consensus", "block")] + [f"{p}/invite/*"]
    rules: list[dict[str, Any]] = [
        {"id": "out", "messages": list(_ALL), "flows": ["egress"], "permission": "allow",
         "key_exprs": ["**"]},
        {"id": "look", "messages": list(_ANY), "flows": ["ingress"], "permission": "allow",
         "key_exprs": [f"{p}/**"]},
        {"id": "shared", "messages": ["put"], "flows": ["ingress"], "permission": "allow",
         "key_exprs": shared},
        {"id": "relay", "messages": list(_ALL), "flows": ["ingress"], "permission": "allow",
         "key_exprs": [f"{p}/**"]},
    ]  # fmt: skip
    subjects: list[dict[str, Any]] = [{"id": "anyone"}]
    policies = [{"id": "out", "rules": ["out"], "subjects": ["anyone"]}]
    for name in sorted(set(peers)):
        own = [f"{p}/chain/*/status/{name}"]
        served = [f"{p}/peer/{name}", f"{p}/chain/*/blocks/{name}", *own,
                  f"{p}/invites/*/{name}", f"{p}/enrol/{name}/*"]  # fmt: skip
        rules += [
            {"id": f"put {name}", "messages": ["put"], "flows": ["ingress"],
             "permission": "allow", "key_exprs": own},
            {"id": f"serve {name}", "messages": ["declare_queryable", "reply"],
             "flows": ["ingress"], "permission": "allow", "key_exprs": served},
            {"id": f"alive {name}", "messages": ["liveliness_token"], "flows": ["ingress"],
             "permission": "allow", "key_exprs": [f"{p}/alive/{name}"]},
        ]  # fmt: skip
        subjects.append({"id": f"peer {name}", "cert_common_names": [name]})
        allowed = ["look", "shared", f"put {name}", f"serve {name}", f"alive {name}"]
        policies.append(
            {"id": f"peer {name}", "rules": ["relay"] if name in routers else allowed,
             "subjects": [f"peer {name}"]}
        )  # fmt: skip
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def make_config(
    listen: list[str],
    connect: list[str],
    *,
    mode: str = "peer",
    routers: list[str] | None = None,
    multicast: bool = False,
    tls: dict[str, Any] | None = None,
    tls_only: bool = False,
    peers: list[str] | None = None,
    lease_ms: int = 1000,
) -> Any:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(multicast))
    conf.insert_json5("scouting/delay", json.dumps(0))
    # Detect a frozen peer within about 3/4 of the lease (Zenoh's default is ten seconds).
    conf.insert_json5("transport/link/tx/lease", json.dumps(lease_ms))
    # No shared-memory transport: it maps a 16 MiB pool into every daemon (and each other
    # daemon's pool it reads from) once a message passes 3 KiB, some 17 MB of RSS each,
    # and it only ever helps daemons on one host.
    conf.insert_json5("transport/shared_memory/enabled", json.dumps(False))
    # Try a lost connect endpoint again at least every second (the default backs off to
    # four): a restarted organisation hears from its robots within a second or two.
    retry = {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}
    conf.insert_json5("connect/retry", json.dumps(retry))
    for key, value in (tls or {}).items():
        conf.insert_json5(f"transport/link/tls/{key}", json.dumps(value))
    if tls_only:  # Zenoh then opens, accepts and dials no link but TLS
        conf.insert_json5("transport/link/protocols", json.dumps(["tls"]))
    if peers:
        conf.insert_json5("access_control", json.dumps(access_control(peers, routers or [])))
    return conf


class _Declared:
    """A subscriber that can be undeclared before the session closes."""

    def __init__(self, declared: list[Any], item: Any) -> None:
        self._declared, self._item = declared, item

    def undeclare(self) -> None:
        if self._item in self._declared:
            self._declared.remove(self._item)
            self._item.undeclare()


class ZenohTransport:
    def __init__(
        self,
        listen: list[str],
        connect: list[str],
        *,
        mode: str = "peer",
        routers: list[str] | None = None,
        multicast: bool = False,
        tls: dict[str, Any] | None = None,
        tls_only: bool = False,
        peers: list[str] | None = None,
        lease_ms: int = 1000,
    ) -> None:
        self._config = make_config(
            listen, connect, mode=mode, routers=routers, multicast=multicast, tls=tls,
            tls_only=tls_only, peers=peers, lease_ms=lease_ms,
        )  # fmt: skip
        self._mode, self._connect = mode, connect
        self._session: Any = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._declared: list[Any] = []
        # Payload bytes and messages this daemon sent and received (samples, replies):
        # ``GET /health`` shows them beside the node's metrics.
        self.stats: dict[str, int] = dict.fromkeys(
            ("bytes-sent", "messages-sent", "bytes-received", "messages-received"), 0
        )
        self._stats_lock = threading.Lock()

    def _count(self, way: str, size: int) -> None:
        with self._stats_lock:
            self.stats[f"bytes-{way}"] += size
            self.stats[f"messages-{way}"] += 1

    async def open(self, stopping: Callable[[], bool] | None = None) -> bool:
        """Open the session. A client cannot open one before it reaches a router: it tries
        again every second, saying so (with Zenoh's reason: a refused TLS handshake looks
        the same to it) at the first attempt and every ``RETRY_SAY`` after, until one
        answers (True) or ``stopping()`` says the daemon is being stopped (False)."""
        self._loop = asyncio.get_running_loop()
        attempts = 0
        while True:
            try:
                self._session = await asyncio.to_thread(zenoh.open, self._config)
            except zenoh.ZError as exc:
                # Zenoh's words (eclipse-zenoh 1.10) for "no connect endpoint answered".
                if self._mode != "client" or "Unable to connect" not in str(exc):
                    raise TransportError(_reason(exc)) from exc
                if attempts % RETRY_SAY == 0:
                    log.warning(
                        "no router answers at %s yet (%s): trying every second",
                        ", ".join(self._connect), _without_locations(exc),
                    )  # fmt: skip
                attempts += 1
            else:
                if attempts:
                    log.info("a router answered: Zenoh session open")
                return True
            if stopping is not None and stopping():
                return False
            await asyncio.sleep(RETRY_S)

    async def close(self) -> None:
        session, self._session = self._session, None
        if session is None:
            return
        for item in self._declared:
            try:
                item.undeclare()
            except Exception as exc:  # already gone with the session: nothing to free
                log.debug("undeclare failed: %s", exc)
        self._declared.clear()
        await asyncio.to_thread(session.close)

    def _post(self, fn: Callable[..., None], *args: Any) -> None:
        loop = self._loop
        if loop is not None and not loop.is_closed():
            # The loop may close between the check and the call.
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(fn, *args)

    def publish(self, key: str, data: bytes, *, others_only: bool = False) -> None:
        if self._session is not None:
            self._count("sent", len(data))
            self._session.put(
                key,
                data,
                congestion_control=zenoh.CongestionControl.BLOCK,
                allowed_destination=zenoh.Locality.REMOTE if others_only else zenoh.Locality.ANY,
            )

    def subscribe(self, key_expr: str, handler: SampleHandler) -> _Declared:
        def on_sample(sample: Any) -> None:
            data = sample.payload.to_bytes()
            self._count("received", len(data))
            self._post(handler, str(sample.key_expr), data)

        subscriber = self._session.declare_subscriber(key_expr, on_sample)
        self._declared.append(subscriber)
        return _Declared(self._declared, subscriber)

    def serve(self, key_expr: str, handler: QueryHandler) -> None:
        def answer(query: Any) -> None:
            try:
                params = parse_parameters(str(query.parameters))
                for key, data in handler(str(query.key_expr), params):
                    self._count("sent", len(data))
                    query.reply(key, data)
            except Exception as exc:  # a bad query must not kill the queryable
                log.warning("query %s failed: %s", query.key_expr, exc)
            finally:
                query.drop()

        def on_query(query: Any) -> None:
            self._post(answer, query)

        self._declared.append(self._session.declare_queryable(key_expr, on_query))

    def query(self, selector: str, on_replies: RepliesHandler, *, timeout_ms: int) -> None:
        session = self._session
        if session is None:
            self._post(on_replies, [])
            return
        replies: list[tuple[str, bytes]] = []
        lock = threading.Lock()

        def on_reply(reply: Any) -> None:
            if reply.ok is not None:
                data = reply.ok.payload.to_bytes()
                self._count("received", len(data))
                with lock:
                    replies.append((str(reply.ok.key_expr), data))

        def on_done() -> None:
            with lock:
                got = list(replies)
            self._post(on_replies, got)

        session.get(
            selector,
            zenoh.handlers.Callback(on_reply, on_done),
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=timeout_ms / 1000,
        )

    def declare_token(self, key: str) -> None:
        self._declared.append(self._session.liveliness().declare_token(key))

    def watch_liveliness(self, key_expr: str, handler: LivelinessHandler) -> None:
        def on_sample(sample: Any) -> None:
            alive = sample.kind == zenoh.SampleKind.PUT
            self._post(handler, str(sample.key_expr), alive)

        sub = self._session.liveliness().declare_subscriber(key_expr, on_sample, history=True)
        self._declared.append(sub)


def _without_locations(exc: Exception) -> str:
    """Zenoh's error without the source locations it appends (`` at /root/.cargo/...``)."""
    return re.sub(r" at /\S+\.rs(?::\d+)+\.?", "", str(exc)).strip()


def _reason(exc: Exception) -> str:
    """Why Zenoh could not open, with a hint when an endpoint is taken."""
    text = _without_locations(exc)
    if "Address already in use" in text:
        text += ": another daemon (or an earlier run of this one) listens there; stop it or"
        text += " choose another --zenoh-listen"
    return f"Zenoh could not open: {text}"
