"""The transport seam: all the node needs from a network.

Publish and subscribe, queryables and queries, liveliness tokens. Every handler runs on
the node's own thread (the asyncio loop in the daemons, the simulator's scheduler in
``chain.memory``), one at a time, so the node needs no locks. A query's replies come back
in one call of ``on_replies`` (all of them, or those that arrived before the timeout). A
daemon receives its own publications (unless published ``others_only``) and answers its
own queries, as Zenoh does.

Two implementations pass the same contract test (``tests/test_transport.py``):
``chain.zenoh_transport.ZenohTransport`` and ``chain.memory.MemoryTransport``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

SampleHandler = Callable[[str, bytes], None]
QueryHandler = Callable[[str, dict[str, str]], list[tuple[str, bytes]]]
RepliesHandler = Callable[[list[tuple[str, bytes]]], None]
LivelinessHandler = Callable[[str, bool], None]


class Subscription(Protocol):
    def undeclare(self) -> None: ...


class Transport(Protocol):
    def publish(self, key: str, data: bytes, *, others_only: bool = False) -> None: ...

    def subscribe(self, key_expr: str, handler: SampleHandler) -> Subscription: ...

    def serve(self, key_expr: str, handler: QueryHandler) -> None: ...

    def query(self, selector: str, on_replies: RepliesHandler, *, timeout_ms: int) -> None: ...

    def declare_token(self, key: str) -> None: ...

    def watch_liveliness(self, key_expr: str, handler: LivelinessHandler) -> None: ...
