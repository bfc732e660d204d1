"""What an operator does to a running mission, on each strategy in the simulator (the
real rules and allocators over the in-memory log): a task cancelled after the allocation
was final is let go by its holder, the allocation is final again on what is left, no
robot's transaction names it afterwards, and its id stays taken; a robot paused gives up
its work and bids no more, and is allocated again once resumed."""

from __future__ import annotations

import pytest

from alloc.allocation import compute_allocation
from alloc.simulation import Simulation
from chain.exceptions import InvalidTransaction
from chain.rules import apply_tx
from tests.scenario import CASE_STUDY_MISSION, CASE_STUDY_PROFILES


@pytest.mark.parametrize("strategy", ["propose", "market", "bundles"])
def test_a_cancelled_task_is_let_go_and_the_rest_is_final_again(strategy: str) -> None:
    sim = Simulation(CASE_STUDY_MISSION, list(CASE_STUDY_PROFILES.values()), strategy)
    sim.run()
    before = compute_allocation(sim.log.state)
    assert before.status == "final" and before.assignments["t1"] == "USV1"
    sim.log.commit([sim.log.tx(sim.log.org, {"kind": "cancel", "task": "t1"})])
    height = sim.log.state.height
    sim.run()
    state = sim.log.state
    after = compute_allocation(state)
    assert after.status == "final"
    assert after.assignments == {"t2": "UAV1", "t3": "UAV2"}
    assert "t1" not in state.tasks and "t1" in state.cancelled
    assert "t1" not in state.assigned and "t1" not in state.units
    for block in sim.log.blocks:
        if block.block.height > height:
            for tx in block.block.txs:
                assert "t1" not in str(tx.payload), tx.payload
    task = {"id": "t1", "name": "again", "type": "AT", "region": "regionA",
            "role": "collector", "reward_milli": 0}  # fmt: skip
    again = sim.log.tx(sim.log.org, {"kind": "task", "task": task})
    with pytest.raises(InvalidTransaction, match="task id t1 is already used"):
        apply_tx(state, again, state.height + 1)


@pytest.mark.parametrize("strategy", ["propose", "market", "bundles"])
def test_a_paused_robot_gives_up_its_work_and_takes_it_again_once_resumed(strategy: str) -> None:
    """Paused (``pause``, by the organisation or the robot itself), a robot lets go of
    what it holds, sends no bid, bundle or declaration, and the allocation is final
    without it; resumed, it is allocated again."""
    sim = Simulation(CASE_STUDY_MISSION, list(CASE_STUDY_PROFILES.values()), strategy)
    sim.run()
    assert compute_allocation(sim.log.state).assignments["t2"] == "UAV1"
    sim.log.commit([sim.log.tx(sim.log.org, {"kind": "pause", "robot": "UAV1", "paused": True})])
    height = sim.log.state.height
    sim.run()
    paused = compute_allocation(sim.log.state)
    assert paused.status == "final" and "UAV1" not in paused.assignments.values()
    assert paused.assignments == {"t1": "USV1", "t3": "UAV2"}  # (what was final stays)
    for block in sim.log.blocks:
        if block.block.height > height:
            for tx in block.block.txs:
                assert tx.sender != "UAV1" or tx.payload["kind"] == "agree", tx.payload
    sim.log.commit([sim.log.tx(sim.log.org, {"kind": "pause", "robot": "UAV1", "paused": False})])
    sim.run()
    resumed = compute_allocation(sim.log.state)
    assert resumed.status == "final" and resumed.assignments["t2"] == "UAV1"
