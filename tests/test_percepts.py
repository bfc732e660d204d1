"""The percept queues behind the SSE streams: a listener that cannot keep up is told it
lagged and dropped, never waited for; the others go on."""

from __future__ import annotations

import itertools
from collections import Counter
from types import SimpleNamespace
from typing import Any, cast

from alloc.allocation import compute_allocation
from alloc.simulation import Simulation
from chain.memory import actor
from chain.node import Node
from chain.replica import Replica
from chain.rules import apply_block, genesis_state
from flotilla.percepts import QUEUE_SIZE, Percepts, allocation_of, lifecycle_step, percepts_of
from tests.scenario import CASE_STUDY_MISSION, CASE_STUDY_PROFILES, USV1, case_study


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


def test_a_tasks_lifecycle_follows_the_chain_stage_by_stage() -> None:
    """Each atomic task's lifecycle, from the blocks alone: posted, bidding, assigned (with
    how long it waited), underway with its progress, done; failed then assigned again;
    cancelled. Every stage is an event with its block's height and time."""
    sim = Simulation(CASE_STUDY_MISSION, list(CASE_STUDY_PROFILES.values()), "market")
    sim.run()
    log = sim.log
    uav2, uav1 = actor("UAV2"), actor("UAV1")
    log.commit([log.tx(uav2, {"kind": "progress", "task": "t3", "robot": "UAV2", "percent": 40})])
    log.commit([log.tx(uav2, {"kind": "progress", "task": "t3", "robot": "UAV2", "percent": 40})])
    log.commit([log.tx(uav2, {"kind": "done", "task": "t3", "robot": "UAV2"})])
    log.commit([log.tx(uav1, {"kind": "failed", "task": "t2", "robot": "UAV1"})])
    sim.run()
    log.commit([log.tx(log.org, {"kind": "cancel", "task": "t1"})])
    sim.run()
    tasks: dict[str, dict[str, Any]] = {}
    state = genesis_state(log.genesis)
    for cblock in log.blocks:
        state = apply_block(state, cblock)
        lifecycle_step(tasks, state, cblock, compute_allocation(state))

    def stages(leaf: str) -> list[tuple[str, str | None]]:
        return [(e["stage"], e.get("robot")) for e in tasks[leaf]["events"]]

    assert stages("t3") == [("posted", None), ("bidding", None), ("assigned", "UAV2"),
                            ("underway", "UAV2"), ("done", "UAV2")]  # fmt: skip
    assert tasks["t3"]["events"][3]["progress"] == 40  # the same report twice: one event
    assert stages("t2")[:4] == [("posted", None), ("bidding", None), ("assigned", "UAV1"),
                                ("failed", "UAV1")]  # fmt: skip
    assert tasks["t2"]["stage"] in ("bidding", "assigned", "unallocated")
    assert "UAV1" not in [r for s, r in stages("t2")[4:]]  # it is not given it again
    assert stages("t1")[-1] == ("cancelled", None) and tasks["t1"]["stage"] == "cancelled"
    heights = [e["height"] for e in tasks["t3"]["events"]]
    times = [e["at_ms"] for e in tasks["t3"]["events"]]
    assert heights == sorted(heights) and times == sorted(times)
    assert tasks["t3"]["waited_ms"] == times[2] - times[0] > 0
    # The bids as they stood before it was assigned (market: what UAV2 won against).
    assert tasks["t3"]["bids"] == {"UAV2": 3000}
    # Work starts once final: progress while bidding is refused, so no stage goes back.
    for leaf, entry in tasks.items():
        stages_seen = [e["stage"] for e in entry["events"]]
        for earlier, later in itertools.pairwise(stages_seen):
            assert (earlier, later) != ("underway", "bidding"), (leaf, stages_seen)
