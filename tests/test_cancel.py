"""Cancelling a task (``cancel``, the organisation's): on each strategy, in the simulator
(the real rules and allocators over the in-memory log), a task cancelled after the
allocation was final is let go by its holder, the allocation is final again on what is
left, no transaction of the robots names it afterwards, and its id stays taken."""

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
