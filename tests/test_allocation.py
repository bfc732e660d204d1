"""The allocation every peer computes from its copy of the chain, field by field: status,
assignments (provisional while bidding, whole roots only once final), each task's status,
robots and done flag, and the values (a bundle's bid split over its leaves)."""

from __future__ import annotations

from typing import Any

import pytest

from alloc.allocation import (
    Allocation,
    TaskStatus,
    compute_allocation,
    is_final,
    outline_allocation,
)
from alloc.simulation import Simulation
from bench.generators import reference
from chain.rules import apply_block
from flotilla.instances import parse_instance
from tests.scenario import ORG, UAV1, UAV2, USV1, Scenario, case_study


def bid(robot: Any, task: str, value: int) -> dict[str, Any]:
    return {"kind": "bid", "task": task, "value_milli": value, "robot": robot.name}


def agree_all(sc: Scenario) -> None:
    basis = sc.state.last_change
    sc.commit([sc.tx(r, {"kind": "agree", "basis": basis}) for r in (USV1, UAV1, UAV2)])


def at(tid: str, role: str = "mapper") -> dict[str, Any]:
    return {"id": tid, "name": "x", "type": "AT", "region": "regionA", "role": role,
            "reward_milli": 0}  # fmt: skip


def test_no_tasks_is_idle() -> None:
    sc = Scenario.new()
    sc.share(USV1)
    allocation = compute_allocation(sc.state)
    assert allocation == Allocation("idle", sc.state.height, {}, {}, {})
    assert not is_final(sc.state)


def test_while_bidding_every_leaf_shows_its_standing_holder() -> None:
    sc = case_study()
    sc.commit([sc.tx(USV1, bid(USV1, "t1", 5000)), sc.tx(UAV1, bid(UAV1, "t2", 5000)),
               sc.tx(UAV2, bid(UAV2, "t2", 4000))])  # fmt: skip
    allocation = compute_allocation(sc.state)
    assert allocation.status == "bidding"
    assert allocation.height == sc.state.height == 4
    assert allocation.assignments == {"t1": "USV1", "t2": "UAV1"}
    assert allocation.tasks == {
        "t1": TaskStatus("bidding", ("USV1",), False),
        "t2": TaskStatus("bidding", ("UAV1",), False),
        "t3": TaskStatus("bidding", (), False),
    }
    assert allocation.values_milli == {"t1": 5000, "t2": 5000}
    assert allocation.value_milli == 10_000


def test_done_work_is_allocated_while_bidding() -> None:
    sc = case_study()
    sc.commit([sc.tx(USV1, bid(USV1, "t1", 5000))])
    sc.commit([sc.tx(USV1, {"kind": "done", "task": "t1", "robot": "USV1"})])
    tasks = compute_allocation(sc.state).tasks
    assert tasks["t1"] == TaskStatus("allocated", ("USV1",), True)
    assert tasks["t2"] == TaskStatus("bidding", (), False)


def test_once_final_only_whole_valid_roots_count() -> None:
    """t4 is a CN of two leaves: while only one has a bidder it shows provisionally; once
    every robot agrees it is unallocated, and t3 (nobody bid) too."""
    sc = case_study()
    sc.commit([sc.tx(ORG, {"kind": "task", "task": {
        "id": "t4", "name": "x", "type": "CN", "subtasks": [at("t4.1"), at("t4.2")]}})])  # fmt: skip
    sc.commit([sc.tx(USV1, bid(USV1, "t1", 5000)), sc.tx(UAV1, bid(UAV1, "t2", 5000)),
               sc.tx(UAV2, bid(UAV2, "t4.1", 2000))])  # fmt: skip
    bidding = compute_allocation(sc.state)
    assert bidding.assignments == {"t1": "USV1", "t2": "UAV1", "t4.1": "UAV2"}
    assert bidding.tasks["t4"] == TaskStatus("bidding", ("UAV2",), False)
    agree_all(sc)
    final = compute_allocation(sc.state)
    assert is_final(sc.state)
    assert final.status == "final"
    assert final.assignments == {"t1": "USV1", "t2": "UAV1"}
    assert final.tasks["t4"] == TaskStatus("unallocated", (), False)
    assert final.tasks["t4.1"] == TaskStatus("unallocated", (), False)
    assert final.tasks["t3"] == TaskStatus("unallocated", (), False)
    assert final.tasks["t1"] == TaskStatus("allocated", ("USV1",), False)
    assert final.values_milli == {"t1": 5000, "t2": 5000}


def test_a_bundle_bid_is_split_over_its_leaves_remainder_on_the_first() -> None:
    sc = case_study()
    sc.commit([sc.tx(ORG, {"kind": "task", "task": {
        "id": "t5", "name": "x", "type": "DS", "subtasks": [at("t5.1"), at("t5.2"), at("t5.3")]}})])  # fmt: skip
    sc.commit([sc.tx(UAV1, bid(UAV1, "t5", 5002))])
    allocation = compute_allocation(sc.state)
    assert allocation.assignments == {"t5.1": "UAV1", "t5.2": "UAV1", "t5.3": "UAV1"}
    assert allocation.values_milli == {"t5.1": 1668, "t5.2": 1667, "t5.3": 1667}
    assert allocation.tasks["t5"] == TaskStatus("bidding", ("UAV1",), False)


def test_final_waits_for_every_robot() -> None:
    sc = case_study()
    sc.commit([sc.tx(USV1, bid(USV1, "t1", 5000)), sc.tx(UAV1, bid(UAV1, "t2", 5000))])
    basis = sc.state.last_change
    sc.commit([sc.tx(r, {"kind": "agree", "basis": basis}) for r in (USV1, UAV1)])
    assert compute_allocation(sc.state).status == "bidding"  # UAV2 has not agreed


def test_propose_values_come_from_the_declarations() -> None:
    sc = case_study(strategy="propose")
    declared = {USV1: {"t1": 5000}, UAV1: {"t2": 5000, "t3": 2000}, UAV2: {"t2": 4000, "t3": 3000}}
    sc.commit([sc.tx(r, {"kind": "declare", "max_tasks": 1, "utilities": u})
               for r, u in declared.items()])  # fmt: skip
    best = {"t1": "USV1", "t2": "UAV1", "t3": "UAV2"}
    sc.commit([sc.tx(UAV2, {"kind": "propose", "assignments": best})])
    bidding = compute_allocation(sc.state)
    assert bidding.status == "bidding"
    assert bidding.assignments == best
    assert bidding.values_milli == {"t1": 5000, "t2": 5000, "t3": 3000}
    agree_all(sc)
    final = compute_allocation(sc.state)
    assert final.status == "final" and final.assignments == best
    assert final.value_milli == 13_000
    # t1 done, then USV1 declares nothing for it: it stays USV1's, worth nothing now
    sc.commit([sc.tx(USV1, {"kind": "done", "task": "t1", "robot": "USV1"})])
    sc.commit([sc.tx(USV1, {"kind": "declare", "max_tasks": 1, "utilities": {}})])
    after = compute_allocation(sc.state)
    assert after.assignments["t1"] == "USV1"
    assert "t1" not in after.values_milli
    assert after.values_milli == {"t2": 5000, "t3": 3000}
    assert after.tasks["t1"] == TaskStatus("allocated", ("USV1",), True)


@pytest.mark.parametrize("strategy", ["bundles", "propose", "market"])
def test_the_outline_is_the_allocation_but_for_its_tasks(strategy: str) -> None:
    # What the history and a robot's software follow at every block (outline_allocation)
    # is the allocation's status, height, assignments and value, block by block.
    mission, profiles = parse_instance(reference(8, 5, 1))
    sim = Simulation(mission, profiles, strategy)
    state, start = sim.log.state, len(sim.log.blocks)
    sim.run()
    seen = set()
    for cblock in sim.log.blocks[start:]:
        state = apply_block(state, cblock)
        a, o = compute_allocation(state), outline_allocation(state)
        assert (o.status, o.height, o.assignments, o.value_milli) == (
            a.status, a.height, a.assignments, a.value_milli
        )  # fmt: skip
        seen.add(a.status)
    assert seen >= {"bidding", "final"}
