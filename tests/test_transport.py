"""The transport contract, run over both transports: real Zenoh sessions on loopback and
the in-memory network. Publications reach every matching subscriber (the sender's own
too, unless published for the others only), a query hears every queryable exactly once,
and liveliness reports a peer's arrival and departure."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass

import pytest

from chain.memory import MemoryNetwork
from chain.transport import Transport
from chain.wire import key_intersects
from chain.zenoh_transport import ZenohTransport
from flotilla.aio import query
from flotilla.cluster import free_port
from tests.aio import eventually


class LoopScheduler:
    """The in-memory network's deliveries, on the running asyncio loop."""

    def call_later(self, delay_ms: int, fn: Callable[[], None], *, owner: str | None) -> None:
        asyncio.get_running_loop().call_later(delay_ms / 1000, fn)


@dataclass
class Pair:
    a: Transport
    b: Transport
    close_b: Callable[[], object]


@pytest.fixture(params=["zenoh", "memory"])
async def pair(request: pytest.FixtureRequest) -> AsyncIterator[Pair]:
    if request.param == "memory":
        net = MemoryNetwork(LoopScheduler())
        a, b = net.attach("a"), net.attach("b")
        yield Pair(a, b, b.close)
        a.close()
        b.close()
        return
    port = free_port()
    za = ZenohTransport([f"tcp/127.0.0.1:{port}"], [])
    zb = ZenohTransport([f"tcp/127.0.0.1:{free_port()}"], [f"tcp/127.0.0.1:{port}"])
    await za.open()
    await zb.open()
    closed = []

    async def close_b() -> None:
        if not closed:
            closed.append(True)
            await zb.close()

    try:
        yield Pair(za, zb, close_b)
    finally:
        await close_b()
        await za.close()


async def settle(result: object) -> None:
    if asyncio.iscoroutine(result):
        await result


async def test_publications_reach_matching_subscribers_and_the_sender(pair: Pair) -> None:
    got_a: list[tuple[str, bytes]] = []
    got_b: list[tuple[str, bytes]] = []
    pair.a.subscribe("t/*/tx", lambda k, d: got_a.append((k, d)))
    pair.b.subscribe("t/*/tx", lambda k, d: got_b.append((k, d)))

    async def delivered() -> bool:
        pair.a.publish("t/probe/tx", b"probe")  # until the link is up
        return bool(got_b)

    await eventually(delivered, timeout=10, interval=0.1)
    pair.a.publish("t/c1/tx", b"one")
    pair.a.publish("t/c1/block", b"not for tx subscribers")
    pair.a.publish("t/c1/tx", b"two")

    def real(got: list[tuple[str, bytes]]) -> list[tuple[str, bytes]]:
        return [item for item in got if item[1] != b"probe"]

    await eventually(lambda: _true(len(real(got_b)) == 2 and len(real(got_a)) == 2), timeout=5)
    assert real(got_b) == [("t/c1/tx", b"one"), ("t/c1/tx", b"two")]
    assert real(got_a) == real(got_b)


async def test_a_publication_for_the_others_only_skips_the_sender(pair: Pair) -> None:
    got_a: list[bytes] = []
    got_b: list[bytes] = []
    pair.a.subscribe("o/*", lambda k, d: got_a.append(d))
    pair.b.subscribe("o/*", lambda k, d: got_b.append(d))

    async def delivered() -> bool:
        pair.a.publish("o/probe", b"probe")  # until the link is up
        return bool(got_b)

    await eventually(delivered, timeout=10, interval=0.1)
    pair.a.publish("o/x", b"others", others_only=True)
    pair.a.publish("o/x", b"fence")  # after it on every path, the sender's own included
    await eventually(lambda: _true(b"fence" in got_a and b"fence" in got_b), timeout=5)
    assert b"others" in got_b
    assert b"others" not in got_a


async def test_an_undeclared_subscriber_hears_nothing_more(pair: Pair) -> None:
    kept: list[bytes] = []
    dropped: list[bytes] = []
    pair.b.subscribe("u/*", lambda k, d: kept.append(d))
    subscription = pair.b.subscribe("u/*", lambda k, d: dropped.append(d))

    async def delivered() -> bool:
        pair.a.publish("u/probe", b"probe")  # until the link is up
        return bool(kept) and bool(dropped)

    await eventually(delivered, timeout=10, interval=0.1)
    subscription.undeclare()
    subscription.undeclare()  # twice is harmless
    pair.a.publish("u/fence", b"fence")  # after every probe on its way
    await eventually(lambda: _true(b"fence" in kept), timeout=5)
    heard = len(dropped)
    pair.a.publish("u/after", b"after")
    await eventually(lambda: _true(b"after" in kept), timeout=5)
    await asyncio.sleep(0.1)
    assert len(dropped) == heard and b"after" not in dropped


async def test_a_query_hears_every_queryable_once(pair: Pair) -> None:
    pair.a.serve(
        "q/blocks/a", lambda key, params: [("q/blocks/a", params.get("from", "").encode())]
    )
    pair.b.serve(
        "q/blocks/b", lambda key, params: [("q/blocks/b", b"b" + params.get("from", "").encode())]
    )

    async def both() -> bool:
        replies = await query(pair.a, "q/blocks/*?from=7;limit=2", timeout_ms=1000)
        return sorted(replies) == [("q/blocks/a", b"7"), ("q/blocks/b", b"b7")]

    await eventually(both, timeout=10, interval=0.1)
    assert await query(pair.a, "nobody/*", timeout_ms=1000) == []


async def test_liveliness_reports_arrival_and_departure(pair: Pair) -> None:
    seen: dict[str, bool] = {}
    pair.a.watch_liveliness("alive/*", lambda key, alive: seen.__setitem__(key, alive))
    pair.b.declare_token("alive/b")
    await eventually(lambda: _true(seen.get("alive/b") is True), timeout=10)
    await settle(pair.close_b())
    await eventually(lambda: _true(seen.get("alive/b") is False), timeout=10)


async def _true(value: object) -> bool:
    return bool(value)


@pytest.mark.parametrize(
    ("a", "b", "meet"),
    [
        ("flotilla/v1/chain/*/tx", "flotilla/v1/chain/c1/tx", True),
        ("flotilla/v1/chain/*/tx", "flotilla/v1/chain/c1/block", False),
        ("flotilla/v1/chain/c1/blocks/*", "flotilla/v1/chain/*/blocks/org", True),
        ("a/**", "a/b/c", True),
        ("a/**", "a", True),
        ("a/*", "a", False),
        ("a/**/c", "a/b/x/c", True),
        ("a/**/c", "a/b/x/d", False),
    ],
)
def test_key_expressions_intersect_as_zenohs_do(a: str, b: str, meet: bool) -> None:
    assert key_intersects(a, b) is meet
    assert key_intersects(b, a) is meet
