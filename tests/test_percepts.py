"""The percept queues behind the SSE streams: a listener that cannot keep up is told it
lagged and dropped, never waited for; the others go on."""

from __future__ import annotations

from collections import Counter
from types import SimpleNamespace
from typing import Any, cast

from alloc.allocation import compute_allocation
from chain.node import Node
from chain.replica import Replica
from flotilla.percepts import QUEUE_SIZE, Percepts, allocation_of, percepts_of
from tests.scenario import USV1, case_study


def test_a_listener_that_falls_behind_is_told_and_dropped() -> None:
    sc = case_study()
    for i in range(QUEUE_SIZE // 2 + 1):  # each block: a note and the block itself
        sc.commit([sc.tx(USV1, {"kind": "note", "data": i})])
    node = SimpleNamespace(observers=[])
    metrics: Counter[str] = Counter()
    percepts = Percepts(cast(Node, node), metrics)
    assert node.observers == [percepts.on_block]
    slow = percepts.listen("c1")
    keeping_up = percepts.listen("c1")
    elsewhere = percepts.listen("c2")
    rep = cast(Replica, SimpleNamespace(local_id="c1"))
    seen: list[dict[str, Any]] = []
    for cblock in sc.blocks:
        percepts.on_block(rep, cblock, True)
        while not keeping_up.empty():
            seen.append(keeping_up.get_nowait())
    expected = [e for cblock in sc.blocks for e in percepts_of("c1", cblock)]
    assert len(expected) > QUEUE_SIZE
    assert seen == expected  # in order, none lost
    queued = [slow.get_nowait() for _ in range(slow.qsize())]
    assert len(queued) == QUEUE_SIZE + 1
    assert queued[:-1] == expected[:QUEUE_SIZE]  # no gap before the notice
    resume = expected[QUEUE_SIZE]["height"]  # the block it missed all or part of
    assert queued[-1] == {"type": "lagged", "chain": "c1", "resume_from": resume}
    assert metrics["percepts-dropped"] == 1
    assert slow not in percepts.listeners and keeping_up in percepts.listeners
    assert elsewhere.empty()  # another chain's listener hears nothing of c1
    percepts.on_block(rep, sc.blocks[-1], False)  # a block caught up (not live): no percept
    assert keeping_up.empty()
    percepts.unlisten(keeping_up)
    assert keeping_up not in percepts.listeners


def test_the_allocation_of_a_replica_is_computed_once_for_each_state() -> None:
    sc = case_study()
    rep = Replica("c", sc.state, [sc.state.head_hash])
    first = allocation_of(rep)
    assert allocation_of(rep) is first  # the planner, the percepts and the API share it
    sc.commit([sc.tx(USV1, {"kind": "bid", "task": "t1", "value_milli": 5000, "robot": "USV1"})])
    rep.state = sc.state
    after = allocation_of(rep)
    assert after is not first and after == compute_allocation(sc.state)
    assert after.assignments == {"t1": "USV1"}
